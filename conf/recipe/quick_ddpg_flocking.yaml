# @package _global_
# experiment=quick keeps the default experiment's DDPG recipe (its restart never comes within
# quick's budget), with quick's own validation size: 25 episodes at each M of its
# final_eval_obstacles [6, 10].
defaults:
  - default_ddpg_flocking
experiment:
  eval_episodes: 50
