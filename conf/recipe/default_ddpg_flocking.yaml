# @package _global_
# The default experiment's DDPG recipe on the flocking task, selected by conf/config.yaml's
# `recipe` entry for experiment=default (or quick), algo=ddpg, env=flocking: the DDPG peer of the
# fresh-seed test (experiment=m6_averaged_margin_rule) with the main job's choice of kept actor,
# the DDPG of the planned T2 test (results/recipes/prereg_t2_evalonprotocol.md). experiment=r200
# is the default experiment without them.
env:
  collision_margin: 0.005  # train 0.005 before the task collides
experiment:
  restart_without_onset_frames: 610000  # a new attempt for a run that has not started learning
  eval_on: protocol  # the periodic evaluation flies the task at every M of final_eval_obstacles
  eval_episodes: 240  # 40 at each M = 5..10
algo:
  action_penalty_free: 2.0  # the action penalty spares |pre-tanh action| <= 2
  policy_average_tau: 0.001  # the deployed actor: a weight average of the online actor
