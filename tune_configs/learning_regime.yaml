# The comparison published in docs/results/learning_regime/: SAC vs SAC-LLE vs SAC-Recon
# (the paper's closest baseline) on three simulated robotic tasks that SAC trains to more
# than halfway from the random policy to a published SAC score within this budget on 2 CPU
# cores (chosen by the pilots of tune_configs/pilots_learning_regime.yaml). 10 seeds each
# (the paper's count): 90 Ray Tune trials, two at a time: 78 minutes on 2 vCPUs (measured).
#   lle-service sweep tune_configs/learning_regime.yaml
#   lle-service report --experiment learning-regime --out docs/results/learning_regime
# These are not the paper's tasks (robosuite, Dexterous Gym): those need ~1M env steps per
# trial (docs/results/grid_cost.md). The backbone is CPU-sized and the same for all methods;
# SAC-LLE fuses 2 x 32 features as 8 attention tokens of 8 (docs/design.md §4).
name: learning-regime
base:
  protocol:
    preset: default            # the paper's UTD-1 protocol (docs/design.md §5) ...
    learning_starts: 1000      # ... warmed up faster for 50-100-step episodes
    batch_size: 128
    lle_batch_size: 256
  sac:
    feature_dim: 32
    encoder_hidden: [64]
    actor_hidden: [64, 64]
    critic_hidden: [64, 64]
  lle:
    token_size: 8
    n_max_w: 20
    n_max_z: 20
  stop:
    env_steps: 10000
  eval:
    interval_env_steps: 1000   # 10 points per curve: the efficiency claim is read off them
    episodes: 10               # one evaluation's SE is small against the spread between runs
  tracking:
    log_every_env_steps: 500
grid:
  env: [gymnasium:Reacher-v5, gymnasium:FetchReachDense-v4, gymnasium:Pusher-v5]
  method: [sac, sac_lle, sac_recon]
  seed: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
resources_per_trial: {cpus: 1}
max_concurrent_trials: 2
checkpoint:
  every_iterations: 10         # one checkpoint per 5,000 env steps; the last is analysed
  num_to_keep: 1
  store_buffer: false
max_failures: 2
