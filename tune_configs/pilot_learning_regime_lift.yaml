# The Lift pilot of docs/results/learning_regime/: does `sac` leave the random policy's band
# on robosuite Lift under the default UTD-1 protocol within the per-trial budget the
# comparison could afford there? Two hours of 2 cores for 3 methods x 5 seeds, two trials at
# a time, leaves each trial about 16 minutes: about 28,000 env steps with evaluations at the
# ~30 env steps/s estimated beforehand (measured in this pilot: ~50 env steps/s, 28,000
# steps and 4 evaluations in 14 minutes; docs/results/learning_regime/README.md).
# Same CPU backbone and protocol as tune_configs/learning_regime.yaml, one seed.
#   lle-service sweep tune_configs/pilot_learning_regime_lift.yaml
name: pilots-learning-regime
base:
  env: Lift
  method: sac
  seed: 0
  protocol:
    preset: default            # the paper's UTD-1 protocol (docs/design.md §5) ...
    learning_starts: 1000      # ... with the comparison's warm-up
    batch_size: 128
    lle_batch_size: 256
  sac:
    feature_dim: 32
    encoder_hidden: [64]
    actor_hidden: [64, 64]
    critic_hidden: [64, 64]
  stop:
    env_steps: 28000
  eval:
    interval_env_steps: 7000   # 4 points, 5 episodes of 500 steps each
    episodes: 5
  tracking:
    log_every_env_steps: 1000
resources_per_trial: {cpus: 1}
max_failures: 1
