# @package _global_
# On-policy budget for algo=ippo / algo=mappo: each batch of 2048 frames (64 episodes x 32 steps)
# is used for 4 epochs of 8 minibatches of 256 steps (every UAV of a step), then dropped.
defaults:
  - /experiment/default@experiment
  - _self_
experiment:
  frames_per_batch: 2048
  updates_per_batch: 32
  batch_size: 256
  buffer_size: 2048
  warmup_frames: 0
  gamma: 0.95
  actor_lr: 0.0003
  critic_lr: 0.001
