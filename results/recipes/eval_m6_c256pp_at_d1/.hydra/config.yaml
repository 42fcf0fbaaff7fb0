policies:
- bcddpg_c256pp_seed0=results/recipes/bcddpg_c256pp_m6_seed0_best.pt
- bcddpg_c256pp_seed1=results/recipes/bcddpg_c256pp_m6_seed1_best.pt
- bcddpg_c256pp_seed2=results/recipes/bcddpg_c256pp_m6_seed2_best.pt
- bcddpg_c256pp_seed3=results/recipes/bcddpg_c256pp_m6_seed3_best.pt
- bcddpg_c256pp_seed4=results/recipes/bcddpg_c256pp_m6_seed4_best.pt
- bcddpg_c256pp_seed5=results/recipes/bcddpg_c256pp_m6_seed5_best.pt
- bcddpg_c256pp_seed6=results/recipes/bcddpg_c256pp_m6_seed6_best.pt
- bcddpg_c256pp_seed7=results/recipes/bcddpg_c256pp_m6_seed7_best.pt
- bcddpg_c256pp_seed8=results/recipes/bcddpg_c256pp_m6_seed8_best.pt
- bcddpg_c256pp_seed9=results/recipes/bcddpg_c256pp_m6_seed9_best.pt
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
