policies:
- bcddpg_so_seed52=results/recipes/bcddpg_so_seed52_best.pt
- bcddpg_so_seed53=results/recipes/bcddpg_so_seed53_best.pt
- ddpg_so_seed52=results/recipes/ddpg_so_seed52_best.pt
- ddpg_so_seed53=results/recipes/ddpg_so_seed53_best.pt
- bcddpg_task_seed24=results/recipes/bcddpg_c256pp_margin25_rule_seed24_best.pt
- bcddpg_task_seed25=results/recipes/bcddpg_c256pp_margin25_rule_seed25_best.pt
- ddpg_task_seed24=results/recipes/ddpg_margin25_rule_seed24_best.pt
- ddpg_task_seed25=results/recipes/ddpg_margin25_rule_seed25_best.pt
- apf_tight
- apf_spread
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
