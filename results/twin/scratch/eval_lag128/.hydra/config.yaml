policies:
- task_seed24=results/recipes/bcddpg_c256pp_margin25_rule_seed24_best.pt
- task_seed25=results/recipes/bcddpg_c256pp_margin25_rule_seed25_best.pt
- lag_seed24=results/twin/scratch/bcddpg_lag128_seed24_best.pt
- lag_seed25=results/twin/scratch/bcddpg_lag128_seed25_best.pt
n_obstacles:
- 6
episodes: 200
n_agents: 6
seed: 1000000
batch_size: 200
device: cpu
threads: 1
task:
  velocity_lag: 0.128
scene_obstacles: 8
scene_seed: 7
save_trajectories: false
check_only: false
