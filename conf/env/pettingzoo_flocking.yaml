# The flocking task through PettingZoo: our ParallelEnv under torchrl's PettingZooWrapper, B
# copies batched by SerialEnv (slower than FlockingEnv; the interop path). Evaluated on FlockingEnv.
kind: pettingzoo  # flocking | pettingzoo | vmas
n_agents: 6  # N
n_obstacles: 6  # M
num_envs: 8  # B, PettingZoo episodes stepped one after the other each step
history_length: 4  # unused: the PettingZoo observation is s only (actor must be mlp)
neighbour_history: frames  # unused, like history_length
crash_on_collision: false  # colliding UAVs keep flying and pay the penalty
crash_on_after_frames: null  # not available through PettingZoo
collision_margin: 0.0  # training collides at d1 + this and d3 + this (evaluation: d1, d3)
task: {}  # any other TaskConfig field (docs/task.md)
