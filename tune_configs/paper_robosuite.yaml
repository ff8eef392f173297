# The paper's Robosuite results: Lift, NutAssembly, PickPlace, Stack x every method x 10
# seeds under the robosuite protocol (docs/design.md §5: 3,300 random steps, then cycles of 2,500
# env steps and 1,000 updates of batch 128; horizon 500). 480 trials.
#   lle-service submit tune_configs/paper_robosuite.yaml --address http://HEAD:8265 \
#       --tracking-uri http://MLFLOW:5000 --storage s3://BUCKET/ray_results
# The paper does not state the training length; 500,000 env steps is our choice. The paper's
# backbone (d = 128, one attention token per feature) is GPU-sized (docs/design.md §4).
name: paper-robosuite
base:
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
    log_every_env_steps: 5000      # 2 protocol cycles per iteration / metrics row
grid:
  env: [Lift, NutAssembly, PickPlace, Stack]
  method: [sac, sac_lle, sac_lle_joint, sac_recon, sac_next, sac_reward, sac_spr, sac_dbc,
           concat, mlp_fusion, scalar_gate, no_regularizer]
  seed: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
resources_per_trial: {cpus: 1}
checkpoint:
  every_iterations: 10             # every 50,000 env steps
  num_to_keep: 2
  store_buffer: false              # a restored trial refills its buffer (3,300 policy steps)
max_failures: 3
