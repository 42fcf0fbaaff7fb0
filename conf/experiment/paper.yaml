# @package _global_
# The paper's Table I: sigmoid networks, actor lr 1e-3, critic lr 5e-3, gamma 0.9, tau 0.01,
# replay buffer 1e5, batch 500, 2e6 training steps.
defaults:
  - /experiment/default@experiment
  - _self_
experiment:
  total_frames: 2000000
  max_wall_minutes: null
  batch_size: 500
  buffer_size: 100000
  gamma: 0.9
  actor_lr: 0.001
  critic_lr: 0.005
  tau: 0.01
algo:
  network:
    activation: sigmoid
env:
  task:
    rewards:
      approach: 100.0  # Table I's w_appro (the default training reward uses 200)
