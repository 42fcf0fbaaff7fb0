policies:
- bcddpg_c256pp_seed0=results/recipes/bcddpg_c256pp_m6_seed0_best.pt
- bcddpg_c256pp_seed1=results/recipes/bcddpg_c256pp_m6_seed1_best.pt
- bcddpg_c256pp_seed2=results/recipes/bcddpg_c256pp_m6_seed2_best.pt
- bcddpg_c256pp_seed3=results/recipes/bcddpg_c256pp_m6_seed3_best.pt
- bcddpg_c256pp_seed4=results/recipes/bcddpg_c256pp_m6_seed4_best.pt
- bcddpg_c256pp_seed5=results/recipes/bcddpg_c256pp_m6_seed5_best.pt
- ddpg_seed0=results/recipes/ddpg_avg_m6_seed0_best.pt
- ddpg_seed1=results/recipes/ddpg_avg_m6_seed1_best.pt
- ddpg_seed2=results/recipes/ddpg_avg_m6_seed2_best.pt
- ddpg_seed3=results/recipes/ddpg_avg_m6_seed3_best.pt
- ddpg_seed4=results/recipes/ddpg_avg_m6_seed4_best.pt
- ddpg_seed5=results/recipes/ddpg_avg_m6_seed5_best.pt
- apf_tight
n_obstacles:
- 6
- 10
episodes: 500
n_agents: 9
seed: 1000000
batch_size: 500
device: cpu
threads: 1
task: {}
scene_obstacles: 8
scene_seed: 7
save_trajectories: false
