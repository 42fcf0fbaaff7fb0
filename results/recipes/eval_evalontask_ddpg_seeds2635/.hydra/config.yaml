policies:
- ddpg_main_evalontask_seed26=results/recipes/ddpg_main_evalontask_seed26_best.pt
- ddpg_main_evalontask_seed35=results/recipes/ddpg_main_evalontask_seed35_best.pt
- ddpg_margin25_rule_seed26=results/recipes/ddpg_margin25_rule_seed26_best.pt
- ddpg_margin25_rule_seed35=results/recipes/ddpg_margin25_rule_seed35_best.pt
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
