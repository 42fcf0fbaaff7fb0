# python -m flock_torchrl.twin.report --config conf/twin/report.yaml --out results/twin/sim_to_real
# (flock_torchrl/twin/report.py). Lockstep flights: reproducible, independent of machine load.
latencies_s: [0.0, 0.05, 0.1, 0.2]  # one-way, both directions of every UAV's link
losses: [0.0, 0.01, 0.05]            # i.i.d. loss, both directions
layouts: 4                           # flights per variant and link setting, seeds layout_seed ..
layout_seed: 700000
digital_model_layouts: 200           # the digital models also fly layouts layout_seed .. + 199 (the
                                     # fleet's first): F1 to +-0.05; null: the fleet's layouts only
n_agents: 6
n_obstacles: 6
max_steps: 150                       # task steps of every flight and digital-model episode
# The flock flies the task at half speed (one task second = 2 s, v_max = 0.75 m/s): at
# seconds_per_unit 1 the Crazyflie's response lag (about 4 task steps) leaves apf_spread 0.33 of
# its FlockingEnv F1 with exact state and no network (docs/digital_twin.md).
scale: {seconds_per_unit: 2.0}
calibration_policy: apf_spread       # flown on perfect links to fit the digital model's lag
calibration_layouts: 4
calibration_seed: 100
calibration_horizon_steps: 1         # fit the lag to predict the next telemetry sample
calibration_model: lag               # lag | second_order (omega and zeta, 1-8 steps ahead;
                                     # velocity_lag must then be null)
velocity_lag: 0.128                  # the lag the twin-trained policy was trained with (the fit of
                                     # these calibration flights when it was made, with the samples
                                     # of uncommanded UAVs; without them 0.179); null: the fit
workers: 2                           # processes flying the (variant, link setting) cells at once
# conditions: [latency_s, loss] pairs a variant flies (null: the whole grid); a flight takes
# 5-30 s of one core
variants:
  - {name: apf_spread, policy: apf_spread}
  - name: apf_spread_twin
    policy: apf_spread
    twin: {velocity_lag: calibrated, predict_with_model: true}
  - name: bcddpg_uncalibrated        # the task-trained actor, the twin on the task's model
    policy: results/train_r200/bcddpg_seed2_best.pt
  - name: bcddpg_task_trained
    policy: results/train_r200/bcddpg_seed2_best.pt
    twin: {velocity_lag: calibrated, predict_with_model: true}
  - name: bcddpg_twin_trained        # fine-tuned on the calibrated model (results/twin/README.md)
    policy: results/twin/bcddpg_twin_seed2_best.pt
    twin: {velocity_lag: calibrated, predict_with_model: true}
  - name: bcddpg_continual           # the task-trained actor, updated as the fleet flies: the
    policy: results/train_r200/bcddpg_seed2_best.pt   # learner (critic) of the fine-tuning run
    twin:                            # goes on through the 4 missions of its link setting
      velocity_lag: calibrated
      predict_with_model: true
      continual: {checkpoint: results/twin/bcddpg_twin_seed2_learner.pt, warmup: 300,
                  updates_per_step: 1, batch_size: 256, push_every_steps: 20}
