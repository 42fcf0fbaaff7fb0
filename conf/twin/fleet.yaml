# flock-fleet --config conf/twin/fleet.yaml [key=value ...]   (flock_torchrl/twin/fleet.py)
n_agents: 6              # N UAVs, MAVLink systems system_id_base .. system_id_base + N - 1
n_obstacles: 6           # M obstacles of the layout
max_steps: 150           # episode length in task steps (dt = 0.05 task s)
layout_seed: 0           # the layout is rollout.layouts_td(task, 1, layout_seed); the twin uses the same
host: 127.0.0.1          # the UAVs' sockets bind here
base_port: 14580         # UAV i binds base_port + i (PX4 SITL's local port of instance i); 0: any free port
twin_host: 127.0.0.1     # where the twin (or a link relay) listens
twin_base_port: 14540    # UAV i sends to twin_base_port + i (PX4 SITL's offboard port of instance i)
twin_ports: []           # explicit twin ports per UAV, overriding twin_base_port
system_id_base: 1        # MAVLink system id of UAV 0
telemetry_rate_hz: 20.0  # LOCAL_POSITION_NED per UAV per second
heartbeat_rate_hz: 1.0   # HEARTBEAT per UAV per second (and one at every status change)
command_timeout_s: 0.5   # no fresh set-point for this long: the UAV holds its position
position_noise_m: 0.0    # std of Gaussian noise added to reported positions (m)
velocity_noise_mps: 0.0  # std of Gaussian noise added to reported velocities (m/s)
noise_seed: 0            # seed of that noise
silent_uavs: []          # fault injection: these UAVs stop sending ...
silent_after_s: .inf     # ... after this many seconds of the fleet's clock
linger_s: 0.5            # keep serving this long after the episode ends
max_lag_s: 0.1           # behind real time by more than this: the simulation pauses instead of catching up
out_dir: null            # trajectory/, metrics.json, summary.json, events.jsonl (null: nothing written)
onboard_policy: null     # a flock-export folder: onboard mode, each UAV runs that actor (twin: mode=onboard)
onboard_runtime: onnx    # onnx | torchscript
neighbour_timeout_s: 0.3 # onboard: no relayed state of the others for this long, no decision (the failsafe holds)
altitude_gain: 1.0       # onboard: vertical velocity (m/s) per metre of altitude error
autopilot: follow        # follow: any fresh set-point at once; px4: PX4's offboard rules (HOLD until a
                         # DO_SET_MODE to OFFBOARD while set-points stream; HOLD again when they stop)
scale:                   # task units <-> metres and seconds (flock_torchrl/twin/scale.py)
  metres_per_unit: 5.0   # one task unit in metres: the area is 10 m x 10 m, v_max 1.5 m/s
  seconds_per_unit: 1.0  # one task second in seconds
  altitude_m: 1.5        # flight altitude (NED down = -1.5)
  origin_north_m: 0.0    # local-frame position of the task's origin
  origin_east_m: 0.0
vehicle:                 # rotorpy multirotor (flock_torchrl/twin/vehicle.py)
  model: crazyflie       # rotorpy parameter set: crazyflie | hummingbird
  physics_rate_hz: 100.0 # integration steps per second = inner control rate (>= 50; 20 diverges)
  integrator: RK23       # scipy solve_ivp method per physics step
  aero: true             # rotor and parasitic drag
  velocity_gain: 10.0    # rotorpy's k_v (/s) of its cmd_vel loop
  hold_gain: 2.0         # position hold: velocity set-point (m/s) per metre of error
  hold_max_speed_mps: 1.0 # position hold speed limit
  wind_enu_mps: [0.0, 0.0, 0.0]  # constant wind (east, north, up)
