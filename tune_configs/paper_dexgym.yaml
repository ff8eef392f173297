# The paper's Dexterous Gym results: the catch tasks (Block/Egg/Pen x CatchOverarm/
# CatchUnderarm, dense rewards, `lle-service envs`) x every method x 10 seeds under the
# default protocol (docs/design.md §5: CleanRL-style SAC, UTD 1, batch 256, 5,000 random steps;
# horizon 75). 720 trials.
#   lle-service submit tune_configs/paper_dexgym.yaml --address http://HEAD:8265 \
#       --tracking-uri http://MLFLOW:5000 --storage s3://BUCKET/ray_results
# The paper does not state the training length; 1,000,000 env steps is our choice.
name: paper-dexgym
base:
  protocol: default
  sac:
    feature_dim: 128
  lle:
    token_size: 1
  stop:
    env_steps: 1000000
  eval:
    interval_env_steps: 25000
    episodes: 10
  tracking:
    log_every_env_steps: 5000
grid:
  env: [BlockCatchOverarm-v0, BlockCatchUnderarm-v0, EggCatchOverarm-v0,
        EggCatchUnderarm-v0, PenCatchOverarm-v0, PenCatchUnderarm-v0]
  method: [sac, sac_lle, sac_lle_joint, sac_recon, sac_next, sac_reward, sac_spr, sac_dbc,
           concat, mlp_fusion, scalar_gate, no_regularizer]
  seed: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
resources_per_trial: {cpus: 1}
checkpoint:
  every_iterations: 10             # every 50,000 env steps
  num_to_keep: 2
  store_buffer: false
max_failures: 3
