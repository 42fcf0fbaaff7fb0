policies:
- bcddpg_sofine_from66=results/recipes/bcddpg_sofine_from66_best.pt
- bcddpg_sofine_from67=results/recipes/bcddpg_sofine_from67_best.pt
- bcddpg_task_seed66=results/recipes/bcddpg_main_t1rep_seed66_best.pt
- bcddpg_task_seed67=results/recipes/bcddpg_main_t1rep_seed67_best.pt
- bcddpg_so_seed53=results/recipes/bcddpg_so_seed53_best.pt
- bcddpg_so_seed54=results/recipes/bcddpg_so_seed54_best.pt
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
  velocity_omega: 15.9
scene_obstacles: 8
scene_seed: 7
save_trajectories: false
check_only: false
