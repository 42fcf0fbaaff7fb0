# The default experiment: BCDDPG on N = 6, M = 6 within a 40-minute budget on 2 CPU cores.
# For BCDDPG and DDPG on env=flocking, conf/config.yaml adds the recipe of conf/recipe/ (a
# collision margin, the restart rule, a weight-averaged actor, ...); experiment=r200 is
# this file without it.
total_frames: 2000000  # env frames (one frame: one step of one episode of N UAVs)
max_wall_minutes: 40  # training stops here at the latest (periodic evaluations included)
stop_after_frames: null  # end this invocation earlier; resume continues the same run
stop_without_arrival_frames: null  # stop the run (checkpointed, no final eval) if no training episode arrived by here (a run that learned had its first at 0.71M)
restart_without_onset_frames: null  # a new attempt (new networks, buffer, noise, env seed; the same run, logs and frame budget) if no periodic evaluation of this attempt reached onset_f1 by this many of its frames: late starts end worse (docs/training.md)
onset_f1: 0.1  # F1 of a periodic evaluation (the deployed or the online actor) that counts as the onset of learning
max_restarts: 1  # attempts after the first, at most; attempt k trains with seed + 100000 k
frames_per_batch: 1024  # frames per collection (num_envs x steps)
updates_per_batch: 8  # optimizer updates after each collection
warmup_frames: 4096  # frames collected before the first update
batch_size: 500  # agent transitions per update (paper: 500)
buffer_size: 100000  # agent transitions kept (paper: 1e5)
gamma: 0.9  # discount (paper: 0.9)
actor_lr: 0.001  # (paper: 1e-3)
critic_lr: 0.005  # (paper: 5e-3)
lr_end_fraction: 1.0  # learning rates fall linearly to this fraction of theirs at total_frames; 1: constant
tau: 0.01  # soft target update rate (paper: 0.01)
max_grad_norm: 10.0  # gradient-norm clip for each optimizer; null: no clipping
collector_workers: 1  # > 1: that many collector processes (MultiSyncCollector), env.num_envs episodes each
eval_every_frames: 50000  # periodic evaluation (deterministic policy, crashes on)
eval_episodes: 100  # episodes of each periodic evaluation, M = env.n_obstacles (eval_on=protocol: in all, an equal share at each M)
eval_seed: 2000000  # layout seed of the periodic evaluation
eval_on: training  # the periodic evaluation (and the kept actor's choice) flies: training, the training task (env.collision_margin included) | task, the task's own d1 and d3 as flock-eval flies them | protocol, the task at every M of final_eval_obstacles, an equal share of eval_episodes each
checkpoint_every_frames: 50000  # also at the end and on SIGINT / SIGTERM
keep_checkpoints: 3  # newest checkpoints kept
final_eval: true  # evaluate the trained policy (flock-eval protocol) when training ends
select_best: true  # that policy is the periodic evaluation's best (policy_best.pt), not the last
select_best_max_f7: null  # the best: the best F1 among periodic evaluations with F7 <= this (a tight flock), when any has; null: of all
select_best_min_f1: null  # with select_best_max_f7: an evaluation counts as within the F7 limit only if its F1 is at least this too (evaluations before learning fly near the start and are often tight); null: any F1
final_eval_episodes: 500  # episodes per M (paper: 500)
final_eval_obstacles: [5, 6, 7, 8, 9, 10]  # M of the final evaluation (paper: 5..10)
final_eval_compare: [apf_tight, apf_spread]  # baselines flown on the same layouts
