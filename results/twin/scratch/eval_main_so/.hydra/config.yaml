policies:
- main_seed0=results/recipes/bcddpg_c256pp_margin25_seed0_best.pt
- main_ft_lag200_seed0=results/twin/scratch/bcddpg_main_twin_lag200_seed0_best.pt
- main_ft_so_seed0=results/twin/scratch/bcddpg_main_twin_so_seed0_best.pt
n_obstacles:
- 6
episodes: 200
n_agents: 6
seed: 1000000
batch_size: 200
device: cpu
threads: 1
task:
  velocity_omega: 15.9
  velocity_zeta: 0.41
scene_obstacles: 8
scene_seed: 7
save_trajectories: false
check_only: false
