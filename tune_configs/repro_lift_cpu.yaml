# The reduced-budget reproduction published in docs/results/lift_cpu/: SAC vs SAC-LLE on
# Lift under the robosuite protocol, 5 seeds each (10 Ray Tune trials, two at a time), sized
# to finish in about 100 minutes on 2 CPU cores.
#   lle-service sweep tune_configs/repro_lift_cpu.yaml
#   lle-service report --experiment repro-lift-cpu --out docs/results/lift_cpu
# Budget arithmetic (measured, docs/results/lift_cpu/README.md): a robosuite env step costs
# ~35 ms and a protocol cycle (2,500 env steps + 1,000 updates) ~2-5 min per trial with two
# trials sharing 2 cores, so 3,300 random steps + 5 cycles + 3 evaluations of 3 episodes is
# ~15-20 min per trial and 5 rounds of 2 trials ~80-100 min. The paper's d = 128 backbone with
# scalar tokens is GPU-sized (docs/design.md §4); a CPU-sized one is used here, the same for
# both methods. The Dexterous Gym catch task is left out: SAC stayed at the random-policy score
# through 22,500 env steps there (docs/results/lift_cpu/README.md), so it would add arms at a
# budget where nothing learns.
name: repro-lift-cpu
base:
  env: Lift
  protocol: robosuite          # 3,300 random steps, then cycles of 2,500 env steps and 1,000 updates
  sac:
    feature_dim: 64
    encoder_hidden: [128]
    actor_hidden: [128, 128]
    critic_hidden: [128, 128]
  lle:
    token_size: 8              # 128 fused features -> 16 attention tokens
  stop:
    env_steps: 15800           # 3,300 + 5 x 2,500
  eval:
    interval_env_steps: 5000   # evaluated at 5,800, 10,800 and 15,800 env steps
    episodes: 3
  tracking:
    log_every_env_steps: 2500  # one metrics row per protocol cycle
grid:
  method: [sac, sac_lle]
  seed: [0, 1, 2, 3, 4]
resources_per_trial: {cpus: 1}
max_concurrent_trials: 2
checkpoint:
  every_iterations: 2
  num_to_keep: 1
  store_buffer: false
max_failures: 2
