# @package _global_
# The M = 6 recipe whose seeds agree best (docs/training.md, "Results: trained at M = 6, the
# neighbour sub-actor"): m8_averaged's free range and weight averaging, trained and validated
# at M = 6, a [256, 256] coupler, and the proposal penalty keeping the sub-actors' proposals off
# tanh's tail. BCDDPG only (DDPG has no coupler and no proposals; the config refuses it).
defaults:
  - /experiment/default@experiment
  - _self_
env:
  n_obstacles: 6
algo:
  action_penalty_free: 2.0
  policy_average_tau: 0.001
  proposal_penalty: 0.01
  network:
    coupler_widths: [256, 256]
