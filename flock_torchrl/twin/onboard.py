"""Onboard mode: each UAV runs the exported actor (export.py) on its own observation.

The twin (`flock-twin mode=onboard`) sends no set-points. Every control step it relays to each
UAV what the UAV cannot sense itself: the twin's estimate of every other UAV it has heard, in
one datagram, as the MAVLink messages that UAV itself would send, packed with that UAV's system
id and the twin's component id (ONBOARD_COMPUTER, so a relayed state is never mistaken for an
autopilot's own):

- HEARTBEAT: `system_status` ACTIVE / STANDBY / FLIGHT_TERMINATION (flying / arrived /
  collided), as the twin last heard it;
- LOCAL_POSITION_NED: the estimate predicted to the twin's present (a stale UAV: its last
  estimate, at rest), `time_boot_ms` that present on the receiving UAV's own clock (the
  twin's TIMESYNC offset of that UAV).

`OnboardPilot` is the UAV's side. It knows the scene from the layout (target and obstacles),
its own position and velocity from its own state, its heading from its own last command, and
keeps the newest relayed state of each other UAV. Every task step it builds its observation
as FlockingEnv's `dynamics.observation_blocks` does for it (nearest flying neighbours among
all N UAVs, those not relayed within `neighbour_timeout_s` counted absent), appends s_c to its
window of the last `history_length` steps (zeros before the first; an actor trained on
`tracks` windows gets its present neighbours' last `history_length` states instead,
envs/history.py), runs the actor and turns the action into a velocity with the task's motion
rule. Without a relay datagram within `neighbour_timeout_s` (a single UAV needs none) it does
not decide: the autopilot's failsafe then holds it once `command_timeout_s` has passed without
a set-point, and the window still advances by a frame without the unheard neighbours, so that
after a gap it holds the last `history_length` steps, as in training.
Relayed positions are moved by their velocity from their stamp to the UAV's present (back, when
the twin's present ran ahead of a UAV whose clock lags), by at most `neighbour_timeout_s`.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass

import numpy as np
import torch

from flock_torchrl import dynamics as dyn
from flock_torchrl.task import TaskConfig
from flock_torchrl.twin.export import load_exported
from flock_torchrl.twin.scale import TwinConfigError

CLOCK_RESET_MS = 1000  # a relayed stamp this much older than the newest: a clock reset, taken


@dataclass
class Neighbour:
    pos: np.ndarray  # task units
    vel: np.ndarray  # task units / s
    status: int
    stamp_ms: int  # the time the state is for, on the UAV's own clock (time_boot_ms)
    received: float  # the fleet's clock at arrival, s


class OnboardPilot:
    """One UAV's onboard decision maker (see the module docstring)."""

    def __init__(self, index: int, actor, task: TaskConfig, layout, heading: float,
                 neighbour_timeout_s: float):
        self.index, self.actor, self.task = index, actor, task
        self.neighbour_timeout_s = neighbour_timeout_s
        self.target_np = layout["target_pos"].double().numpy()
        self.obstacle_np = layout["obstacle_pos"].double().numpy().reshape(-1, 2)
        self.radius_np = layout["obstacle_radius"].double().numpy().reshape(-1)
        self.heading = heading
        self.neighbours: dict[int, Neighbour] = {}  # UAV index -> newest relayed state
        self.last_relay: float | None = None
        self.uses_history = "neighbour_history" in actor.manifest["inputs"]
        self.history: deque[torch.Tensor] = deque(maxlen=actor.manifest["history_length"])
        # tracks (envs/history.py): the window follows the present neighbours back through the
        # states (pos, vel, known-flying flags of all N) of the last history_length steps
        self.window_kind = actor.manifest.get("neighbour_history", "frames")
        self.states: deque[tuple] = deque(maxlen=actor.manifest["history_length"])
        self._state: tuple | None = None
        self.decisions = 0
        self.uninformed_steps = 0  # steps without a decision (no recent relay)
        self.decision_s: list[float] = []  # observation + actor + motion rule, per decision
        self.records: list[dict] = []  # per decision: clock, observation, window, action

    def relayed(self, index: int, received: float, stamp_ms: int, pos=None, vel=None,
                status: int | None = None) -> str | None:
        """Take part of a relayed state of UAV `index`; returns a problem, or None."""
        if index == self.index:
            return f"relayed state of the UAV itself (index {index})"
        old = self.neighbours.get(index)
        if pos is None:  # HEARTBEAT: the status only
            if old is not None:
                old.status = status
            else:
                self.neighbours[index] = Neighbour(np.zeros(2), np.zeros(2), status, -1,
                                                   -math.inf)
            return None
        if old is not None and old.stamp_ms - CLOCK_RESET_MS < stamp_ms <= old.stamp_ms:
            return f"out of order: stamp {stamp_ms} ms <= newest {old.stamp_ms} ms"
        self.neighbours[index] = Neighbour(
            np.asarray(pos, float), np.asarray(vel, float),
            old.status if old is not None else dyn.FLYING, stamp_ms, received)
        self.last_relay = received
        return None

    def informed(self, now: float) -> bool:
        """Has the UAV a recent enough picture of the others to decide?"""
        if self.task.n_agents == 1:
            return True
        return self.last_relay is not None and now - self.last_relay <= self.neighbour_timeout_s

    def observation(self, now: float, pos: np.ndarray, vel: np.ndarray,
                    boot_s: float | None = None) -> torch.Tensor:
        """The UAV's observation `[1, 47]` from its own state and the relayed ones; `now` the
        clock of `relayed`'s `received`, `boot_s` the UAV's own clock (of the stamps)."""
        n = self.task.n_agents
        all_pos, all_vel = np.zeros((n, 2)), np.zeros((n, 2))
        flying = np.zeros(n, dtype=bool)
        all_pos[self.index], all_vel[self.index], flying[self.index] = pos, vel, True
        for j, nb in self.neighbours.items():
            if now - nb.received <= self.neighbour_timeout_s and nb.status == dyn.FLYING:
                limit = self.neighbour_timeout_s
                ahead = 0.0 if boot_s is None else min(max(boot_s - nb.stamp_ms * 1e-3,
                                                           -limit), limit)
                all_pos[j], all_vel[j], flying[j] = nb.pos + nb.vel * ahead, nb.vel, True
        return self.observation_of(all_pos, all_vel, flying)

    def nearest_slots(self, pos: np.ndarray, flying: np.ndarray) -> list[int]:
        """The UAVs of s_c's slots, nearest flying other first (`dynamics.nearest_flying`)."""
        distance = np.linalg.norm(pos - pos[self.index], axis=-1)
        distance[self.index] = np.inf
        distance[~flying] = np.inf
        order = np.argsort(distance, kind="stable")[:self.task.k_observed_neighbours]
        return [int(j) for j in order if np.isfinite(distance[j])]

    def observation_of(self, pos: np.ndarray, vel: np.ndarray,
                       flying: np.ndarray) -> torch.Tensor:
        """FlockingEnv's observation `[1, 47]` of this UAV given every UAV's state `[N, 2]` and
        flying flags: `dynamics.observation_blocks` for one UAV, in numpy (a tenth of the
        time of the batched torch code at batch 1; tests/test_twin_onboard.py compares them)."""
        task, i = self.task, self.index
        if self.window_kind == "tracks":
            self._state = (pos.copy(), vel.copy(), flying.copy())
        x, y = pos[i]
        h = task.arena_half_size
        heading = self.heading
        target = [self.target_np[0] - x, self.target_np[1] - y, vel[i, 0], vel[i, 1],
                  math.cos(heading), math.sin(heading), x + h, h - x, y + h, h - y]
        neighbours = np.zeros((task.k_observed_neighbours, dyn.NEIGHBOUR_SLOT_SIZE))
        for slot, j in enumerate(self.nearest_slots(pos, flying)):
            neighbours[slot] = (pos[j, 0] - x, pos[j, 1] - y, vel[j, 0], vel[j, 1], 1.0)
        obstacles = np.zeros((task.n_observed_obstacles, dyn.OBSTACLE_SLOT_SIZE))
        if len(self.obstacle_np):
            surface = np.linalg.norm(self.obstacle_np - pos[i], axis=-1) - self.radius_np
            surface[surface > task.obstacle_sensing_range] = np.inf
            for slot, m in enumerate(np.argsort(surface, kind="stable")
                                     [:task.n_observed_obstacles]):
                if np.isfinite(surface[m]):
                    obstacles[slot] = (self.obstacle_np[m, 0] - x, self.obstacle_np[m, 1] - y,
                                       self.radius_np[m], 1.0)
        obs = np.concatenate([np.asarray(target), neighbours.ravel(), obstacles.ravel()])
        return torch.as_tensor(obs, dtype=torch.float32).unsqueeze(0)

    def decide(self, now: float, pos: np.ndarray, vel: np.ndarray,
               boot_s: float | None = None) -> np.ndarray | None:
        """The velocity (task units/s, `[2]`) for this step, or None when not informed (the
        window still advances, by a frame without the unheard neighbours, as in training)."""
        if not self.informed(now):
            self.advance_window(self.observation(now, pos, vel, boot_s))
            self.uninformed_steps += 1
            return None
        t0 = time.perf_counter()
        obs = self.observation(now, pos, vel, boot_s)
        action = self.act(obs)
        self.records.append({"uav": self.index, "clock": round(now, 4),
                             "observation": obs[0].tolist(), "window": self.window[0].tolist(),
                             "action": action[0].tolist()})
        task = self.task
        heading = torch.tensor([[self.heading]])
        if task.action_mode == "heading":
            velocity, new_heading = dyn.heading_mode_velocity(
                action.view(1, 1, 2), heading, task.v_min, task.v_max, task.theta_max)
        else:
            velocity, new_heading = dyn.force_mode_velocity(
                action.view(1, 1, 2), torch.as_tensor(vel, dtype=torch.float32).view(1, 1, 2),
                heading, task.max_accel, task.v_min, task.v_max, task.dt)
        self.heading = float(new_heading[0, 0])
        self.decisions += 1
        self.decision_s.append(time.perf_counter() - t0)
        return velocity[0, 0].double().numpy()

    def advance_window(self, obs: torch.Tensor) -> torch.Tensor:
        """Append the neighbour block of `obs` (tracks: the state `observation_of` last saw)
        to the window; the window `[1, H, size]`."""
        if self.window_kind == "tracks":
            return self._advance_tracks()
        sizes = self.actor.manifest["sizes"]
        s_c = obs[:, sizes["obs_target"]:sizes["obs_target"] + sizes["obs_neighbours"]]
        self.history.append(s_c)
        frames = list(self.history)
        pad = [torch.zeros_like(s_c)] * (self.history.maxlen - len(frames))
        self.window = torch.stack(pad + frames, dim=1)
        return self.window

    def _advance_tracks(self) -> torch.Tensor:
        self.states.append(self._state)
        i, length = self.index, self.states.maxlen
        pos_now, _, flying_now = self._state
        window = np.zeros((length, self.task.k_observed_neighbours, dyn.NEIGHBOUR_SLOT_SIZE))
        slots = self.nearest_slots(pos_now, flying_now)
        for w, (pos, vel, flying) in enumerate(self.states, start=length - len(self.states)):
            for slot, j in enumerate(slots):
                if flying[j]:
                    window[w, slot] = (pos[j, 0] - pos[i, 0], pos[j, 1] - pos[i, 1],
                                       vel[j, 0], vel[j, 1], 1.0)
        self.window = torch.as_tensor(window.reshape(length, -1),
                                      dtype=torch.float32).unsqueeze(0)
        return self.window

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        """The actor's action `[1, 2]` on `obs`, with the neighbour window advanced by one."""
        window = self.advance_window(obs)
        return self.actor(obs, window) if self.uses_history else self.actor(obs)

    def summary(self) -> dict:
        ms = sorted(1e3 * s for s in self.decision_s)
        return {"decisions": self.decisions, "uninformed_steps": self.uninformed_steps,
                "decision_ms_median": ms[len(ms) // 2] if ms else None,
                "decision_ms_max": ms[-1] if ms else None}


def load_onboard_actor(path: str, runtime: str, task: TaskConfig):
    """The exported actor of `path` (a flock-export folder) for `task`'s observation sizes."""
    try:
        actor = load_exported(path, runtime, threads=1)
    except (FileNotFoundError, ValueError) as error:
        raise TwinConfigError(f"fleet.onboard_policy={path!r}: {error}") from error
    expected = dyn.observation_sizes(task)
    if actor.manifest["sizes"] != expected:
        raise TwinConfigError(f"fleet.onboard_policy={path!r} was exported for observation "
                              f"sizes {actor.manifest['sizes']}, the fleet's task has {expected}")
    return actor

