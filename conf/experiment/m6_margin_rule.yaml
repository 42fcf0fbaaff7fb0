# @package _global_
# The BCDDPG recipe of the fresh-seed test (results/recipes/prereg_rule_fresh.md; docs/training.md,
# "The restart rule on fresh seeds"): m6_margin with the restart rule, a new attempt for a run
# that has not started learning by 610000 frames. BCDDPG only, like m6_margin; its DDPG peer is
# m6_averaged_margin_rule.
defaults:
  - /experiment/m6_margin
  - _self_
experiment:
  restart_without_onset_frames: 610000
