# A fair tuning sweep of SAC and SAC-LLE on Lift (Panda) at one budget: both methods draw the
# same 16 configurations of the same 5 hyperparameters they share (seeded random search:
# sample k is one configuration, run by both methods on 3 seeds each), so each method gets
# 16 configurations x 3 seeds = 48 trials of 200,000 env steps, and the same early
# stopping. The LLE settings stay at the paper's values: tuning them for SAC-LLE alone would
# give it a larger search space than SAC.
#   lle-service submit tune_configs/tune_sac_lift.yaml --address http://HEAD:8265 \
#       --tracking-uri http://MLFLOW:5000 --storage s3://BUCKET/ray_results
#   lle-service report --experiment tune-sac-lift     # best configuration per method,
#                                                     # early-stopped trials, fANOVA ranking
# ASHA (reduction factor 3) compares the evaluation return at 40,000 and 120,000 env steps
# and stops the bottom two thirds of each rung. The report's best configuration of a method
# is chosen on these seeds: rerun it with fresh seeds (an experiment or a grid) to compare
# the methods. `algorithm: optuna` would search each method with its own TPE study instead.
name: tune-sac-lift
base:
  env: Lift
  protocol: {preset: robosuite}  # 3,300 random steps, then cycles of 2,500 env steps and 1,000 updates
  sac:                           # the CPU-sized backbone of repro_lift_cpu.yaml
    feature_dim: 64
    encoder_hidden: [128]
    actor_hidden: [128, 128]
    critic_hidden: [128, 128]
  lle:
    token_size: 8
  stop:
    env_steps: 200000
  eval:
    interval_env_steps: 20000
    episodes: 5
  tracking:
    log_every_env_steps: 5000
grid:
  method: [sac, sac_lle]
  seed: [0, 1, 2]
search:
  num_samples: 16
  seed: 0
  algorithm: random
  space:
    protocol.actor_lr: {loguniform: [1.0e-4, 3.0e-3]}
    protocol.critic_lr: {loguniform: [1.0e-4, 3.0e-3]}
    sac.tau: {loguniform: [0.001, 0.05]}
    protocol.batch_size: {qrandint: [64, 512, 64]}
    sac.gamma: {choice: [0.95, 0.98, 0.99, 0.995]}
scheduler:
  type: asha
  grace_env_steps: 40000
  reduction_factor: 3
resources_per_trial: {cpus: 1}
checkpoint:
  every_iterations: 10           # every 50,000 env steps
  num_to_keep: 1
max_failures: 2
