# The README's main job: one small SAC run on Pendulum-v1 (minutes on 2 CPU cores).
# `lle-service train tune_configs/quickstart.yaml`; every field is documented in
# lle_service/config/schema.py.
env: Pendulum-v1
method: sac
protocol:
  preset: default        # the paper's UTD-1 protocol (docs/design.md §5) ...
  learning_starts: 1000  # ... warmed up faster for a 200-step-episode task
seed: 0
stop:
  env_steps: 10000
eval:
  interval_env_steps: 2500
  episodes: 5
tracking:
  experiment: quickstart
