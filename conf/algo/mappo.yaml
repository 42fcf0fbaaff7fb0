# MAPPO: PPO with a centralized value function V_i(s_i, {s_j}) (torchrl ClipPPOLoss + GAE).
# Set experiment.updates_per_batch (epochs x minibatches) and experiment.batch_size (steps per
# minibatch, every UAV of a step) for on-policy training, e.g. experiment=ppo.
_target_: flock_torchrl.algorithms.ppo.PPO  # the Algorithm class
name: mappo  # names the run folder
actor: bcddpg  # bcddpg (sub-actors + LSTM + coupler) | mlp
centralized_value: true  # MAPPO: V_i reads every UAV's observation (models/central.py)
network:
  activation: relu  # hidden activation
  critic_activation: null  # the critic's (value's) hidden activation; null: activation
  sub_actor_widths: [64, 64]  # hidden widths of each BCDDPG sub-actor
  lstm_hidden: 64  # LSTM size of the neighbour sub-actor
  coupler_widths: [128, 128]  # hidden widths of the coupler
  sub_actor_squash: true  # tanh on each sub-actor's proposed action; false: linear proposals
  obstacle_encoder: flat  # BCDDPG obstacle sub-actor: flat (one MLP on s_o, the paper's) | per_obstacle (one MLP per obstacle slot, max-pooled over those present)
  actor_widths: [256, 256]  # hidden widths of the mlp actor
  critic_widths: [256, 256]  # value-function hidden widths
  egocentric: true  # networks see vectors in each UAV's heading frame
  final_layer_init: 0.003  # actor output layer starts in U(-x, x); null: torch default
scale_observations: true  # divide features by task constants so all are of order one
reward_scale: 0.1  # rewards reach GAE and the value function multiplied by this
clip_epsilon: 0.2  # PPO ratio clip
gae_lambda: 0.95  # GAE lambda (gamma is experiment.gamma)
entropy_coeff: 0.001  # entropy bonus weight
critic_coeff: 1.0  # value-loss weight
init_log_std: -1.0  # log std of the pre-tanh Gaussian at the start (learned, state-independent)
normalize_advantage: true  # advantages standardized per minibatch
