policies:
- bcddpg_bcdet_seed86=results/recipes/bcddpg_bcdet_seed86_best.pt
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
check_only: false
