# The Reacher-v5 part of tune_configs/learning_regime.yaml (3 methods x 10 seeds, 10,000 env
# steps, the same base), with the 10 seeds of each method batched into one trial
# (seeds_per_trial: 10): the check that a batched trial is the same science as ten unbatched
# ones (docs/results/learning_regime/README.md, "The same comparison, batched").
#   lle-service sweep tune_configs/learning_regime_batched.yaml
#   lle-service report --experiment learning-regime-batched --out <folder>
name: learning-regime-batched
base:
  protocol:
    preset: default
    learning_starts: 1000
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
    interval_env_steps: 1000
    episodes: 10
  tracking:
    log_every_env_steps: 500
grid:
  env: [gymnasium:Reacher-v5]
  method: [sac, sac_lle, sac_recon]
  seed: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
seeds_per_trial: 10
resources_per_trial: {cpus: 1}
max_concurrent_trials: 2
checkpoint:
  every_iterations: 10
  num_to_keep: 1
  store_buffer: false
max_failures: 2
