policies:
- ddpg_sig03_seed4=results/recipes/ddpg_sig03_m6_seed4_best.pt
- ddpg_sig03_seed5=results/recipes/ddpg_sig03_m6_seed5_best.pt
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
task: {}
scene_obstacles: 8
scene_seed: 7
save_trajectories: false
