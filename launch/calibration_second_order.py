"""Does a second-order velocity response predict the fleet's UAVs at every horizon, where the
first-order lag fits one horizon at a time?

The model, per axis, in task units and task seconds: dv/dt = w, dw/dt = omega^2 (c - v) -
2 zeta omega w, under the set-point c in effect at the UAV (`CommandLog`), from a telemetry
sample's position and velocity and, for w, its velocity's derivative from the two samples
before (`calibration.set_accelerations`). It is fitted (omega, zeta) on the first half of the
twin report's calibration flights (`conf/twin/report.yaml`: apf_spread, perfect links,
lockstep) to the prediction error summed over 1, 2, 4 and 8 steps ahead
(`calibration.fit_second_order`, which the twin's `calibration_model: second_order` runs
online), and its error over the task model's is printed on the second half at each horizon,
beside the first-order lag fitted one and 4 steps ahead and the measured velocity held
(`results/twin/calibration_dead_time.json` has the lag with dead times); then both models
fitted at each horizon alone. Only the spans a UAV was commanded all through count
(`calibration.commanded_pairs`).

    python launch/calibration_second_order.py [out.json]
"""

from __future__ import annotations

import json
import sys
from dataclasses import fields

import yaml

from flock_torchrl.results import write_json_atomic
from flock_torchrl.twin.calibration import SECOND_ORDER_HORIZONS as HORIZONS
from flock_torchrl.twin.calibration import (SecondOrderBatch, fit_second_order, fit_velocity_lag,
                                            prediction_error, second_order_pairs,
                                            set_accelerations)
from flock_torchrl.twin.report import ReportConfig, calibration_records


def main(out: str | None = None) -> None:
    keys = {f.name for f in fields(ReportConfig)}
    settings = yaml.safe_load(open("conf/twin/report.yaml"))
    cfg = ReportConfig(**{k: v for k, v in settings.items() if k in keys and k != "variants"})
    samples, logs, dt = calibration_records(cfg)
    set_accelerations(samples, dt)
    by_horizon = {h: second_order_pairs(samples, logs, dt, h) for h in HORIZONS}
    split = by_horizon[1][len(by_horizon[1]) // 2][0].t
    first = {h: [p for p in by_horizon[h] if p[0].t < split] for h in HORIZONS}
    second = {h: [p for p in by_horizon[h] if p[0].t >= split] for h in HORIZONS}
    omega, zeta = fit_second_order([SecondOrderBatch(first[h], h) for h in HORIZONS])
    lags = {f"first_order_fit_{h}_steps": fit_velocity_lag(first[h], dt)
            for h in (1, 4)}
    rows = {"second_order": {"omega_per_task_s": omega, "zeta": zeta}, "velocity_held": {},
            **{name: {"alpha": alpha} for name, alpha in lags.items()}}
    for h in HORIZONS:
        test = second[h]
        task = prediction_error(test, 1.0, dt)
        rows["second_order"][f"error_ratio_{h}_steps"] = \
            SecondOrderBatch(second[h], h).error(omega, zeta) / task
        rows["velocity_held"][f"error_ratio_{h}_steps"] = prediction_error(test, 1e-9, dt) / task
        for name, alpha in lags.items():
            rows[name][f"error_ratio_{h}_steps"] = prediction_error(test, alpha, dt) / task
    # each model fitted at one horizon alone: does its fit depend on the horizon?
    rows["fitted_per_horizon"] = {}
    for h in HORIZONS:
        omega_h, zeta_h = fit_second_order([SecondOrderBatch(first[h], h)])
        rows["fitted_per_horizon"][f"{h}_steps"] = {
            "omega_per_task_s": omega_h, "zeta": zeta_h,
            "first_order_alpha": fit_velocity_lag(first[h], dt)}
    for name, row in rows.items():
        print(name, json.dumps({k: round(v, 4) if isinstance(v, float) else
                                {kk: round(vv, 4) for kk, vv in v.items()}
                                for k, v in row.items()}), flush=True)
    if out:
        write_json_atomic(out, {"command": "python launch/calibration_second_order.py " + out,
                                "calibration_layout_seeds": sorted({s for s, _ in samples}),
                                "dt_task_s": dt, "pairs_tested": {h: len(second[h])
                                                                  for h in HORIZONS},
                                "models": rows})


if __name__ == "__main__":
    main(*sys.argv[1:])
