# SAC against the two inverse-dynamics methods on Pendulum-v1, 3 seeds each (9 trials; a few
# minutes per trial on a laptop core). `lle-service sweep examples/inverse_dynamics/pendulum_sweep.yaml`
name: inverse-dynamics-pendulum
base:
  env: Pendulum-v1
  protocol: {preset: default, learning_starts: 1000}
  lle: {token_size: 8}            # sac_inverse_fused's self-attention: 8 features per token
  stop: {env_steps: 20000}
  eval: {interval_env_steps: 5000, episodes: 5}
grid:
  method: [sac, sac_inverse, sac_inverse_fused]
  seed: [0, 1, 2]
# Per method: the method_options of its grid points (sac has none).
method_options:
  sac_inverse: {lr: 0.0003}
  sac_inverse_fused: {lr: 0.0003}
