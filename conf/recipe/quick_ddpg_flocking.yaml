# @package _global_
# experiment=quick keeps the default experiment's DDPG recipe (its restart never comes within quick's budget).
defaults:
  - default_ddpg_flocking
