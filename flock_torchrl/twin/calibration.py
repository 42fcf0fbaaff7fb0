"""The digital model's velocity response, its prediction of a UAV, and its calibration.

The task's model (FlockingEnv) moves a UAV at the commanded velocity at once. A multirotor's
velocity lags its set-point, so the digital model (`VelocityModel`) carries one of FlockingEnv's
responses: the first-order lag (`TaskConfig.velocity_lag` = alpha): per task step dt,
`v' = v + alpha (c - v)`, `p' = p + v' dt`, and for a fraction h of a step
`alpha_h = 1 - (1 - alpha)^(h / dt)` (alpha = 1 is the task's model; the time constant is
-dt / ln(1 - alpha)); or the second-order response (`velocity_omega` = omega, `velocity_zeta` =
zeta): dv/dt = w, dw/dt = omega^2 (c - v) - 2 zeta omega w, integrated exactly, which a
multirotor follows more closely (an underdamped step response; docs/digital_twin.md). It needs
w at the sample a prediction starts from: the velocity's derivative from that sample and the two
before it (`Sample.accel`, `set_accelerations`).

`predict` carries a UAV from one telemetry sample to a later time under the set-points in
effect at the UAV meanwhile (each takes effect when it arrives: sent time plus the downlink
delay). Calibration fits the model to a flight's telemetry by minimising the error of predicting
each sample from an earlier one, over the spans a UAV was commanded all through
(`commanded_pairs`: not after its last set-point, when it has arrived, crashed or holds), and
reports the task model's and the fitted model's prediction errors on held-out samples
(`calibrate`): the lag is fitted `horizon_steps` task steps ahead (`fit_velocity_lag`; a
first-order lag fits one horizon at a time), the second-order response to 1, 2, 4 and 8 steps
ahead together (`fit_second_order`).

```
python -m flock_torchrl.twin.calibration runs/flight/twin/telemetry.jsonl
```
prints alpha fitted on the first half of the samples and both models' errors on the second half
(`--model second_order`: omega and zeta).
"""

from __future__ import annotations

import argparse
import bisect
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.optimize import minimize, minimize_scalar

from flock_torchrl.dynamics import second_order_exp
from flock_torchrl.task import TaskConfig

from flock_torchrl.twin.config import reports_config_errors

MIN_ALPHA = 1e-3
SECOND_ORDER_HORIZONS = (1, 2, 4, 8)  # task steps ahead the second-order fit predicts
SUBSTEPS_PER_STEP = 10  # RK4 substeps per task step of the second-order fit
MODELS = ("lag", "second_order")


@dataclass(frozen=True)
class VelocityModel:
    """The digital model's velocity response: the first-order lag `alpha` per task step (1: the
    task's instant response) or, with `omega` (per task second), the second-order response of
    damping `zeta`; `task_keys()` are the `TaskConfig` fields that make FlockingEnv fly it, and
    `TaskConfig`'s rules check them (`TaskConfigError`, a ValueError, names the bad one)."""

    alpha: float = 1.0
    omega: float | None = None
    zeta: float = 0.41

    def __post_init__(self) -> None:
        TaskConfig(**self.task_keys()).validate()

    @property
    def is_task_model(self) -> bool:
        return self.omega is None and self.alpha == 1

    def task_keys(self) -> dict:
        return {"velocity_lag": self.alpha, "velocity_omega": self.omega,
                "velocity_zeta": self.zeta}

    def describe(self) -> str:
        if self.omega is not None:
            return f"second-order, omega {self.omega:.4g}, zeta {self.zeta:.4g}"
        return f"velocity lag {self.alpha:.4g}"


TASK_MODEL = VelocityModel()  # the task's instant response


def as_model(model: VelocityModel | float) -> VelocityModel:
    """`model`, or the first-order lag of that alpha."""
    return model if isinstance(model, VelocityModel) else VelocityModel(alpha=float(model))


@dataclass
class CommandLog:
    """The set-points sent to one UAV at `times` (ascending, task units/s); each is in effect
    at the UAV from its time plus `delay` (the downlink's, as last estimated) on."""

    times: list[float] = field(default_factory=list)
    commands: list[np.ndarray] = field(default_factory=list)
    delay: float = 0.0

    def add(self, sent_time: float, command: np.ndarray) -> None:
        self.times.append(sent_time)
        self.commands.append(np.asarray(command, dtype=np.float64))

    @property
    def first_effective(self) -> float:
        return self.times[0] + self.delay if self.times else math.inf

    def commanded_until(self, dt: float) -> float:
        """The end of the last set-point's control period at the UAV; after it the UAV is not
        commanded (arrived, crashed or holding) and the model does not describe it."""
        return self.times[-1] + self.delay + dt if self.times else -math.inf

    def pieces(self, t0: float, t1: float) -> list[tuple[float, float, np.ndarray | None]]:
        """`(start, end, command)` covering [t0, t1]; command None before the first one."""
        t0, t1 = t0 - self.delay, t1 - self.delay  # on the sending clock
        k = bisect.bisect_right(self.times, t0) - 1
        out, start = [], t0
        while start < t1:
            nxt = self.times[k + 1] if k + 1 < len(self.times) else math.inf
            end = min(t1, nxt)
            if end > start:
                out.append((start + self.delay, end + self.delay,
                            self.commands[k] if k >= 0 else None))
            start, k = end, k + 1
        return out


def predict(pos: np.ndarray, vel: np.ndarray, t0: float, t1: float, log: CommandLog,
            model: VelocityModel | float, dt: float,
            accel: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Position and velocity at `t1` of a UAV at (`pos`, `vel`) at `t0`, by the digital model
    (a `VelocityModel`, or the lag alpha per `dt`) under the set-points of `log` (none yet:
    constant velocity); `accel`: dv/dt at `t0` for the second-order response (None: 0)."""
    pos, vel, _ = predict_motion(pos, vel, t0, t1, log, model, dt, accel)
    return pos, vel


def predict_motion(pos: np.ndarray, vel: np.ndarray, t0: float, t1: float, log: CommandLog,
                   model: VelocityModel | float, dt: float, accel: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`predict`, and dv/dt at `t1` (zero but for the second-order response)."""
    model = as_model(model)
    pos, vel = np.array(pos, dtype=np.float64), np.array(vel, dtype=np.float64)
    accel = np.zeros_like(vel) if accel is None or model.omega is None \
        else np.array(accel, dtype=np.float64)
    for start, end, command in log.pieces(t0, t1):
        span = end - start
        if command is None:
            pos = pos + vel * span
            continue
        if model.omega is not None:
            if span <= 0:  # a piece that rounding closed (its ends moved by the delay)
                continue
            phi, mean = (m.numpy() for m in second_order_exp(model.omega, model.zeta, span))
            x = vel - command
            pos = pos + span * (command + mean[0, 0] * x + mean[0, 1] * accel)
            vel, accel = (command + phi[0, 0] * x + phi[0, 1] * accel,
                          phi[1, 0] * x + phi[1, 1] * accel)
            continue
        steps = max(1, math.ceil(span / dt - 1e-9))
        h = span / steps
        a = 1.0 - (1.0 - model.alpha) ** (h / dt) if model.alpha < 1 else 1.0
        for _ in range(steps):
            vel = vel + a * (command - vel)
            pos = pos + vel * h
    return pos, vel, accel


@dataclass
class Sample:
    t: float  # twin clock, when the UAV measured it
    pos: np.ndarray  # task units
    vel: np.ndarray
    accel: np.ndarray | None = None  # dv/dt, from this sample and the two before (None: unknown)


def acceleration(a: Sample, before: list[Sample]) -> np.ndarray:
    """dv/dt at `a` from it and the two samples before (three-point backward difference, for
    any spacing)."""
    (t2, v2), (t1, v1), (t0, v0) = ((s.t - a.t, s.vel) for s in (*before, a))
    # the derivative at t0 = 0 of the parabola through the three points
    return (v1 * t2 / (t1 * (t2 - t1)) - v2 * t1 / (t2 * (t2 - t1))
            - v0 * (t1 + t2) / (t1 * t2))


def accel_from_history(history: list[Sample], dt: float) -> np.ndarray | None:
    """dv/dt at the newest of one UAV's samples `history` (by time), when the two before it lie
    within two task steps `dt` of it (one sample per step, or a lost one at twice the rate) at
    distinct times; else None."""
    if len(history) < 3 or history[-1].t - history[-3].t > 2 * dt + 1e-9 \
            or not history[-3].t < history[-2].t < history[-1].t:
        return None
    return acceleration(history[-1], history[-3:-1])


def set_accelerations(samples: dict[int, list[Sample]], dt: float) -> None:
    """Every sample's `accel` from the two before it (`accel_from_history`), in place."""
    for uav_samples in samples.values():
        for k, sample in enumerate(uav_samples):
            sample.accel = accel_from_history(uav_samples[max(0, k - 2):k + 1], dt)


def sample_pairs(samples: list[Sample], horizon: float,
                 tolerance: float) -> list[tuple[Sample, Sample]]:
    """Pairs of one UAV's samples: each with the later one nearest to `horizon` after it,
    if within `tolerance` of that."""
    times = [s.t for s in samples]
    pairs = []
    for k, a in enumerate(samples):
        j = bisect.bisect_left(times, a.t + horizon, lo=k + 1)
        best = min((i for i in (j - 1, j) if k < i < len(samples)),
                   key=lambda i: abs(times[i] - a.t - horizon), default=None)
        if best is not None and abs(times[best] - a.t - horizon) <= tolerance:
            pairs.append((a, samples[best]))
    return pairs


def commanded_pairs(samples: dict, logs: dict, dt: float,
                    horizon_steps: float) -> list[tuple[Sample, Sample, CommandLog]]:
    """Every UAV's sample pairs `horizon_steps` task steps apart (within dt / 2) whose span the
    UAV was commanded all through, with its log; by the first sample's time."""
    pairs = [(a, b, logs[uav]) for uav, s in samples.items()
             for a, b in sample_pairs(s, horizon_steps * dt, dt / 2)
             if logs[uav].first_effective <= a.t and b.t <= logs[uav].commanded_until(dt)]
    return sorted(pairs, key=lambda p: p[0].t)


def prediction_error(pairs: list[tuple[Sample, Sample, CommandLog]],
                     model: VelocityModel | float, dt: float) -> float:
    """Mean distance (task units) between each sample and its prediction from the one before
    (by `model`, a `VelocityModel` or the lag alpha, from the first sample's `accel`)."""
    if not pairs:
        return math.nan
    model = as_model(model)
    return float(np.mean([np.linalg.norm(predict(a.pos, a.vel, a.t, b.t, log, model, dt,
                                                 a.accel)[0] - b.pos) for a, b, log in pairs]))


def fit_velocity_lag(pairs: list[tuple[Sample, Sample, CommandLog]], dt: float) -> float:
    """The alpha in [MIN_ALPHA, 1] with the smallest `prediction_error` on `pairs`."""
    if not pairs:
        raise ValueError("no pair of consecutive samples to fit alpha on")
    result = minimize_scalar(lambda a: prediction_error(pairs, a, dt), bounds=(MIN_ALPHA, 1.0),
                             method="bounded", options={"xatol": 1e-4})
    best = float(result.x)
    return 1.0 if prediction_error(pairs, 1.0, dt) <= result.fun else best


class SecondOrderBatch:
    """Sample pairs `horizon` steps apart (each first sample with its `accel`) as arrays, with
    the set-point in effect at each RK4 substep's midpoint: the second-order fit's error
    for any (omega, zeta) in one vectorised pass."""

    def __init__(self, pairs: list[tuple[Sample, Sample, CommandLog]], horizon: int):
        steps = horizon * SUBSTEPS_PER_STEP
        self.pos = np.array([a.pos for a, *_ in pairs], dtype=np.float64)
        self.vel = np.array([a.vel for a, *_ in pairs], dtype=np.float64)
        self.accel = np.array([a.accel for a, *_ in pairs], dtype=np.float64)
        self.target = np.array([b.pos for _, b, _ in pairs], dtype=np.float64)
        self.h = np.array([(b.t - a.t) / steps for a, b, _ in pairs])[:, None]
        commands = np.empty((len(pairs), steps, 2))
        for i, (a, _, log) in enumerate(pairs):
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


def second_order_pairs(samples: dict, logs: dict, dt: float,
                       horizon_steps: int) -> list[tuple[Sample, Sample, CommandLog]]:
    """The `commanded_pairs` whose first sample has its `accel` (`set_accelerations`)."""
    return [p for p in commanded_pairs(samples, logs, dt, horizon_steps)
            if p[0].accel is not None]


def calibrate(samples: dict[int, list[Sample]], logs: dict[int, CommandLog], dt: float,
              horizon_steps: int = 1, min_pairs: int = 20, model: str = "lag") -> dict:
    """Fit the digital model on the first half (in time) of the samples; on the second half,
    the task model's and the fitted model's errors one step ahead (the next sample, about dt
    later) and at the fit's horizons. `model` lag: alpha, fitted `horizon_steps` task steps
    ahead; second_order: omega and zeta, fitted 1, 2, 4 and 8 steps ahead together (the
    samples' `accel` set here). Only spans the UAV was commanded all through count
    (`commanded_pairs`)."""
    if model not in MODELS:
        raise ValueError(f"calibration model {model!r} must be one of {MODELS}")
    if model == "second_order":
        set_accelerations(samples, dt)
        horizons = SECOND_ORDER_HORIZONS
        pairs = {h: second_order_pairs(samples, logs, dt, h) for h in horizons}
    else:
        horizons = tuple(sorted({1, horizon_steps}))
        pairs = {h: commanded_pairs(samples, logs, dt, h) for h in horizons}
    fit_on = pairs[horizon_steps if model == "lag" else 1]
    if len(fit_on) < min_pairs:
        raise ValueError(f"{len(fit_on)} usable sample pairs; calibration needs {min_pairs}")
    split = fit_on[len(fit_on) // 2][0].t
    if model == "second_order":
        omega, zeta = fit_second_order([SecondOrderBatch([p for p in pairs[h] if p[0].t < split],
                                                         h) for h in horizons])
        fitted = VelocityModel(omega=omega, zeta=zeta)
        result = {"model": model, "omega": omega, "zeta": zeta, "fit_until_t": split}
    else:
        alpha = fit_velocity_lag([p for p in fit_on if p[0].t < split], dt)
        fitted = VelocityModel(alpha=alpha)
        result = {"model": model, "alpha": alpha,
                  "time_constant_s": -dt / math.log(1 - alpha) if alpha < 1 else 0.0,
                  "horizon_steps": horizon_steps, "fit_until_t": split}
    for horizon in horizons:
        test = [p for p in pairs[horizon] if p[0].t >= split]
        before, after = prediction_error(test, 1.0, dt), prediction_error(test, fitted, dt)
        result["one_step" if horizon == 1 else f"{horizon}_steps"] = {
            "pairs": len(test), "task_model": before, "calibrated": after,
            "ratio": after / before if before > 0 else None}
    return result


def fitted_model(calibration: dict) -> VelocityModel:
    """The `VelocityModel` of a `calibrate` result."""
    if calibration.get("model") == "second_order":
        return VelocityModel(omega=calibration["omega"], zeta=calibration["zeta"])
    return VelocityModel(alpha=calibration["alpha"])


def read_record(path: str | Path) -> tuple[dict[int, list[Sample]], dict[int, CommandLog], float]:
    """A twin's `telemetry.jsonl`: samples (`kind` sample), set-points as sent (`command`) and
    downlink delay estimates (`delay`, the last one counts), the task's dt in the header."""
    samples: dict[int, list[Sample]] = {}
    logs: dict[int, CommandLog] = {}
    dt = None
    for line in Path(path).read_text().splitlines():
        if not line.strip():
            continue
        row = json.loads(line)
        if row["kind"] == "header":
            dt = row["dt"]
            continue
        uav = row["uav"]
        logs.setdefault(uav, CommandLog())
        if row["kind"] == "sample":
            samples.setdefault(uav, []).append(Sample(row["t"], np.asarray(row["pos"]),
                                                      np.asarray(row["vel"])))
        elif row["kind"] == "delay":
            logs[uav].delay = row["delay"]
        else:
            logs[uav].add(row["t"], np.asarray(row["command"]))
    if dt is None:
        raise ValueError(f"{path}: no header line with the task's dt")
    return samples, logs, dt


@reports_config_errors
def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="fit the digital model's velocity response")
    parser.add_argument("record", help="telemetry.jsonl of a twin run")
    parser.add_argument("--model", choices=MODELS, default="lag",
                        help="lag: the first-order lag; second_order: omega and zeta")
    parser.add_argument("--horizon-steps", type=int, default=1,
                        help="the lag's fit predicts this many task steps ahead")
    args = parser.parse_args(argv)
    samples, logs, dt = read_record(args.record)
    print(json.dumps(calibrate(samples, logs, dt, args.horizon_steps, model=args.model),
                     indent=1))


if __name__ == "__main__":
    main()
