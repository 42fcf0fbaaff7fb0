# TD3: twin critics, target-policy smoothing, delayed actor updates (torchrl TD3Loss).
_target_: flock_torchrl.algorithms.td3.TD3  # the Algorithm class
name: td3  # names the run folder
actor: bcddpg  # bcddpg (sub-actors + LSTM + coupler) | mlp
network:
  activation: relu  # hidden activation
  critic_activation: null  # the critic's (value's) hidden activation; null: activation
  sub_actor_widths: [64, 64]  # hidden widths of each BCDDPG sub-actor
  lstm_hidden: 64  # LSTM size of the neighbour sub-actor
  coupler_widths: [128, 128]  # hidden widths of the coupler
  sub_actor_squash: true  # tanh on each sub-actor's proposed action; false: linear proposals
  obstacle_encoder: flat  # BCDDPG obstacle sub-actor: flat (one MLP on s_o, the paper's) | per_obstacle (one MLP per obstacle slot, max-pooled over those present)
  actor_widths: [256, 256]  # hidden widths of the mlp actor
  critic_widths: [256, 256]  # Q(s_i, a_i) hidden widths (each twin critic)
  egocentric: true  # networks see vectors in each UAV's heading frame
  final_layer_init: 0.003  # output layers of actor and critic start in U(-x, x); null: torch default
noise_sigma_init: 0.15  # Gaussian exploration noise std at the start (independent per UAV)
noise_sigma_end: 0.03  # ... after noise_anneal_fraction of experiment.total_frames
noise_anneal_fraction: 0.5
scale_observations: true  # divide features by task constants so all are of order one
reward_scale: 0.1  # rewards reach the critics multiplied by this
action_penalty: 0.01  # weight of mean(max(|pre-tanh action| - action_penalty_free, 0)^2) in the actor loss; 0: off
action_penalty_free: 0.0  # |pre-tanh action| the penalty spares; 0: penalize all (pulls speed towards v_max / 2)
action_penalty_slow_free: null  # the slow end of the range spared for the speed action: [-this, action_penalty_free] (action_mode heading); smaller makes hovering cost; null: action_penalty_free
proposal_penalty: 0.0  # weight of the same penalty on the pre-tanh proposals of the sub-actors (actor bcddpg, sub_actor_squash true); keeps them off the flat tails, where a proposal is a constant; 0: off
policy_average_tau: 0.0  # > 0: the deployed and evaluated policy is an exponential average of the actor's weights, this rate per update (the online actor explores; its periodic F1 is logged as eval_online/); 0: the actor itself
behaviour_critic_weight: 0.0  # > 0 (actor bcddpg, squashed proposals): a three-headed critic learns the target, neighbour and obstacle parts of the reward, and each sub-actor's proposal climbs its own head, with this weight beside the actor loss; 0: off (the paper's BCDDPG)
proposals_detached: false  # true (needs behaviour_critic_weight > 0): the coupler reads the proposals detached, so each sub-actor learns from its behaviour head alone, not from Q through the coupler
num_critics: 2  # twin critics; the target is the smallest estimate
policy_noise: 0.2  # std of the clipped noise on the target actor's action
noise_clip: 0.5  # that noise lies in [-noise_clip, noise_clip]
policy_delay: 2  # actor and target updates every policy_delay critic updates
