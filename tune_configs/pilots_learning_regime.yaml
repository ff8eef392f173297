# The pilots that chose the tasks of docs/results/learning_regime/: `sac`, one seed, on each
# candidate robotic task a 2-core machine might train to competence, on the CPU backbone
# and protocol of tune_configs/learning_regime.yaml. A task is kept when SAC's final
# evaluation is more than halfway from the random policy's score to the upper reference in
# lle_service/report/reference_scores.json. 5 trials, two at a time.
#   lle-service sweep tune_configs/pilots_learning_regime.yaml
name: pilots-learning-regime
base:
  method: sac
  seed: 0
  protocol:
    preset: default            # the paper's UTD-1 protocol (docs/design.md §5) ...
    learning_starts: 1000      # ... warmed up faster for 50-100-step episodes
    batch_size: 128
    lle_batch_size: 256
  sac:                         # a CPU-sized backbone
    feature_dim: 32
    encoder_hidden: [64]
    actor_hidden: [64, 64]
    critic_hidden: [64, 64]
  stop:
    env_steps: 10000
  eval:
    interval_env_steps: 2500
    episodes: 10
  tracking:
    log_every_env_steps: 500
grid:
  env: [gymnasium:Reacher-v5, gymnasium:FetchReachDense-v4, gymnasium:Pusher-v5,
        gymnasium:FetchPushDense-v4, gymnasium:HalfCheetah-v5]
resources_per_trial: {cpus: 1}
max_concurrent_trials: 2
max_failures: 1
