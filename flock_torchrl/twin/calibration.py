"""The digital model's velocity response, its prediction of a UAV, and its calibration.

The task's model (FlockingEnv) moves a UAV at the commanded velocity at once. A multirotor's
velocity lags its set-point, so the digital model can carry FlockingEnv's first-order lag
(`TaskConfig.velocity_lag` = alpha): per task step dt, `v' = v + alpha (c - v)`, `p' = p + v' dt`,
and for a fraction h of a step `alpha_h = 1 - (1 - alpha)^(h / dt)`. alpha = 1 is the task's
model; the time constant is -dt / ln(1 - alpha).

`predict` carries a UAV from one telemetry sample to a later time under the set-points in
effect at the UAV meanwhile (each takes effect when it arrives: sent time plus the downlink
delay). Calibration fits alpha to a flight's telemetry by minimising the error of predicting each
sample from the one `horizon_steps` task steps before (`fit_velocity_lag`), over the spans a UAV
was commanded all through (`commanded_pairs`: not after its last set-point, when it has arrived,
crashed or holds), and reports the task model's and the fitted model's prediction errors one
step and `horizon_steps` ahead on held-out samples (`calibrate`). A multirotor's response is
closer to an underdamped second-order one (`launch/calibration_second_order.py`), so a
first-order lag fits one horizon at a time.

```
python -m flock_torchrl.twin.calibration runs/flight/twin/telemetry.jsonl
```
prints alpha fitted on the first half of the samples and both models' errors on the second half.
"""

from __future__ import annotations

import argparse
import bisect
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.optimize import minimize_scalar

from flock_torchrl.twin.config import reports_config_errors

MIN_ALPHA = 1e-3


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
            alpha: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Position and velocity at `t1` of a UAV at (`pos`, `vel`) at `t0`, by the digital model
    with lag `alpha` per `dt` under the set-points of `log` (none yet: constant velocity)."""
    pos, vel = np.array(pos, dtype=np.float64), np.array(vel, dtype=np.float64)
    for start, end, command in log.pieces(t0, t1):
        span = end - start
        steps = max(1, math.ceil(span / dt - 1e-9))
        h = span / steps
        if command is None:
            pos = pos + vel * span
            continue
        a = 1.0 - (1.0 - alpha) ** (h / dt) if alpha < 1 else 1.0
        for _ in range(steps):
            vel = vel + a * (command - vel)
            pos = pos + vel * h
    return pos, vel


@dataclass
class Sample:
    t: float  # twin clock, when the UAV measured it
    pos: np.ndarray  # task units
    vel: np.ndarray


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


def prediction_error(pairs: list[tuple[Sample, Sample, CommandLog]], alpha: float,
                     dt: float) -> float:
    """Mean distance (task units) between each sample and its prediction from the one before."""
    if not pairs:
        return math.nan
    return float(np.mean([np.linalg.norm(predict(a.pos, a.vel, a.t, b.t, log, alpha, dt)[0]
                                         - b.pos) for a, b, log in pairs]))


def fit_velocity_lag(pairs: list[tuple[Sample, Sample, CommandLog]], dt: float) -> float:
    """The alpha in [MIN_ALPHA, 1] with the smallest `prediction_error` on `pairs`."""
    if not pairs:
        raise ValueError("no pair of consecutive samples to fit alpha on")
    result = minimize_scalar(lambda a: prediction_error(pairs, a, dt), bounds=(MIN_ALPHA, 1.0),
                             method="bounded", options={"xatol": 1e-4})
    best = float(result.x)
    return 1.0 if prediction_error(pairs, 1.0, dt) <= result.fun else best


def calibrate(samples: dict[int, list[Sample]], logs: dict[int, CommandLog], dt: float,
              horizon_steps: int = 1, min_pairs: int = 20) -> dict:
    """Fit alpha to predicting each commanded sample `horizon_steps` task steps ahead, on the
    first half (in time) of the samples; on the second half, both models' errors at that
    horizon and at one step (the next sample, about dt later). Only spans the UAV was commanded
    all through count (`commanded_pairs`)."""
    fit_on = commanded_pairs(samples, logs, dt, horizon_steps)
    if len(fit_on) < min_pairs:
        raise ValueError(f"{len(fit_on)} usable sample pairs; calibration needs {min_pairs}")
    split = fit_on[len(fit_on) // 2][0].t
    alpha = fit_velocity_lag([p for p in fit_on if p[0].t < split], dt)
    result = {"alpha": alpha,
              "time_constant_s": -dt / math.log(1 - alpha) if alpha < 1 else 0.0,
              "horizon_steps": horizon_steps, "fit_until_t": split}
    for name, horizon in {"one_step": 1, f"{horizon_steps}_steps": horizon_steps}.items():
        if horizon == 1 and name != "one_step":
            continue
        test = [p for p in commanded_pairs(samples, logs, dt, horizon) if p[0].t >= split]
        before, after = prediction_error(test, 1.0, dt), prediction_error(test, alpha, dt)
        result[name] = {"pairs": len(test), "task_model": before, "calibrated": after,
                        "ratio": after / before if before > 0 else None}
    return result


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
    parser = argparse.ArgumentParser(description="fit the digital model's velocity lag")
    parser.add_argument("record", help="telemetry.jsonl of a twin run")
    args = parser.parse_args(argv)
    samples, logs, dt = read_record(args.record)
    print(json.dumps(calibrate(samples, logs, dt), indent=1))


if __name__ == "__main__":
    main()
