# VMAS's own flocking scenario through torchrl's VmasEnv (not our task: VMAS's rules and rewards).
kind: vmas  # flocking | pettingzoo | vmas
scenario: flocking  # the VMAS scenario
n_agents: 6  # agents of the scenario
num_envs: 64  # B, vectorized VMAS environments
max_steps: 150  # episode length
scenario_kwargs: {}  # other arguments of the scenario
n_obstacles: 0  # unused by VMAS scenarios
history_length: 4  # unused: only the flocking task has a neighbour history (actor must be mlp)
neighbour_history: frames  # unused, like history_length
crash_on_collision: false  # unused by VMAS scenarios
crash_on_after_frames: null  # unused by VMAS scenarios
collision_margin: 0.0  # unused by VMAS scenarios (must stay 0)
task: {}  # unused by VMAS scenarios
