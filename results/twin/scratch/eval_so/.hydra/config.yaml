policies:
- src552k_seed2=results/twin/rates/bcddpg_src552k_seed2_best.pt
- ft_lag200_intended_seed2=results/twin/scratch/bcddpg_twin_lag200_intended_seed2_best.pt
- ft_so_seed2=results/twin/scratch/bcddpg_twin_so_seed2_best.pt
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
