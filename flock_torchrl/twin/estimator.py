"""Per-UAV state estimation in the twin: a constant-velocity Kalman filter in the task plane.

State (x, y, vx, vy) in task units and task units per second; the measurement is the position
and velocity of one LOCAL_POSITION_NED sample, converted to task units and stamped with the
time it was taken (the fleet's `time_boot_ms` mapped onto the twin's clock by TIMESYNC). Between
samples the filter predicts with white-noise acceleration, so the twin's estimate at its own
"now" already crosses the link's latency and any gap. Samples older than the newest one used
are rejected by the caller (`KalmanTrack.update` returns None for them).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flock_torchrl.twin.scale import finite_positive


@dataclass
class EstimatorConfig:
    accel_std: float = 2.0  # task units/s^2, white-noise acceleration of the motion model
    position_std: float = 0.002  # task units, std of a reported position
    velocity_std: float = 0.01  # task units/s, std of a reported velocity

    def __post_init__(self) -> None:
        for name in ("accel_std", "position_std", "velocity_std"):
            finite_positive(f"estimator.{name}", getattr(self, name))


def transition(dt: float) -> np.ndarray:
    f = np.eye(4)
    f[0, 2] = f[1, 3] = dt
    return f


def process_noise(dt: float, accel_std: float) -> np.ndarray:
    q = accel_std ** 2
    block = q * np.array([[dt ** 3 / 3, dt ** 2 / 2], [dt ** 2 / 2, dt]])
    out = np.zeros((4, 4))
    for axis in (0, 1):
        idx = np.ix_([axis, axis + 2], [axis, axis + 2])
        out[idx] = block
    return out


class KalmanTrack:
    """The filter of one UAV; `time` is the twin-clock time of its state (None: no sample yet)."""

    def __init__(self, cfg: EstimatorConfig):
        self.cfg = cfg
        self.x = np.zeros(4)
        self.p = np.eye(4)
        self.time: float | None = None
        self.r = np.diag([cfg.position_std ** 2] * 2 + [cfg.velocity_std ** 2] * 2)
        self.last_innovation = math.nan  # position part, task units

    def predict(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """State and covariance predicted to time `t` (the track itself is unchanged)."""
        if self.time is None:
            raise RuntimeError("no sample yet")
        dt = max(0.0, t - self.time)
        f = transition(dt)
        return f @ self.x, f @ self.p @ f.T + process_noise(dt, self.cfg.accel_std)

    def update(self, t: float, pos: np.ndarray, vel: np.ndarray) -> float | None:
        """Fuse the sample taken at `t`; returns the position innovation (task units), or None
        if the sample is older than the state (out of order) and was not used."""
        z = np.concatenate((pos, vel))
        if self.time is None:
            self.x, self.p, self.time = z.copy(), self.r.copy(), t
            self.last_innovation = 0.0
            return 0.0
        if t <= self.time:
            return None
        x, p = self.predict(t)
        innovation = z - x
        s = p + self.r
        gain = p @ np.linalg.inv(s)
        self.x = x + gain @ innovation
        self.p = (np.eye(4) - gain) @ p
        self.time = t
        self.last_innovation = float(np.linalg.norm(innovation[:2]))
        return self.last_innovation

    def reset(self) -> None:
        self.time = None
        self.last_innovation = math.nan
