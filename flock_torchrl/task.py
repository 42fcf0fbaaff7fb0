"""Task parameters of the flocking task (docs/task.md), with validation.

Every default follows TASK_SPEC; `TASK_PRESETS["paper"]` pins the values that the paper's Table I
gives. Lengths are in task units (the area is [-1, 1]^2), times in seconds, angles in radians.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

from flock_torchrl.fields import check_fields, instance_values

ACTION_MODES = ("heading", "force")


class TaskConfigError(ValueError):
    """A task parameter has a value the task cannot run with."""


@dataclass
class RewardWeights:
    """Weights of the reward terms r1-r5 (paper eq. 9-16, Table I)."""

    approach: float = 100.0  # r1: times the progress towards the target in one step
    obstacle_collision: float = 50.0  # r2: penalty for hitting an obstacle
    neighbour_collision: float = 50.0  # r2: penalty for hitting another UAV
    connectivity: float = 1.0  # r3: bonus when every neighbour is in [d1, d2]
    step: float = 1.0  # r4: cost of every step
    horizontal_boundary: float = 10.0  # r5: per unit of intrusion into the x margin
    vertical_boundary: float = 10.0  # r5: per unit of intrusion into the y margin
    boundary_margin: float = 0.1  # r5: wall distance under which the penalty starts


@dataclass
class TaskConfig:
    """All parameters of one flocking task. Construct, then call `validate()` (done by the env)."""

    # world
    n_agents: int = 6  # N, UAVs per episode
    n_obstacles: int = 6  # M, disc obstacles per episode
    # each episode draws its obstacle count uniformly from [n_obstacles_min, n_obstacles] and parks
    # the unused slots out of reach (radius 0, outside sensing range); None: n_obstacles always
    n_obstacles_min: int | None = None
    dt: float = 0.05  # seconds per step
    arena_half_size: float = 1.0  # area is [-h, h]^2
    uav_radius: float = 0.01
    obstacle_radius_min: float = 0.10
    obstacle_radius_max: float = 0.15
    target_radius: float = 0.15  # a UAV within this of G has arrived
    max_steps: int = 150  # truncation
    # layout generation
    start_target_distance_min: float = 1.2
    start_target_distance_max: float = 1.6
    start_center_jitter: float = 0.15  # midpoint of S-G drawn in [-j, j]^2
    formation_spacing: float = 0.038  # triangular lattice spacing of the start formation
    start_speed_fraction: float = 0.5  # initial speed as a fraction of v_max
    obstacle_fraction_min: float = 0.1  # obstacle anchor along S->G, as a fraction
    obstacle_fraction_max: float = 0.9
    obstacle_lateral_offset: float = 0.6  # max lateral offset from the S->G line
    obstacle_gap: float = 0.06  # min surface-to-surface distance between obstacles
    obstacle_clearance: float = 0.1  # min surface distance to start UAVs and to the target disc
    layout_tries_per_obstacle: int = 100
    layout_max_redraws: int = 1000
    # motion
    action_mode: str = "heading"  # "heading": (speed, steer); "force": eq. (1) with F/m
    v_min: float = 0.0
    v_max: float = 0.3
    theta_max: float = math.pi / 6  # max heading change per step (heading mode)
    max_accel: float = 3.0  # F/m per action component at |a| = 1 (force mode), units/s^2
    # fraction of the change to the commanded velocity a UAV makes in one step: 1 is the task's
    # instant response; < 1 is a first-order lag (the digital twin's calibrated model)
    velocity_lag: float = 1.0
    # an underdamped second-order response instead, the multirotor's (velocity_lag stays 1):
    # dv/dt = w, dw/dt = omega^2 (c - v) - 2 zeta omega w, omega per task second; null: none
    velocity_omega: float | None = None
    velocity_zeta: float = 0.41
    # task steps between a command and its effect (0: the task's; > 0 models the round trip of
    # a link and the vehicle's dead time, docs/task.md 3.3)
    command_delay_steps: int = 0
    # status and safety distances
    crash_on_collision: bool = True  # False: colliding UAVs keep flying (training option)
    d1: float = 0.02  # UAV-UAV collision distance (centres)
    d2: float = 0.04  # communication range: connectivity band is [d1, d2]
    d3: float = 0.02  # UAV-obstacle collision distance (to the surface)
    # sensing
    n_neighbours: int | None = None  # K of N_i; None: min(N - 1, 2)
    n_observed_neighbours: int | None = None  # slots in s_c; None: min(N - 1, 5)
    n_observed_obstacles: int = 3  # slots in s_o
    obstacle_sensing_range: float = 0.25  # R_obs, to the obstacle surface
    rewards: RewardWeights = field(default_factory=RewardWeights)

    @property
    def k_neighbours(self) -> int:
        return min(self.n_agents - 1, 2) if self.n_neighbours is None else self.n_neighbours

    @property
    def k_observed_neighbours(self) -> int:
        if self.n_observed_neighbours is None:
            return min(self.n_agents - 1, 5)
        return self.n_observed_neighbours

    def replace(self, **overrides) -> "TaskConfig":
        """A validated copy with `overrides`; reward weights as `rewards={...}` or `RewardWeights`."""
        rewards = overrides.pop("rewards", None)
        unknown = set(overrides) - {f.name for f in dataclasses.fields(self)}
        if unknown:
            raise TaskConfigError(f"unknown task parameter(s): {sorted(unknown)}")
        new = dataclasses.replace(self, **overrides)
        if isinstance(rewards, dict):
            bad = set(rewards) - {f.name for f in dataclasses.fields(RewardWeights)}
            if bad:
                raise TaskConfigError(f"unknown reward weight(s): {sorted(bad)}")
            new.rewards = dataclasses.replace(self.rewards, **rewards)
        elif rewards is not None:
            new.rewards = rewards
        return new.validate()

    def protocol_task(self, n_obstacles: int) -> "TaskConfig":
        """This task as the evaluation protocol flies it at M = `n_obstacles`: crashes on, that
        one obstacle count in every episode."""
        return self.replace(n_obstacles=n_obstacles, n_obstacles_min=None, crash_on_collision=True)

    def validate(self) -> "TaskConfig":
        """Raise `TaskConfigError` naming the first bad value; return self."""
        check_fields(TaskConfig, instance_values(self), TaskConfigError, "task parameter ",
                     finite=True)
        _check(self.n_agents >= 1, "n_agents", self.n_agents, "must be >= 1")
        _check(self.n_obstacles >= 0, "n_obstacles", self.n_obstacles, "must be >= 0")
        _check(self.n_obstacles_min is None or (isinstance(self.n_obstacles_min, int)
                                                and 0 <= self.n_obstacles_min <= self.n_obstacles),
               "n_obstacles_min", self.n_obstacles_min,
               f"must be null or an int in [0, n_obstacles = {self.n_obstacles}]")
        for name in ("dt", "arena_half_size", "uav_radius", "target_radius", "obstacle_radius_min",
                     "obstacle_radius_max", "v_max", "theta_max", "max_accel", "d1", "d2", "d3",
                     "formation_spacing", "obstacle_sensing_range"):
            _check(getattr(self, name) > 0, name, getattr(self, name), "must be > 0")
        _check(0 < self.velocity_lag <= 1, "velocity_lag", self.velocity_lag, "must be in (0, 1]")
        _check(self.velocity_omega is None or (math.isfinite(self.velocity_omega)
                                               and self.velocity_omega > 0),
               "velocity_omega", self.velocity_omega, "must be null or a finite number > 0")
        _check(math.isfinite(self.velocity_zeta) and self.velocity_zeta >= 0, "velocity_zeta",
               self.velocity_zeta, "must be a finite number >= 0")
        _check(self.velocity_omega is None or self.velocity_lag == 1, "velocity_lag",
               self.velocity_lag, f"must be 1 with velocity_omega = {self.velocity_omega} (one "
               f"velocity response at a time)")
        _check(isinstance(self.command_delay_steps, int) and self.command_delay_steps >= 0,
               "command_delay_steps", self.command_delay_steps, "must be an int >= 0")
        _check(self.v_min >= 0, "v_min", self.v_min, "must be >= 0")
        _check(self.v_min <= self.v_max, "v_min", self.v_min, f"must be <= v_max = {self.v_max}")
        _check(self.obstacle_radius_min <= self.obstacle_radius_max, "obstacle_radius_min",
               self.obstacle_radius_min, f"must be <= obstacle_radius_max = {self.obstacle_radius_max}")
        _check(self.d1 <= self.d2, "d1", self.d1, f"must be <= d2 = {self.d2}")
        _check(self.max_steps >= 1, "max_steps", self.max_steps, "must be >= 1")
        _check(self.action_mode in ACTION_MODES, "action_mode", self.action_mode,
               f"must be one of {ACTION_MODES}")
        _check(0 <= self.start_speed_fraction <= 1, "start_speed_fraction",
               self.start_speed_fraction, "must be in [0, 1]")
        _check(0 < self.start_target_distance_min <= self.start_target_distance_max,
               "start_target_distance_min", self.start_target_distance_min,
               f"must be in (0, start_target_distance_max = {self.start_target_distance_max}]")
        _check(0 <= self.obstacle_fraction_min <= self.obstacle_fraction_max <= 1,
               "obstacle_fraction_min", self.obstacle_fraction_min,
               f"must satisfy 0 <= min <= obstacle_fraction_max = {self.obstacle_fraction_max} <= 1")
        for name in ("obstacle_gap", "obstacle_clearance", "obstacle_lateral_offset",
                     "start_center_jitter"):
            _check(getattr(self, name) >= 0, name, getattr(self, name), "must be >= 0")
        _check(self.layout_tries_per_obstacle >= 1, "layout_tries_per_obstacle",
               self.layout_tries_per_obstacle, "must be >= 1")
        _check(self.layout_max_redraws >= 1, "layout_max_redraws", self.layout_max_redraws,
               "must be >= 1")
        _check(self.k_neighbours >= 0 and self.k_neighbours <= self.n_agents - 1, "n_neighbours",
               self.n_neighbours, f"must be in [0, n_agents - 1 = {self.n_agents - 1}]")
        _check(0 <= self.k_observed_neighbours <= self.n_agents - 1, "n_observed_neighbours",
               self.n_observed_neighbours, f"must be in [0, n_agents - 1 = {self.n_agents - 1}]")
        _check(0 <= self.n_observed_obstacles, "n_observed_obstacles", self.n_observed_obstacles,
               "must be >= 0")
        self._check_obstacles_fit()
        return self

    def _check_obstacles_fit(self) -> None:
        """Reject obstacle counts whose discs cannot fit into the placement corridor at all.

        A necessary condition only: the layout generator raises for counts that pass this bound but
        still fail to place.
        """
        if self.n_obstacles == 0:
            return
        length = self.start_target_distance_max * (self.obstacle_fraction_max
                                                   - self.obstacle_fraction_min)
        corridor = (length + 2 * self.obstacle_radius_max) * (
            2 * self.obstacle_lateral_offset + 2 * self.obstacle_radius_max)
        corridor = min(corridor, (2 * self.arena_half_size) ** 2)
        footprint = math.pi * (self.obstacle_radius_min + self.obstacle_gap / 2) ** 2
        _check(self.n_obstacles * footprint <= corridor, "n_obstacles", self.n_obstacles,
               f"cannot be placed: {self.n_obstacles} discs of radius >= "
               f"{self.obstacle_radius_min} with gap {self.obstacle_gap} need "
               f"{self.n_obstacles * footprint:.2f} > corridor area {corridor:.2f}")


def _check(ok: bool, name: str, value, why: str) -> None:
    if not ok:
        raise TaskConfigError(f"task parameter {name}={value!r} {why}")


TASK_PRESETS: dict[str, TaskConfig] = {
    "default": TaskConfig(),
    # Table I: weights, v_max, d1, d2, d3, M = 6, sizes and the 150-step horizon. The task defaults
    # already equal them; the preset pins them against later changes of the defaults.
    "paper": TaskConfig(
        n_obstacles=6, v_max=0.3, d1=0.02, d2=0.04, d3=0.02, uav_radius=0.01, target_radius=0.15,
        obstacle_radius_min=0.10, obstacle_radius_max=0.15, max_steps=150,
        rewards=RewardWeights(approach=100.0, obstacle_collision=50.0, neighbour_collision=50.0,
                              connectivity=1.0, step=1.0, horizontal_boundary=10.0,
                              vertical_boundary=10.0),
    ),
}


def make_task(preset: str = "default", **overrides) -> TaskConfig:
    """The validated task of `preset` with `overrides` applied."""
    if preset not in TASK_PRESETS:
        raise TaskConfigError(f"unknown task preset {preset!r}; known: {sorted(TASK_PRESETS)}")
    return TASK_PRESETS[preset].replace(**overrides)
