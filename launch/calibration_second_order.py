"""Does a second-order velocity response predict the fleet's UAVs at every horizon, where the
first-order lag fits one horizon at a time?

The model, per axis, in task units and task seconds: dv/dt = w, dw/dt = omega^2 (c - v) -
2 zeta omega w, under the set-point c in effect at the UAV (`CommandLog`), from a telemetry
sample's position and velocity and, for w, its velocity's derivative from the two samples
before. It is fitted (omega, zeta) on the first half of the twin report's calibration flights
(`conf/twin/report.yaml`: apf_spread, perfect links, lockstep) to the prediction error summed
over 1, 2, 4 and 8 steps ahead, and its error over the task model's is printed on the second half at
each horizon, beside the first-order lag fitted one and 4 steps ahead and the measured velocity
held (`results/twin/calibration_dead_time.json` has the lag with dead times); then both models
fitted at each horizon alone. Only the spans a UAV was commanded all through count
(`calibration.commanded_pairs`).

    python launch/calibration_second_order.py [out.json]
"""

from __future__ import annotations

import bisect
import json
import sys
from dataclasses import fields

import numpy as np
import yaml
from scipy.optimize import minimize

from flock_torchrl.results import write_json_atomic
from flock_torchrl.twin.calibration import (CommandLog, Sample, commanded_pairs,
                                            fit_velocity_lag, prediction_error)
from flock_torchrl.twin.report import ReportConfig, calibration_records

HORIZONS = (1, 2, 4, 8)
SUBSTEPS_PER_STEP = 10


def paired_samples(samples: dict, logs: dict, dt: float, horizon: int):
    """(sample, the one `horizon` steps later, its log, the two samples before it) for the
    `commanded_pairs` whose first sample has two before it within a step."""
    out = []
    for uav, uav_samples in samples.items():
        index = {id(sample): k for k, sample in enumerate(uav_samples)}
        for a, b, log in commanded_pairs({uav: uav_samples}, {uav: logs[uav]}, dt, horizon):
            k = index[id(a)]
            if k > 1 and a.t - uav_samples[k - 2].t <= dt:
                out.append((a, b, log, uav_samples[k - 2:k]))
    return sorted(out, key=lambda p: p[0].t)


def acceleration(a: Sample, before: list[Sample]) -> np.ndarray:
    """dv/dt at `a` from it and the two samples before (three-point backward difference, for
    any spacing)."""
    (t2, v2), (t1, v1), (t0, v0) = ((s.t - a.t, s.vel) for s in (*before, a))
    # the derivative at t0 = 0 of the parabola through the three points
    return (v1 * t2 / (t1 * (t2 - t1)) - v2 * t1 / (t2 * (t2 - t1))
            - v0 * (t1 + t2) / (t1 * t2))


class SecondOrderBatch:
    """Pairs as arrays, with the set-point in effect at each substep's midpoint."""

    def __init__(self, pairs: list[tuple[Sample, Sample, CommandLog, list[Sample]]], horizon: int):
        steps = horizon * SUBSTEPS_PER_STEP
        self.pos = np.array([a.pos for a, *_ in pairs], dtype=np.float64)
        self.vel = np.array([a.vel for a, *_ in pairs], dtype=np.float64)
        self.accel = np.array([acceleration(a, before) for a, _, _, before in pairs])
        self.target = np.array([b.pos for _, b, *_ in pairs], dtype=np.float64)
        self.h = np.array([(b.t - a.t) / steps for a, b, *_ in pairs])[:, None]
        commands = np.empty((len(pairs), steps, 2))
        for i, (a, _, log, _) in enumerate(pairs):
            for j in range(steps):
                t = a.t + (j + 0.5) * self.h[i, 0] - log.delay
                commands[i, j] = log.commands[bisect.bisect_right(log.times, t) - 1]
        self.commands = commands

    def error(self, omega: float, zeta: float) -> float:
        """Mean distance between each later sample and its prediction (RK4 per substep)."""
        pos, vel, accel, h = self.pos.copy(), self.vel.copy(), self.accel.copy(), self.h

        def deriv(v, w, c):
            return w, omega ** 2 * (c - v) - 2 * zeta * omega * w

        for j in range(self.commands.shape[1]):
            c = self.commands[:, j]
            k1v, k1w = deriv(vel, accel, c)
            k2v, k2w = deriv(vel + h / 2 * k1v, accel + h / 2 * k1w, c)
            k3v, k3w = deriv(vel + h / 2 * k2v, accel + h / 2 * k2w, c)
            k4v, k4w = deriv(vel + h * k3v, accel + h * k3w, c)
            pos = pos + h / 6 * (vel + 2 * (vel + h / 2 * k1v) + 2 * (vel + h / 2 * k2v)
                                 + (vel + h * k3v))
            vel = vel + h / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
            accel = accel + h / 6 * (k1w + 2 * k2w + 2 * k3w + k4w)
        return float(np.linalg.norm(pos - self.target, axis=-1).mean())


def fit_second_order(batches: list[SecondOrderBatch], start=(20.0, 0.5)) -> tuple[float, float]:
    """(omega, zeta) minimising the prediction error summed over `batches` (omega > 0,
    zeta >= 0)."""
    def loss(x):
        omega, zeta = float(np.exp(x[0])), abs(float(x[1]))
        return sum(b.error(omega, zeta) for b in batches)

    result = minimize(loss, [np.log(start[0]), start[1]], method="Nelder-Mead",
                      options={"xatol": 1e-4, "fatol": 1e-9, "maxiter": 400})
    return float(np.exp(result.x[0])), abs(float(result.x[1]))


def main(out: str | None = None) -> None:
    keys = {f.name for f in fields(ReportConfig)}
    settings = yaml.safe_load(open("conf/twin/report.yaml"))
    cfg = ReportConfig(**{k: v for k, v in settings.items() if k in keys and k != "variants"})
    samples, logs, dt = calibration_records(cfg)
    by_horizon = {h: paired_samples(samples, logs, dt, h) for h in HORIZONS}
    split = by_horizon[1][len(by_horizon[1]) // 2][0].t
    first = {h: [p for p in by_horizon[h] if p[0].t < split] for h in HORIZONS}
    second = {h: [p for p in by_horizon[h] if p[0].t >= split] for h in HORIZONS}
    omega, zeta = fit_second_order([SecondOrderBatch(first[h], h) for h in HORIZONS])
    lags = {f"first_order_fit_{h}_steps": fit_velocity_lag([p[:3] for p in first[h]], dt)
            for h in (1, 4)}
    rows = {"second_order": {"omega_per_task_s": omega, "zeta": zeta}, "velocity_held": {},
            **{name: {"alpha": alpha} for name, alpha in lags.items()}}
    for h in HORIZONS:
        test = [p[:3] for p in second[h]]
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
            "first_order_alpha": fit_velocity_lag([p[:3] for p in first[h]], dt)}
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
