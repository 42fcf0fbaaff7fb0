"""The map between the task's units and the fleet's metres and seconds (docs/digital_twin.md).

The task lives in the plane: x, y in [-1, 1] task units, times in task seconds, headings in
radians counter-clockwise from +x. The fleet flies in metres and seconds in two frames:

- rotorpy's world frame, ENU: x east, y north, z up;
- MAVLink's local frame, NED: north, east, down (LOCAL_POSITION_NED, SET_POSITION_TARGET_LOCAL_NED).

Task x is east and task y is north. One task unit is `metres_per_unit` metres around the origin
(`origin_north_m`, `origin_east_m`) of the local frame, one task second is `seconds_per_unit`
seconds, and the flock flies level at `altitude_m` metres. With the defaults (5 m, 1 s, 1.5 m)
the area is 10 m x 10 m, v_max = 0.3 is 1.5 m/s, d1 = 0.02 is 0.10 m and dt = 0.05 is 50 ms.
Arrays are numpy, last dimension the components.
"""

from __future__ import annotations

import math
import os
import socket
from dataclasses import dataclass
from pathlib import Path

import numpy as np


class TwinConfigError(ValueError):
    """A digital-twin setting has a value the twin cannot run with."""


def require(condition: bool, message: str) -> None:
    if not condition:
        raise TwinConfigError(message)


def finite_positive(name: str, value: float) -> None:
    require(isinstance(value, (int, float)) and math.isfinite(value) and value > 0,
            f"{name}={value!r} must be a finite number > 0")


def resolvable_host(name: str, host: str) -> None:
    """A host the UDP sockets can use; a name that does not resolve would fail every datagram,
    which UDP drops without a word."""
    require(isinstance(host, str) and host != "", f"{name}={host!r} must be a host name or an "
                                                  f"IPv4 address")
    try:
        socket.getaddrinfo(host, None, socket.AF_INET, socket.SOCK_DGRAM)
    except (socket.gaierror, UnicodeError) as error:
        raise TwinConfigError(f"{name}={host!r} does not resolve to an IPv4 address "
                              f"({error})") from None


def writable_path(name: str, path: str | None, folder: bool) -> None:
    """`path` (null: none) can be written when the run gets to it: a folder (`folder`) or a file
    where it exists, below a writable folder where it does not yet."""
    if path is None:
        return
    require(isinstance(path, str) and path != "", f"{name}={path!r} must be a path or null")
    target = Path(path).expanduser()
    if target.exists():
        require(target.is_dir() == folder, f"{name}={path!r} is a "
                f"{'file' if folder else 'folder'}, not a {'folder' if folder else 'file'}")
    parent = target if folder and target.exists() else target.parent
    while not parent.exists():
        parent = parent.parent
    require(parent.is_dir(), f"{name}={path!r}: {str(parent)!r} is a file, not a folder")
    require(os.access(parent, os.W_OK), f"{name}={path!r}: {str(parent)!r} is not writable")


@dataclass
class TwinScale:
    metres_per_unit: float = 5.0  # one task unit in metres
    seconds_per_unit: float = 1.0  # one task second in seconds
    altitude_m: float = 1.5  # flight altitude above the local origin (NED down = -altitude)
    origin_north_m: float = 0.0  # local-frame position of the task origin
    origin_east_m: float = 0.0

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        finite_positive("scale.metres_per_unit", self.metres_per_unit)
        finite_positive("scale.seconds_per_unit", self.seconds_per_unit)
        finite_positive("scale.altitude_m", self.altitude_m)
        for name in ("origin_north_m", "origin_east_m"):
            value = getattr(self, name)
            require(isinstance(value, (int, float)) and math.isfinite(value),
                    f"scale.{name}={value!r} must be a finite number")

    @property
    def speed_per_unit(self) -> float:
        """Metres per second of one task unit per task second."""
        return self.metres_per_unit / self.seconds_per_unit

    # ------------------------------------------------------------------ task <-> ENU
    def task_to_enu(self, pos: np.ndarray) -> np.ndarray:
        """Task positions `[..., 2]` to ENU metres `[..., 3]` at the flight altitude."""
        pos = np.asarray(pos, dtype=np.float64)
        east = pos[..., 0] * self.metres_per_unit + self.origin_east_m
        north = pos[..., 1] * self.metres_per_unit + self.origin_north_m
        return np.stack((east, north, np.full_like(east, self.altitude_m)), axis=-1)

    def enu_to_task(self, pos: np.ndarray) -> np.ndarray:
        """ENU metres `[..., 3]` to task positions `[..., 2]` (the altitude is dropped)."""
        pos = np.asarray(pos, dtype=np.float64)
        return np.stack(((pos[..., 0] - self.origin_east_m) / self.metres_per_unit,
                         (pos[..., 1] - self.origin_north_m) / self.metres_per_unit), axis=-1)

    def task_vel_to_enu(self, vel: np.ndarray) -> np.ndarray:
        """Task velocities `[..., 2]` to ENU m/s `[..., 3]` (level)."""
        vel = np.asarray(vel, dtype=np.float64) * self.speed_per_unit
        return np.concatenate((vel, np.zeros_like(vel[..., :1])), axis=-1)

    def enu_vel_to_task(self, vel: np.ndarray) -> np.ndarray:
        return np.asarray(vel, dtype=np.float64)[..., :2] / self.speed_per_unit

    # ------------------------------------------------------------------ task <-> NED
    def task_to_ned(self, pos: np.ndarray) -> np.ndarray:
        """Task positions `[..., 2]` to NED metres `[..., 3]` at the flight altitude."""
        enu = self.task_to_enu(pos)
        return enu_to_ned(enu)

    def ned_to_task(self, pos: np.ndarray) -> np.ndarray:
        return self.enu_to_task(ned_to_enu(np.asarray(pos, dtype=np.float64)))

    def task_vel_to_ned(self, vel: np.ndarray) -> np.ndarray:
        return enu_to_ned(self.task_vel_to_enu(vel))

    def ned_vel_to_task(self, vel: np.ndarray) -> np.ndarray:
        return self.enu_vel_to_task(ned_to_enu(np.asarray(vel, dtype=np.float64)))

    # ------------------------------------------------------------------ lengths and times
    def to_metres(self, length: float) -> float:
        return length * self.metres_per_unit

    def to_units(self, metres: float) -> float:
        return metres / self.metres_per_unit

    def to_seconds(self, task_time: float) -> float:
        return task_time * self.seconds_per_unit

    def to_task_time(self, seconds: float) -> float:
        return seconds / self.seconds_per_unit


def enu_to_ned(vec: np.ndarray) -> np.ndarray:
    """ENU `[..., 3]` to NED: (north, east, down) = (y, x, -z); its own inverse."""
    vec = np.asarray(vec, dtype=np.float64)
    return np.stack((vec[..., 1], vec[..., 0], -vec[..., 2]), axis=-1)


ned_to_enu = enu_to_ned
