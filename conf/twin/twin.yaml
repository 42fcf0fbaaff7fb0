# flock-twin --config conf/twin/twin.yaml [key=value ...]   (flock_torchrl/twin/server.py)
n_agents: 6              # must match the fleet
n_obstacles: 6
max_steps: 150
layout_seed: 0           # the twin knows the scene: rollout.layouts_td(task, 1, layout_seed)
host: 127.0.0.1          # the twin's sockets bind here (0.0.0.0 for a fleet on the network)
base_port: 14540         # UAV i's telemetry arrives at base_port + i; 0: any free ports
ports: []                # explicit ports per UAV, overriding base_port
system_id_base: 1        # MAVLink system id of UAV 0 (telemetry from another id is logged, ignored)
system_id: 255           # the twin's own MAVLink system id
mode: central            # central: compute and send every UAV's set-point; monitor: estimate only;
                         # onboard: relay the others' estimates to each UAV, which runs its exported actor
policy: apf_spread       # a registered controller (greedy, apf_tight, apf_spread, olfati_saber) or a trained run/policy.pt
stale_after_s: 0.3       # newest sample older than this: the UAV is stale and gets no set-point
desync_innovation: 0.05  # task units: a position innovation above this ...
desync_samples: 3        # ... this many samples in a row flags desync
heartbeat_rate_hz: 1.0   # the twin's HEARTBEAT to each UAV it has heard from
timesync_rate_hz: 1.0    # TIMESYNC requests (clock offset and round trip per UAV)
altitude_gain: 1.0       # vertical set-point (m/s) per metre of altitude error
duration_s: 60.0         # the twin stops after this long ...
done_linger_s: 0.5       # ... or this long after every UAV reported arrived or collided
out_dir: null            # events.jsonl, ticks.jsonl, summary.json (null: nothing written)
ready_file: null         # {"ports": [...]} written once the sockets are bound
velocity_lag: 1.0        # the digital model's velocity response per task step (1: the task's instant one;
                         # < 1: FlockingEnv's first-order lag, e.g. a calibration's fit)
velocity_omega: null     # the second-order response instead (per task second; velocity_lag must be 1)
velocity_zeta: 0.41      # ... its damping
calibrate_after_steps: 0 # fit the digital model to the telemetry after this many control steps (0: never)
calibration_model: lag   # ... lag: velocity_lag | second_order: velocity_omega and velocity_zeta
calibration_horizon_steps: 1 # the lag's fit minimises the prediction error this many task steps ahead
predict_with_model: false # mirror each UAV where the digital model puts it when the next set-point
                         # arrives (half the TIMESYNC round trip on), under the set-points in flight;
                         # false: the Kalman filter's constant-velocity estimate at the present
engage_offboard: false   # central mode: arm each PX4 UAV set-points stream to and switch it to OFFBOARD
engage_retry_s: 0.5      # ... again after this long while its HEARTBEAT says another mode
continual:               # continual update of a trained policy on flown transitions (twin/continual.py)
  checkpoint: null       # the policy's training run or checkpoint (critic, optimizers); null: off
  updates_per_step: 1    # optimizer updates per control step
  batch_size: 256        # agent transitions per update
  buffer_size: 100000    # agent transitions kept
  warmup: 300            # agent transitions before the first update
  push_every_steps: 20   # control steps between copies of the updated actor into the policy in service
  background: false      # the updates in a thread beside the control loop (same budget), not inside it
estimator:               # constant-velocity Kalman filter (flock_torchrl/twin/estimator.py)
  accel_std: 2.0         # task units/s^2 of white-noise acceleration
  position_std: 0.002    # task units, std of a reported position
  velocity_std: 0.01     # task units/s, std of a reported velocity
scale:                   # must match the fleet's (flock_torchrl/twin/scale.py)
  metres_per_unit: 5.0
  seconds_per_unit: 1.0
  altitude_m: 1.5
  origin_north_m: 0.0
  origin_east_m: 0.0
