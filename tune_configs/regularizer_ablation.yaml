# The paper's regularizer ablation (its §"Effect of the Reconstruction Regularizer"):
# SAC-LLE with and without the eq. (3) reconstruction term (no_regularizer: lambda_rec = 0).
# Lift, robosuite protocol, 10 seeds; 20 trials.
name: regularizer-ablation
base:
  env: Lift
  protocol: robosuite
  sac:
    feature_dim: 128
  lle:
    token_size: 1
  stop:
    env_steps: 500000
  eval:
    interval_env_steps: 25000
    episodes: 10
  tracking:
    log_every_env_steps: 5000
grid:
  method: [sac_lle, no_regularizer]
  seed: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
resources_per_trial: {cpus: 1}
checkpoint:
  every_iterations: 10
max_failures: 3
