# @package _global_
# m6_penalty trained with a collision margin (docs/training.md, "Trained with a collision
# margin"): training and validation collide at d1 + 0.005 and d3 + 0.005, so the policy keeps
# a little more room than the task's crash distances; the final evaluation flies the task's
# own. BCDDPG only, like m6_penalty.
defaults:
  - /experiment/m6_penalty
  - _self_
env:
  collision_margin: 0.005
