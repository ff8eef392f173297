# The paper's hyperparameter sensitivity on Lift (Panda), SAC-LLE, robosuite protocol, varied
# one at a time around the paper's values (window 5, lr_z 1e-3, lr_W 1e-2): the `variants`
# axis holds one override set per grid point ({} = the paper's values), so 1 + 3 + 2 + 2 = 8
# settings x 5 seeds = 40 trials. The paper does not list the values it tried; these span two
# orders of magnitude (one for the window) around each.
#
# Only settings that change the computation are swept (measured on random-action
# replay data of Lift, BlockCatchUnderarm and HalfCheetah by benchmarks/lle_solver.py,
# docs/sac_lle.md):
# * The base uses the paper's W solver (lle.w_solver: gradient_descent, well-posed by the
#   per-neighbourhood normalisation), so lr_W changes W; under the default closed form it
#   would change nothing.
# * eps_W (1e-17 .. 1e-11) and eps_z (1e-12 .. 1e-6) are not swept: every value ran all
#   N_max = 100 steps with bit-identical results (eps_W is below the float64 spacing of L_W
#   ~ 1e5-1e6; over 12 LLE updates of Algorithm 1 the z loop's smallest decrease was 2e-3
#   and rises never came five in a row), so none of them ever stops a loop.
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
    w_solver: gradient_descent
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
