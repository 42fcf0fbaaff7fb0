# The training task: FlockingEnv with the neighbour-history window BCDDPG's LSTM reads.
kind: flocking  # flocking (FlockingEnv) | pettingzoo | vmas (docs/algorithms.md)
n_agents: 6  # N
n_obstacles: 6  # M (paper trains on 6)
num_envs: 64  # B, episodes collected at once
history_length: 4  # steps of neighbour observations in the window (paper: 4)
neighbour_history: frames  # frames: each step's s_c (the paper's) | tracks: the present neighbours followed back over the window
crash_on_collision: false  # colliding UAVs keep flying and pay the penalty; evaluation always crashes
crash_on_after_frames: null  # curriculum: from this frame on, collisions crash (null: never)
collision_margin: 0.0  # training and validation collide at d1 + this and d3 + this (final evaluation: d1, d3)
# any other TaskConfig field (docs/task.md). The training reward weighs progress (r1) 200
# instead of Table I's 100: at 100 a connected UAV loses nothing by waiting (r3 + r4 = 0)
# and policies learn to fly slowly (docs/training.md, Results). Metrics do not use rewards.
task: {rewards: {approach: 200.0}}
