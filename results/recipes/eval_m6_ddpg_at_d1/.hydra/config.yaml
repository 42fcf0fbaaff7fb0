policies:
- ddpg_seed0=results/recipes/ddpg_avg_m6_seed0_best.pt
- ddpg_seed1=results/recipes/ddpg_avg_m6_seed1_best.pt
- ddpg_seed2=results/recipes/ddpg_avg_m6_seed2_best.pt
- ddpg_seed3=results/recipes/ddpg_avg_m6_seed3_best.pt
- ddpg_seed4=results/recipes/ddpg_avg_m6_seed4_best.pt
- ddpg_seed5=results/recipes/ddpg_avg_m6_seed5_best.pt
- ddpg_seed6=results/recipes/ddpg_avg_m6_seed6_best.pt
- ddpg_seed7=results/recipes/ddpg_avg_m6_seed7_best.pt
- ddpg_seed8=results/recipes/ddpg_avg_m6_seed8_best.pt
- ddpg_seed9=results/recipes/ddpg_avg_m6_seed9_best.pt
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
