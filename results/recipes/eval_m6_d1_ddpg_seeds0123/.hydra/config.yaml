policies:
- ddpg_d1_seed0=results/recipes/ddpg_d1_m6_seed0_best.pt
- ddpg_d1_seed1=results/recipes/ddpg_d1_m6_seed1_best.pt
- ddpg_d1_seed2=results/recipes/ddpg_d1_m6_seed2_best.pt
- ddpg_d1_seed3=results/recipes/ddpg_d1_m6_seed3_best.pt
- apf_tight
n_obstacles:
- 5
- 6
- 7
- 8
- 9
- 10
episodes: 500
n_agents: 6
seed: 1000000
batch_size: 500
device: cpu
threads: 1
task:
  command_delay_steps: 1
scene_obstacles: 8
scene_seed: 7
save_trajectories: false
