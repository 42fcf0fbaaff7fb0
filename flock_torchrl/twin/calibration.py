"""Calibrating the digital model's velocity response to the fleet's telemetry.

The task's model (FlockingEnv) moves a UAV at the commanded velocity at once:
`p' = p + c dt`. A multirotor's velocity lags its set-point, so the calibrated model is a
first-order lag: `v' = v + alpha (c - v)`, `p' = p + v' dt`, with one `alpha` in (0, 1] for the
fleet (alpha = 1 is the task's model; the time constant is -dt / ln(1 - alpha)). `alpha` is
fitted by least squares on the one-step position error over the twin's record (`ticks.jsonl`:
per control step the estimated positions `pos`, velocities `vel`, the set-points `command` and
which UAVs got one), using consecutive steps where the UAV was commanded and fresh in both.

```
python -m flock_torchrl.twin.calibration runs/flight/twin/ticks.jsonl
```
prints alpha fitted on the first half of the steps and the one-step prediction error of both
models on the second half.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np


def one_step_pairs(ticks: list[dict]) -> dict[str, np.ndarray]:
    """Per (UAV, step) with a set-point at t and fresh estimates at t and t + 1: position `p`,
    velocity `v`, set-point `c` at t, position `p_next` at t + 1, and the step `dt` (task s)."""
    rows = {"p": [], "v": [], "c": [], "p_next": [], "dt": []}
    for now, nxt in zip(ticks, ticks[1:]):
        if "command" not in now:
            continue
        for uav in now["commanded"]:
            if nxt["stale"][uav] or now["stale"][uav]:
                continue
            rows["p"].append(now["pos"][uav])
            rows["v"].append(now["vel"][uav])
            rows["c"].append(now["command"][uav])
            rows["p_next"].append(nxt["pos"][uav])
            rows["dt"].append(nxt["t"] - now["t"])
    out = {k: np.asarray(v, dtype=np.float64) for k, v in rows.items()}
    out["dt"] = out["dt"].reshape(-1, 1)
    return out


def fit_velocity_lag(pairs: dict[str, np.ndarray]) -> float:
    """The alpha in (0, 1] that minimises the one-step position error of the lag model."""
    x = (pairs["dt"] * (pairs["c"] - pairs["v"])).ravel()
    y = (pairs["p_next"] - pairs["p"] - pairs["dt"] * pairs["v"]).ravel()
    if not len(x) or not np.dot(x, x) > 0:
        raise ValueError("no commanded step with a velocity change to fit alpha on")
    return float(np.clip(np.dot(x, y) / np.dot(x, x), 1e-3, 1.0))


def prediction_error(pairs: dict[str, np.ndarray], alpha: float) -> float:
    """Mean one-step position error (task units) of the lag model with `alpha` (1: the task's)."""
    vel = pairs["v"] + alpha * (pairs["c"] - pairs["v"])
    predicted = pairs["p"] + pairs["dt"] * vel
    return float(np.linalg.norm(pairs["p_next"] - predicted, axis=-1).mean())


def calibrate(ticks: list[dict], dt: float = 0.05) -> dict:
    pairs = one_step_pairs(ticks)
    n = len(pairs["p"])
    if n < 20:
        raise ValueError(f"{n} usable steps; calibration needs at least 20")
    half = n // 2
    fit = {k: v[:half] for k, v in pairs.items()}
    test = {k: v[half:] for k, v in pairs.items()}
    alpha = fit_velocity_lag(fit)
    before, after = prediction_error(test, 1.0), prediction_error(test, alpha)
    return {"alpha": alpha, "time_constant_s": -dt / math.log(1 - alpha) if alpha < 1 else 0.0,
            "fit_steps": half, "test_steps": n - half,
            "one_step_error_task_model": before, "one_step_error_calibrated": after,
            "error_ratio": after / before if before > 0 else None}


def read_ticks(path: str | Path) -> list[dict]:
    return [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="fit the digital model's velocity lag")
    parser.add_argument("ticks", nargs="+", help="ticks.jsonl of one or more twin runs")
    args = parser.parse_args(argv)
    ticks = [tick for path in args.ticks for tick in read_ticks(path)]
    print(json.dumps(calibrate(ticks), indent=1))


if __name__ == "__main__":
    main()
