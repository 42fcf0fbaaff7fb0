# @package _global_
# The default experiment's BCDDPG recipe on the flocking task, selected by conf/config.yaml's
# `recipe` entry for experiment=default (or quick), algo=bcddpg, env=flocking. The settings of
# experiment=m6_margin_rule, the recipe of the fresh-seed test (results/recipes/
# prereg_rule_fresh.md; docs/training.md, "The restart rule on fresh seeds"), with the kept actor
# chosen at every M of the protocol, as the planned test results/recipes/
# prereg_t1_evalonprotocol.md claimed T1 with. experiment=r200 is the default experiment without
# them.
env:
  collision_margin: 0.005  # train 0.005 before the task collides
experiment:
  restart_without_onset_frames: 610000  # a new attempt for a run that has not started learning
  eval_on: protocol  # the periodic evaluation flies the task at every M of final_eval_obstacles
  eval_episodes: 240  # 40 at each M = 5..10
algo:
  action_penalty_free: 2.0  # the action penalty spares |pre-tanh action| <= 2
  policy_average_tau: 0.001  # the deployed actor: a weight average of the online actor
  proposal_penalty: 0.01  # keeps the sub-actors' proposals off tanh's flat tails
  network:
    coupler_widths: [256, 256]
