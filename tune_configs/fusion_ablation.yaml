# The paper's fusion ablation (its Figure "Ablations on Lift (Panda)" (a)): SAC-LLE's
# self-attention fusion against fusions of the same two streams: static concatenation, an
# MLP, one scalar gate. Lift, robosuite protocol, 10 seeds; 40 trials.
name: fusion-ablation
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
  method: [sac_lle, concat, mlp_fusion, scalar_gate]
  seed: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
resources_per_trial: {cpus: 1}
checkpoint:
  every_iterations: 10
max_failures: 3
