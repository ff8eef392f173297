# Which LLE hyperparameters matter, sampled: SAC-LLE on Lift (Panda) under the robosuite
# protocol with 24 configurations drawn from continuous ranges around the paper's values
# (window 5, lr_z 1e-3, lr_W 1e-2, lambda_rec 1), each on 2 seeds (48 trials). Where
# sensitivity_lift.yaml moves one setting at a time from the paper's values, this one moves
# all of them at once, so `lle-service report` can rank them by fANOVA importance and draw
# the final return against each (log axes for the log-sampled rates). The base uses the
# paper's W solver (gradient descent), under which lr_W changes W (sensitivity_lift.yaml
# says why eps_W and eps_z are left out).
#   lle-service sweep tune_configs/sensitivity_sampled.yaml
#   lle-service report --experiment sensitivity-sampled
name: sensitivity-sampled
base:
  env: Lift
  method: sac_lle
  protocol: {preset: robosuite}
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
  seed: [0, 1]
search:
  num_samples: 24
  seed: 0
  space:
    lle.window: {randint: [3, 9]}
    lle.lr_z: {loguniform: [1.0e-4, 1.0e-2]}
    lle.lr_w: {loguniform: [1.0e-3, 1.0e-1]}
    lle.lambda_rec: {uniform: [0.1, 2.0]}
resources_per_trial: {cpus: 1}
checkpoint:
  every_iterations: 10
max_failures: 3
