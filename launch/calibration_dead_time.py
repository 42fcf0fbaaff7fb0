"""Does a dead time make the digital model's first-order lag fit the fleet at every horizon?

Flies the twin report's calibration flights (`conf/twin/report.yaml`: apf_spread, perfect links,
lockstep), then, for each dead time d (task steps, added to when a set-point takes effect at the
UAV), fits the lag alpha one step and 4 steps ahead on the first half of the samples and prints
the fitted model's prediction error over the task model's on the second half, 1, 2, 4 and 8 steps
ahead.

    python launch/calibration_dead_time.py [out.json]
"""

from __future__ import annotations

import copy
import json
import sys
from dataclasses import fields

import yaml

from flock_torchrl.results import write_json_atomic
from flock_torchrl.twin.calibration import commanded_pairs, fit_velocity_lag, prediction_error
from flock_torchrl.twin.report import ReportConfig, calibration_records

DEAD_TIMES = (0, 0.5, 1, 1.5, 2, 3)
FIT_HORIZONS = (1, 4)
TEST_HORIZONS = (1, 2, 4, 8)


def main(out: str | None = None) -> None:
    keys = {f.name for f in fields(ReportConfig)}
    settings = yaml.safe_load(open("conf/twin/report.yaml"))
    cfg = ReportConfig(**{k: v for k, v in settings.items() if k in keys and k != "variants"})
    samples, logs, dt = calibration_records(cfg)

    def pairs_at(horizon: int, dead: float):
        delayed = {id(log): copy.copy(log) for log in logs.values()}
        for log in delayed.values():
            log.delay += dead * dt
        # chosen with the logs as flown, so the same pairs for every d
        return [(a, b, delayed[id(log)]) for a, b, log in commanded_pairs(samples, logs, dt,
                                                                          horizon)]

    rows = []
    for dead in DEAD_TIMES:
        for fit_horizon in FIT_HORIZONS:
            fit_on = pairs_at(fit_horizon, dead)
            split = fit_on[len(fit_on) // 2][0].t
            alpha = fit_velocity_lag([p for p in fit_on if p[0].t < split], dt)
            row = {"dead_time_steps": dead, "fit_horizon_steps": fit_horizon, "alpha": alpha}
            for horizon in TEST_HORIZONS:
                fitted = prediction_error([p for p in pairs_at(horizon, dead) if p[0].t >= split],
                                          alpha, dt)
                task = prediction_error([p for p in pairs_at(horizon, 0) if p[0].t >= split],
                                        1.0, dt)
                row[f"error_ratio_{horizon}_steps"] = fitted / task
            print(json.dumps({k: round(v, 4) for k, v in row.items()}), flush=True)
            rows.append(row)
    if out:
        write_json_atomic(out, {"command": "python launch/calibration_dead_time.py " + out,
                                "calibration_layout_seeds": sorted({s for s, _ in samples}),
                                "rows": rows})


if __name__ == "__main__":
    main(*sys.argv[1:])
