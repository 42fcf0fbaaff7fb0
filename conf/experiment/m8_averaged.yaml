# @package _global_
# The best recipe measured at M = 8 (docs/training.md, Results): the default budget, trained and
# validated at M = 8 obstacles, the action penalty sparing |pre-tanh action| <= 2, and the
# deployed policy an exponential average of the actor's weights (rate 0.001 per update).
# Works with algo=bcddpg and algo=ddpg. `flock-train` without it trains at M = 6 (the paper's).
defaults:
  - /experiment/default@experiment
  - _self_
env:
  n_obstacles: 8
algo:
  action_penalty_free: 2.0
  policy_average_tau: 0.001
