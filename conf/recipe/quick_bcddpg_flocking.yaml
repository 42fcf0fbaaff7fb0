# @package _global_
# experiment=quick keeps the default experiment's BCDDPG recipe (its restart never comes within quick's budget).
defaults:
  - default_bcddpg_flocking
