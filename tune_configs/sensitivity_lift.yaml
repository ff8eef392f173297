# The paper's hyperparameter sensitivity on Lift (Panda), SAC-LLE, robosuite protocol: its
# five LLE parameters, varied one at a time around the paper's values (eps_z 1e-10,
# eps_W 1e-15, window 5, lr_z 1e-3, lr_W 1e-2): the `variants` axis holds one override set
# per grid point ({} = the paper's values), so 1 + 3 + 3 + 3 + 2 + 2 = 14 settings x 5 seeds
# = 70 trials (a product of the five would be 576 settings). The paper does not list the
# values it tried; these span two orders of magnitude (one for the window) around each.
# `lle-service report --sweep-id ...` plots the final return against each parameter.
name: sensitivity-lift
base:
  env: Lift
  method: sac_lle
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
  seed: [0, 1, 2, 3, 4]
  variants:
    - {}
    - {lle.eps_z: 1.0e-12}
    - {lle.eps_z: 1.0e-8}
    - {lle.eps_z: 1.0e-6}
    - {lle.eps_w: 1.0e-17}
    - {lle.eps_w: 1.0e-13}
    - {lle.eps_w: 1.0e-11}
    - {lle.window: 3}
    - {lle.window: 7}
    - {lle.window: 9}
    - {lle.lr_z: 1.0e-4}
    - {lle.lr_z: 1.0e-2}
    - {lle.lr_w: 1.0e-3}
    - {lle.lr_w: 1.0e-1}
resources_per_trial: {cpus: 1}
checkpoint:
  every_iterations: 10
max_failures: 3
