# @package _global_
# The DDPG recipe of the fresh-seed test (results/recipes/prereg_rule_fresh.md): m8_averaged
# trained and validated at M = 6, the collision margin and the restart rule. Works with
# algo=ddpg (the test's) and algo=bcddpg (without m6_margin_rule's wide coupler and proposal
# penalty).
defaults:
  - /experiment/m8_averaged
  - _self_
env:
  n_obstacles: 6
  collision_margin: 0.005
experiment:
  restart_without_onset_frames: 610000
