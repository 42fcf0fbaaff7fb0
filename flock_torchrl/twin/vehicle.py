"""One multirotor of the fleet: rotorpy's `Multirotor` in its `cmd_vel` control abstraction.

rotorpy integrates rigid-body dynamics with motor lag, rotor drag and parasitic drag; its
`cmd_vel` abstraction closes a velocity P loop (gain `k_v`, default 10 /s) around an SE(3)
attitude controller. The command is held constant over each integration step, so the physics
rate is the inner control rate: measured with the Crazyflie parameters, 20 Hz diverges, 50 Hz
is stable but loses 3 cm of altitude over a 1.5 m/s step, 100 Hz (the default) tracks
(`python -m flock_torchrl.twin.vehicle` prints the step response; docs/digital_twin.md).

Frames: rotorpy's world frame is ENU (x east, y north, z up), metres and seconds.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from flock_torchrl.twin.config import reports_config_errors
from flock_torchrl.twin.scale import TwinConfigError, finite_positive, require

VEHICLE_MODELS = ("crazyflie", "hummingbird")
INTEGRATORS = ("RK23", "RK45", "DOP853")


def vehicle_params(model: str) -> dict:
    """rotorpy's parameter dictionary of `model` (one of `VEHICLE_MODELS`)."""
    if model == "crazyflie":
        from rotorpy.vehicles.crazyflie_params import quad_params
    elif model == "hummingbird":
        from rotorpy.vehicles.hummingbird_params import quad_params
    else:
        raise TwinConfigError(f"vehicle.model={model!r} must be one of {VEHICLE_MODELS}")
    return dict(quad_params)


@dataclass
class VehicleConfig:
    model: str = "crazyflie"  # rotorpy parameter set: crazyflie | hummingbird
    physics_rate_hz: float = 100.0  # integration steps per second, also the inner control rate
    integrator: str = "RK23"  # scipy solve_ivp method per step (first step = one physics step)
    aero: bool = True  # rotorpy's rotor and parasitic drag
    velocity_gain: float = 10.0  # rotorpy k_v, /s: acceleration per m/s of velocity error
    hold_gain: float = 2.0  # /s: velocity set-point per metre of position error when holding
    hold_max_speed_mps: float = 1.0  # speed limit of the position hold
    wind_enu_mps: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])  # constant wind

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        require(self.model in VEHICLE_MODELS,
                f"vehicle.model={self.model!r} must be one of {VEHICLE_MODELS}")
        finite_positive("vehicle.physics_rate_hz", self.physics_rate_hz)
        require(self.physics_rate_hz >= 50,
                f"vehicle.physics_rate_hz={self.physics_rate_hz!r} must be >= 50 (rotorpy's "
                f"cmd_vel loop diverges at 20 Hz)")
        require(self.integrator in INTEGRATORS,
                f"vehicle.integrator={self.integrator!r} must be one of {INTEGRATORS}")
        finite_positive("vehicle.velocity_gain", self.velocity_gain)
        finite_positive("vehicle.hold_gain", self.hold_gain)
        finite_positive("vehicle.hold_max_speed_mps", self.hold_max_speed_mps)
        wind = list(self.wind_enu_mps)
        require(len(wind) == 3 and all(math.isfinite(float(w)) for w in wind),
                f"vehicle.wind_enu_mps={self.wind_enu_mps!r} must be three finite numbers")


class Multicopter:
    """A rotorpy multirotor starting level at `position` (ENU m) with `velocity` (ENU m/s)."""

    def __init__(self, cfg: VehicleConfig, position: np.ndarray, velocity: np.ndarray):
        from rotorpy.vehicles.multirotor import Multirotor

        params = vehicle_params(cfg.model)
        params["k_v"] = cfg.velocity_gain
        hover = math.sqrt(params["mass"] * 9.81 / (params["num_rotors"] * params["k_eta"]))
        self.state = {"x": np.asarray(position, dtype=np.float64).copy(),
                      "v": np.asarray(velocity, dtype=np.float64).copy(),
                      "q": np.array([0.0, 0.0, 0.0, 1.0]), "w": np.zeros(3),
                      "wind": np.asarray(cfg.wind_enu_mps, dtype=np.float64),
                      "rotor_speeds": np.full(params["num_rotors"], hover)}
        self.step_s = 1.0 / cfg.physics_rate_hz
        self.model = Multirotor(params, initial_state=self.state, control_abstraction="cmd_vel",
                                aero=cfg.aero, integrator_kwargs={"method": cfg.integrator,
                                                                  "first_step": self.step_s})
        self.cfg = cfg

    @property
    def position(self) -> np.ndarray:
        return self.state["x"]

    @property
    def velocity(self) -> np.ndarray:
        return self.state["v"]

    def step(self, cmd_velocity: np.ndarray) -> None:
        """Integrate one physics step under the world-frame velocity set-point `[3]` (m/s)."""
        wind = self.state["wind"]
        self.state = self.model.step(self.state, {"cmd_v": np.asarray(cmd_velocity, float)},
                                     self.step_s)
        self.state["wind"] = wind

    def hold_velocity(self, hold_position: np.ndarray) -> np.ndarray:
        """The velocity set-point that holds `hold_position` (P control, speed-limited)."""
        cmd = self.cfg.hold_gain * (np.asarray(hold_position) - self.position)
        speed = float(np.linalg.norm(cmd))
        if speed > self.cfg.hold_max_speed_mps:
            cmd = cmd * (self.cfg.hold_max_speed_mps / speed)
        return cmd


def step_response(cfg: VehicleConfig, speed_mps: float = 1.5, duration_s: float = 2.0) -> dict:
    """Response of the horizontal velocity to a step set-point of `speed_mps` along east, from
    hover: rise time (10-90 %), time to 63 %, overshoot (%), steady-state ratio (mean of the
    last 0.5 s over the set-point), settling time (last exit from a 5 % band), altitude change,
    and the CPU seconds one vehicle costs per simulated second."""
    vehicle = Multicopter(cfg, np.array([0.0, 0.0, 1.5]), np.zeros(3))
    steps = int(round(duration_s * cfg.physics_rate_hz))
    cmd = np.array([speed_mps, 0.0, 0.0])
    times, speeds = np.zeros(steps), np.zeros(steps)
    start = time.process_time()
    for k in range(steps):
        vehicle.step(cmd)
        times[k], speeds[k] = (k + 1) * vehicle.step_s, vehicle.velocity[0]
    cpu = time.process_time() - start
    ratio = speeds / speed_mps

    def first_time(level: float) -> float:
        above = np.nonzero(ratio >= level)[0]
        return float(times[above[0]]) if above.size else math.inf

    outside = np.nonzero(np.abs(ratio - ratio[-1]) > 0.05)[0]
    tail = times >= duration_s - 0.5
    return {"physics_rate_hz": cfg.physics_rate_hz, "speed_mps": speed_mps,
            "rise_time_s": first_time(0.9) - first_time(0.1), "t63_s": first_time(0.632),
            "overshoot_pct": float(max(ratio.max() - 1.0, 0.0) * 100),
            "steady_state_ratio": float(ratio[tail].mean()),
            "settling_time_s": float(times[outside[-1]]) if outside.size else 0.0,
            "altitude_change_m": float(vehicle.position[2] - 1.5),
            "cpu_s_per_sim_s": cpu / duration_s}


@reports_config_errors
def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="step response of the fleet's multirotor")
    parser.add_argument("--rates", type=float, nargs="+", default=[50.0, 100.0, 200.0])
    parser.add_argument("--speed", type=float, default=1.5, help="step size, m/s")
    parser.add_argument("--model", default="crazyflie", choices=VEHICLE_MODELS)
    args = parser.parse_args(argv)
    for rate in args.rates:
        cfg = VehicleConfig(model=args.model, physics_rate_hz=rate)
        print(json.dumps({"model": args.model, **step_response(cfg, args.speed),
                          "config": asdict(cfg)}))


if __name__ == "__main__":
    main()
