# The README's main job: SAC vs SAC-LLE on Pendulum-v1, 2 seeds each (4 Ray Tune trials,
# two at a time on 2 CPU cores). `lle-service sweep tune_configs/quickstart_sweep.yaml`;
# every field is documented in lle_service/config/sweep.py (Sweep) and schema.py (Experiment).
name: quickstart-sweep
base:
  env: Pendulum-v1
  protocol:
    preset: default          # the paper's UTD-1 protocol (docs/design.md §5) ...
    learning_starts: 1000    # ... warmed up faster for a 200-step-episode task
    batch_size: 128
    lle_batch_size: 256
  sac:                       # a CPU-sized backbone
    feature_dim: 32
    encoder_hidden: [64]
    actor_hidden: [64, 64]
    critic_hidden: [64, 64]
  lle:
    token_size: 8            # 64 fused features -> 8 attention tokens (docs/design.md §4)
    n_max_w: 20
    n_max_z: 20
  stop:
    env_steps: 5000
  eval:
    interval_env_steps: 2500
    episodes: 3
  tracking:
    log_every_env_steps: 500
grid:
  method: [sac, sac_lle]
  seed: [0, 1]
resources_per_trial: {cpus: 1}
checkpoint:
  every_iterations: 2        # a checkpoint per 1,000 env steps
max_failures: 2
