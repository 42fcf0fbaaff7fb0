"""`flock-fleet`: the physical stand-in, N rotorpy multirotors that speak MAVLink over UDP.

Each UAV i is MAVLink system `system_id_base + i` on its own UDP socket (`base_port + i`; PX4
SITL's instance i uses 14580 + i the same way) and talks to the twin at `twin_base_port + i`
(protocol.py lists the messages). It starts from a task layout (`layouts_td(task, 1,
layout_seed)`: formation, target, obstacles) with the task's start velocity and flies in real
time at `vehicle.physics_rate_hz`:

- a fresh velocity set-point (received within `command_timeout_s`) is followed; one stamped
  older than the newest taken is dropped as out of order, unless it is more than 1 s older
  (the twin restarted, its clock with it);
- otherwise the UAV holds the position where the set-points stopped (PX4's offboard-loss
  habit) and logs `failsafe_hold`; the next fresh set-point resumes it (`failsafe_recovered`);
- at every task step (dt = 0.05 task s) the fleet applies the task's rules to its own true
  state (`dynamics.detect_collisions`, `update_status`): an arrived or collided UAV holds
  where it stopped, ignores set-points and reports its status in HEARTBEAT.

The fleet runs in real time. When the CPU cannot keep up and the simulation falls more than
`max_lag_s` behind, the simulated world pauses (`fell_behind`) instead of rushing to catch up;
the UAVs' clock (`time_boot_ms`, TIMESYNC) is simulated time plus those pauses, so it stays
within `max_lag_s` of the wall clock and the twin's clock offset holds.
The episode ends when no UAV flies or after `max_steps` steps. With `out_dir` the fleet writes
`trajectory/` (a `TensorDict.memmap` `[1, T + 1]` with `rollout.STATE_KEYS`, task units),
`metrics.json` (`metrics.evaluate_metrics` of that trajectory), `summary.json` and `events.jsonl`.
Undecodable datagrams are logged (`malformed_packet`) and ignored.

With `onboard_policy` (a `flock-export` folder) the fleet runs in onboard mode (onboard.py):
each UAV decides its own velocity every task step with the exported actor, from its own state
and the other UAVs' states the twin relays (`flock-twin mode=onboard`), and set-points from the
twin are rejected (`rejected_setpoint`).

With `autopilot: px4` each UAV keeps PX4's offboard rules (protocol.py): it starts armed in
HOLD at its start position, follows set-points only after a DO_SET_MODE to OFFBOARD that came
while they streamed in (`mode` events), and on losing them for `command_timeout_s` falls back
to HOLD (`offboard_lost`) until the next switch. `autopilot: follow` (the default) follows any
fresh set-point at once.
"""

from __future__ import annotations

import json
import math
import selectors
import socket
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict

from flock_torchrl import dynamics as dyn
from flock_torchrl.metrics import evaluate_metrics
from flock_torchrl.results import write_json_atomic
from flock_torchrl.rollout import STATE_KEYS, layouts_td
from flock_torchrl.task import TaskConfig
from flock_torchrl.twin.config import config_from_cli, reports_config_errors, run_until_stopped
from flock_torchrl.twin.events import EventLog
from flock_torchrl.twin.onboard import OnboardPilot, load_onboard_actor
from flock_torchrl.twin.protocol import (MAV_STATE_TO_STATUS, PX4_HOLD, PX4_MAIN_MODE_AUTO,
                                         PX4_MAIN_MODE_OFFBOARD, PX4_OFFBOARD,
                                         PX4_SUB_MODE_AUTO_LOITER, TWIN_COMPONENT,
                                         UAV_COMPONENT, Encoder, decode_datagram, mavlink,
                                         setpoint_problem)
from flock_torchrl.twin.scale import (TwinScale, enu_to_ned, finite_positive, require,
                                      resolvable_host, writable_path)
from flock_torchrl.twin.vehicle import Multicopter, VehicleConfig

MAX_DATAGRAM = 65535
AUTOPILOTS = ("follow", "px4")
CLOCK_RESET_MS = 1000  # a set-point this much older than the newest: the twin restarted


def _port(name: str, value: int, count: int, allow_zero: bool) -> None:
    low = 0 if allow_zero else 1
    require(isinstance(value, int) and low <= value <= 65535 - count,
            f"{name}={value!r} must be a port in [{low}, {65535 - count}]")


@dataclass
class FleetConfig:
    n_agents: int = 6  # N UAVs
    n_obstacles: int = 6  # M obstacles of the layout
    max_steps: int = 150  # episode length in task steps
    layout_seed: int = 0  # the layout is layouts_td(task, 1, layout_seed)
    host: str = "127.0.0.1"  # the UAVs' sockets bind here
    base_port: int = 14580  # UAV i binds base_port + i (0: any free port)
    twin_host: str = "127.0.0.1"  # where the twin (or a link relay) listens
    twin_base_port: int = 14540  # UAV i sends to twin_base_port + i
    twin_ports: list[int] = field(default_factory=list)  # explicit twin ports (overrides base)
    system_id_base: int = 1  # UAV i is MAVLink system system_id_base + i
    telemetry_rate_hz: float = 20.0  # LOCAL_POSITION_NED per UAV per second
    heartbeat_rate_hz: float = 1.0
    command_timeout_s: float = 0.5  # no fresh set-point for this long: hold position
    position_noise_m: float = 0.0  # std of Gaussian noise on reported positions
    velocity_noise_mps: float = 0.0  # std of Gaussian noise on reported velocities
    noise_seed: int = 0
    silent_uavs: list[int] = field(default_factory=list)  # these UAVs stop reporting ...
    silent_after_s: float = math.inf  # ... after this many seconds (fault injection)
    linger_s: float = 0.5  # keep serving this long after the episode ends
    max_lag_s: float = 0.1  # behind real time by more than this: pause the simulation instead
    out_dir: str | None = None  # where trajectory/, metrics.json, summary.json go
    onboard_policy: str | None = None  # a flock-export folder: each UAV runs that actor
    onboard_runtime: str = "onnx"  # onnx | torchscript
    neighbour_timeout_s: float = 0.3  # onboard: no relayed state for this long, no decision
    altitude_gain: float = 1.0  # onboard: vertical velocity (m/s) per metre of altitude error
    autopilot: str = "follow"  # follow: any fresh set-point; px4: PX4's offboard rules
    scale: TwinScale = field(default_factory=TwinScale)
    vehicle: VehicleConfig = field(default_factory=VehicleConfig)

    def __post_init__(self) -> None:
        require(isinstance(self.n_agents, int) and 1 <= self.n_agents <= 250,
                f"fleet.n_agents={self.n_agents!r} must be an int in [1, 250]")
        require(isinstance(self.n_obstacles, int) and self.n_obstacles >= 0,
                f"fleet.n_obstacles={self.n_obstacles!r} must be an int >= 0")
        require(isinstance(self.max_steps, int) and self.max_steps >= 1,
                f"fleet.max_steps={self.max_steps!r} must be an int >= 1")
        require(isinstance(self.layout_seed, int), f"fleet.layout_seed={self.layout_seed!r} "
                                                   f"must be an int")
        _port("fleet.base_port", self.base_port, self.n_agents, allow_zero=True)
        _port("fleet.twin_base_port", self.twin_base_port, self.n_agents, allow_zero=False)
        require(not self.twin_ports or (len(self.twin_ports) == self.n_agents and all(
            isinstance(p, int) and 0 < p <= 65535 for p in self.twin_ports)),
                f"fleet.twin_ports={self.twin_ports!r} must be empty or {self.n_agents} ports")
        require(isinstance(self.system_id_base, int)
                and 1 <= self.system_id_base <= 255 - self.n_agents,
                f"fleet.system_id_base={self.system_id_base!r} must be in "
                f"[1, {255 - self.n_agents}]")
        for name in ("telemetry_rate_hz", "heartbeat_rate_hz", "command_timeout_s"):
            finite_positive(f"fleet.{name}", getattr(self, name))
        require(self.telemetry_rate_hz <= self.vehicle.physics_rate_hz,
                f"fleet.telemetry_rate_hz={self.telemetry_rate_hz!r} must be <= "
                f"vehicle.physics_rate_hz={self.vehicle.physics_rate_hz!r}")
        finite_positive("fleet.max_lag_s", self.max_lag_s)
        for name in ("position_noise_m", "velocity_noise_mps", "linger_s"):
            value = getattr(self, name)
            require(isinstance(value, (int, float)) and math.isfinite(value) and value >= 0,
                    f"fleet.{name}={value!r} must be a finite number >= 0")
        require(all(isinstance(i, int) and 0 <= i < self.n_agents for i in self.silent_uavs),
                f"fleet.silent_uavs={self.silent_uavs!r} must be UAV indices in "
                f"[0, {self.n_agents - 1}]")
        require(isinstance(self.silent_after_s, (int, float)) and self.silent_after_s >= 0,
                f"fleet.silent_after_s={self.silent_after_s!r} must be >= 0")
        require(self.onboard_policy is None or (isinstance(self.onboard_policy, str)
                                                and self.onboard_policy != ""),
                f"fleet.onboard_policy={self.onboard_policy!r} must be null or a folder")
        require(self.onboard_runtime in ("onnx", "torchscript"),
                f"fleet.onboard_runtime={self.onboard_runtime!r} must be onnx or torchscript")
        for name in ("neighbour_timeout_s", "altitude_gain"):
            finite_positive(f"fleet.{name}", getattr(self, name))
        require(self.autopilot in AUTOPILOTS,
                f"fleet.autopilot={self.autopilot!r} must be one of {AUTOPILOTS}")
        require(self.autopilot == "follow" or self.onboard_policy is None,
                f"fleet.autopilot={self.autopilot!r}: onboard mode flies with autopilot follow")
        resolvable_host("fleet.host", self.host)
        resolvable_host("fleet.twin_host", self.twin_host)
        writable_path("fleet.out_dir", self.out_dir, folder=True)

    def task(self) -> TaskConfig:
        return TaskConfig().replace(n_agents=self.n_agents, n_obstacles=self.n_obstacles,
                                    max_steps=self.max_steps)

    def twin_addresses(self) -> list[tuple[str, int]]:
        ports = self.twin_ports or [self.twin_base_port + i for i in range(self.n_agents)]
        return [(self.twin_host, port) for port in ports]


class FleetUAV:
    """One UAV: its vehicle, socket, encoder and autopilot state."""

    def __init__(self, index: int, system_id: int, vehicle: Multicopter, sock: socket.socket,
                 twin_addr: tuple[str, int], start_velocity_ned: np.ndarray):
        self.index, self.system_id = index, system_id
        self.vehicle, self.sock, self.twin_addr = vehicle, sock, twin_addr
        self.encoder = Encoder(system_id, UAV_COMPONENT)
        self.setpoint_ned = start_velocity_ned  # the start velocity counts as the first command
        self.setpoint_time = 0.0  # fleet clock of the last accepted set-point
        self.setpoint_stamp = -1  # its time_boot_ms (the twin's clock)
        self.holding = False
        self.hold_position: np.ndarray | None = None
        self.status = dyn.FLYING
        self.offboard = True  # follows set-points (autopilot px4: only in OFFBOARD mode)
        self.failsafe = False  # holding because the set-points stopped


class Fleet:
    def __init__(self, cfg: FleetConfig, events: EventLog | None = None):
        self.cfg = cfg
        self.task = cfg.task()
        self.scale = cfg.scale
        out = Path(cfg.out_dir) if cfg.out_dir else None
        self.events = events or EventLog("fleet", out / "events.jsonl" if out else None)
        layout = layouts_td(self.task, 1, cfg.layout_seed)[0]
        self.layout = layout
        self.target = layout["target_pos"].double().numpy()
        self.obstacle_pos = layout["obstacle_pos"]
        self.obstacle_radius = layout["obstacle_radius"]
        start = layout["agents", "pos"].double().numpy()
        towards = self.target - start.mean(0)
        heading = math.atan2(towards[1], towards[0])
        start_vel = (self.task.start_speed_fraction * self.task.v_max
                     * np.array([math.cos(heading), math.sin(heading)]))
        self.rng = np.random.default_rng(cfg.noise_seed)
        self.selector = selectors.DefaultSelector()
        self.uavs: list[FleetUAV] = []
        for i, twin_addr in enumerate(cfg.twin_addresses()):
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.bind((cfg.host, cfg.base_port + i if cfg.base_port else 0))
            sock.setblocking(False)
            vehicle = Multicopter(cfg.vehicle, self.scale.task_to_enu(start[i]),
                                  self.scale.task_vel_to_enu(start_vel))
            uav = FleetUAV(i, cfg.system_id_base + i, vehicle, sock, twin_addr,
                           self.scale.task_vel_to_ned(start_vel))
            uav.offboard = cfg.autopilot == "follow"
            self.uavs.append(uav)
            self.selector.register(sock, selectors.EVENT_READ, uav)
        self.start_heading = heading
        self.clock = 0.0  # simulated seconds since start
        self.boot = time.monotonic()  # the UAVs' clock (time_boot_ms, TIMESYNC) runs from here
        self.wall_start = self.boot  # the wall time at which the simulation would be at 0
        self.max_lag_s = 0.0
        self.paused_s = 0.0
        self.records: list[dict[str, np.ndarray]] = []
        self.headings = np.full(cfg.n_agents, heading)
        self.has_collided = np.zeros(cfg.n_agents, dtype=bool)
        self.stop_requested = False
        self.pilots: list[OnboardPilot] = []
        if cfg.onboard_policy is not None:
            actor = load_onboard_actor(cfg.onboard_policy, cfg.onboard_runtime, self.task)
            self.pilots = [OnboardPilot(i, actor, self.task, layout, heading,
                                        cfg.neighbour_timeout_s) for i in range(cfg.n_agents)]
            # the first call of a runtime is slow: not in flight
            self.pilots[0].act(torch.zeros(1, actor.manifest["sizes"]["observation"]))
            self.pilots[0].history.clear()
        self.system_index = {u.system_id: u.index for u in self.uavs}

    @property
    def ports(self) -> list[int]:
        return [uav.sock.getsockname()[1] for uav in self.uavs]

    # ------------------------------------------------------------------ receiving
    def _receive(self, timeout: float) -> None:
        for key, _ in self.selector.select(timeout=timeout):
            uav: FleetUAV = key.data
            while True:
                try:
                    data, addr = uav.sock.recvfrom(MAX_DATAGRAM)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError as error:  # ICMP unreachable while the twin is down
                    self.events.log("socket_error", uav=uav.index, error=str(error))
                    break
                self.datagram(uav, data)

    def datagram(self, uav: FleetUAV, data: bytes) -> None:
        """Take one datagram that arrived for `uav`."""
        messages, errors = decode_datagram(data)
        for reason in errors:
            self.events.log("malformed_packet", uav=uav.index, reason=reason, size=len(data))
        for message in messages:
            self._handle(uav, message)

    def _handle(self, uav: FleetUAV, message) -> None:
        kind = message.get_type()
        if self.pilots and kind in ("LOCAL_POSITION_NED", "HEARTBEAT"):
            self._relayed(uav, message)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            problem = setpoint_problem(message, uav.system_id)
            if problem is None and self.pilots:
                problem = "onboard mode: the UAV decides itself"
            if problem is not None:
                self.events.log("rejected_setpoint", uav=uav.index, reason=problem)
            elif uav.setpoint_stamp - CLOCK_RESET_MS < message.time_boot_ms <= uav.setpoint_stamp:
                self.events.log("out_of_order_setpoint", uav=uav.index,
                                stamp_ms=message.time_boot_ms, newest_ms=uav.setpoint_stamp)
            else:
                if message.time_boot_ms <= uav.setpoint_stamp:
                    self.events.log("setpoint_clock_reset", uav=uav.index,
                                    stamp_ms=message.time_boot_ms, newest_ms=uav.setpoint_stamp)
                uav.setpoint_stamp = message.time_boot_ms
                uav.setpoint_ned = np.array([message.vx, message.vy, message.vz])
                uav.setpoint_time = self.clock
        elif kind == "TIMESYNC" and message.tc1 == 0:
            self._send(uav, uav.encoder.timesync(int(self.boot_time() * 1e9), message.ts1))
        elif kind == "COMMAND_LONG" and message.target_system == uav.system_id:
            result = self._command(uav, message)
            self.events.log("command", uav=uav.index, command=message.command, result=result)
            self._send(uav, uav.encoder.command_ack(message.command, result,
                                                    message.get_srcSystem()))

    def _command(self, uav: FleetUAV, message) -> int:
        """The MAV_RESULT of a COMMAND_LONG: arming (in flight: already armed; disarming
        refused) and mode switches to OFFBOARD (only while set-points stream in) or HOLD."""
        if message.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            return mavlink.MAV_RESULT_ACCEPTED if message.param1 == 1 else mavlink.MAV_RESULT_DENIED
        if message.command != mavlink.MAV_CMD_DO_SET_MODE:
            return mavlink.MAV_RESULT_UNSUPPORTED
        main_mode, sub_mode = int(message.param2), int(message.param3)
        if not int(message.param1) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return mavlink.MAV_RESULT_UNSUPPORTED
        if main_mode == PX4_MAIN_MODE_OFFBOARD:
            streaming = (uav.setpoint_stamp >= 0
                         and self.clock - uav.setpoint_time <= self.cfg.command_timeout_s)
            if not streaming or uav.status != dyn.FLYING:
                return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
            self._set_offboard(uav, True)
            return mavlink.MAV_RESULT_ACCEPTED
        if main_mode == PX4_MAIN_MODE_AUTO and sub_mode == PX4_SUB_MODE_AUTO_LOITER:
            self._set_offboard(uav, False)
            return mavlink.MAV_RESULT_ACCEPTED
        return mavlink.MAV_RESULT_UNSUPPORTED

    def _set_offboard(self, uav: FleetUAV, offboard: bool) -> None:
        if self.cfg.autopilot == "px4" and offboard != uav.offboard:
            uav.offboard = offboard
            self.events.log("mode", uav=uav.index, mode="offboard" if offboard else "hold",
                            clock=round(self.clock, 3))
            self._send(uav, self._heartbeat(uav))

    def _heartbeat(self, uav: FleetUAV, holding: bool | None = None) -> bytes:
        if self.cfg.autopilot == "px4":
            return uav.encoder.px4_heartbeat(uav.status, PX4_OFFBOARD if uav.offboard
                                             else PX4_HOLD)
        return uav.encoder.uav_heartbeat(uav.status, uav.holding if holding is None else holding)

    def _relayed(self, uav: FleetUAV, message) -> None:
        """A state of another UAV relayed by the twin (onboard mode)."""
        source = self.system_index.get(message.get_srcSystem())
        if source is None:  # the twin's own HEARTBEAT carries nothing to take
            if message.get_type() != "HEARTBEAT":
                self.events.log("rejected_relay", uav=uav.index, message=message.get_type(),
                                system_id=message.get_srcSystem(), reason="not a fleet UAV")
            return
        if message.get_srcComponent() != TWIN_COMPONENT:
            self.events.log("rejected_relay", uav=uav.index, message=message.get_type(),
                            system_id=message.get_srcSystem(),
                            reason=f"component {message.get_srcComponent()} is not the twin's")
            return
        pilot = self.pilots[uav.index]
        if message.get_type() == "HEARTBEAT":
            status = MAV_STATE_TO_STATUS.get(message.system_status)
            problem = (f"system_status {message.system_status}" if status is None else
                       pilot.relayed(source, self.clock, -1, status=status))
        else:
            values = np.array([message.x, message.y, message.z, message.vx, message.vy,
                               message.vz])
            if not np.isfinite(values).all():
                problem = "non-finite state"
            else:
                problem = pilot.relayed(source, self.clock, message.time_boot_ms,
                                        self.scale.ned_to_task(values[:3]),
                                        self.scale.ned_vel_to_task(values[3:]))
        if problem is not None:
            self.events.log("rejected_relay", uav=uav.index, system_id=message.get_srcSystem(),
                            message=message.get_type(), reason=problem)

    def _onboard_decisions(self) -> None:
        """Each flying UAV's own decision for the coming task step (onboard mode)."""
        state = self.true_state()
        for uav, pilot in zip(self.uavs, self.pilots):
            if uav.status != dyn.FLYING:
                continue
            velocity = pilot.decide(self.clock, state["pos"][uav.index], state["vel"][uav.index],
                                    self.boot_time())
            if velocity is None:  # no recent relay: no command, the failsafe takes over
                continue
            vel_ned = self.scale.task_vel_to_ned(velocity)
            down = enu_to_ned(uav.vehicle.position)[2]
            vel_ned[2] = self.cfg.altitude_gain * (-self.scale.altitude_m - down)
            uav.setpoint_ned, uav.setpoint_time = vel_ned, self.clock

    def boot_time(self) -> float:
        """Seconds of the UAVs' own clock: simulated time plus the pauses, i.e. the wall time
        since the fleet started at which the simulation was due to reach its present state
        (within `max_lag_s` of the wall clock)."""
        return self.clock + (self.wall_start - self.boot)

    def _can_send(self, uav: FleetUAV) -> bool:
        return not (uav.index in self.cfg.silent_uavs and self.clock >= self.cfg.silent_after_s)

    def _send(self, uav: FleetUAV, data: bytes) -> None:
        if not self._can_send(uav):
            return
        try:
            uav.sock.sendto(data, uav.twin_addr)
        except OSError as error:
            self.events.log("socket_error", uav=uav.index, error=str(error))

    # ------------------------------------------------------------------ autopilot
    def _velocity_command(self, uav: FleetUAV) -> np.ndarray:
        """The ENU velocity set-point of the UAV's inner loop for this physics step."""
        fresh = self.clock - uav.setpoint_time <= self.cfg.command_timeout_s
        if not fresh and uav.offboard and self.cfg.autopilot == "px4":
            self.events.log("offboard_lost", uav=uav.index, clock=round(self.clock, 3))
            self._set_offboard(uav, False)  # PX4 leaves OFFBOARD on set-point loss
        should_hold = uav.status != dyn.FLYING or not fresh or not uav.offboard
        if should_hold and not uav.holding:
            uav.holding, uav.hold_position = True, uav.vehicle.position.copy()
            if uav.status == dyn.FLYING and not fresh:
                uav.failsafe = True
                self.events.log("failsafe_hold", uav=uav.index, clock=round(self.clock, 3),
                                boot_s=round(self.boot_time(), 3),
                                since_setpoint_s=round(self.clock - uav.setpoint_time, 3))
        elif not should_hold and uav.holding:
            uav.holding = False
            if uav.failsafe:
                uav.failsafe = False
                self.events.log("failsafe_recovered", uav=uav.index, clock=round(self.clock, 3),
                                boot_s=round(self.boot_time(), 3))
        if uav.holding:
            return uav.vehicle.hold_velocity(uav.hold_position)
        n, e, d = uav.setpoint_ned
        return np.array([e, n, -d])

    # ------------------------------------------------------------------ task rules
    def true_state(self) -> dict[str, np.ndarray]:
        pos = np.stack([self.scale.enu_to_task(u.vehicle.position) for u in self.uavs])
        vel = np.stack([self.scale.enu_vel_to_task(u.vehicle.velocity) for u in self.uavs])
        return {"pos": pos, "vel": vel}

    def _apply_task_rules(self) -> None:
        state = self.true_state()
        pos = torch.as_tensor(state["pos"], dtype=torch.float32).unsqueeze(0)
        status = torch.as_tensor([[u.status for u in self.uavs]], dtype=torch.long)
        active = status == dyn.FLYING
        collisions = dyn.detect_collisions(
            dyn.pairwise_distance(pos),
            dyn.obstacle_surface_distance(pos, self.obstacle_pos.unsqueeze(0),
                                          self.obstacle_radius.unsqueeze(0)),
            active, self.task.d1, self.task.d3)
        new_status = dyn.update_status(status, pos, self.layout["target_pos"].unsqueeze(0),
                                       self.task.target_radius, collisions, True)[0]
        self.has_collided |= collisions.any[0].numpy()
        speed = np.linalg.norm(state["vel"], axis=-1)
        moving = speed > 1e-6
        self.headings = np.where(moving, np.arctan2(state["vel"][:, 1], state["vel"][:, 0]),
                                 self.headings)
        for uav, value in zip(self.uavs, new_status.tolist()):
            if value != uav.status:
                uav.status = value
                self.events.log("status", uav=uav.index, status=value, step=len(self.records),
                                with_uav=bool(collisions.with_uav[0, uav.index]),
                                with_obstacle=bool(collisions.with_obstacle[0, uav.index]))
                self._send(uav, self._heartbeat(uav, holding=True))
        self._record(state)

    def _record(self, state: dict[str, np.ndarray]) -> None:
        self.records.append({"pos": state["pos"], "vel": state["vel"],
                             "heading": self.headings.copy(),
                             "status": np.array([u.status for u in self.uavs]),
                             "has_collided": self.has_collided.copy()})

    def trajectory(self) -> TensorDict:
        """The recorded true states as a `[1, T + 1]` tensordict with `STATE_KEYS`, padded to
        `max_steps + 1` with the final state (as `rollout.fly_episodes` does)."""
        records = self.records + [self.records[-1]] * (self.task.max_steps + 1 - len(self.records))
        steps = len(records)

        def stack(name, dtype):
            return torch.as_tensor(np.stack([r[name] for r in records]), dtype=dtype)

        agents = TensorDict({"pos": stack("pos", torch.float32), "vel": stack("vel", torch.float32),
                             "heading": stack("heading", torch.float32),
                             "status": stack("status", torch.long),
                             "has_collided": stack("has_collided", torch.bool)},
                            batch_size=[steps, self.cfg.n_agents])
        td = TensorDict({"agents": agents,
                         "target_pos": self.layout["target_pos"].expand(steps, 2).clone(),
                         "obstacle_pos": self.layout["obstacle_pos"].expand(
                             steps, *self.layout["obstacle_pos"].shape).clone(),
                         "obstacle_radius": self.layout["obstacle_radius"].expand(
                             steps, *self.layout["obstacle_radius"].shape).clone()},
                        batch_size=[steps])
        return td.select(*STATE_KEYS).unsqueeze(0)

    # ------------------------------------------------------------------ main loop
    def begin(self) -> None:
        """Start the clocks and record the start state (before the first `emit`)."""
        cfg = self.cfg
        self.physics_dt = 1.0 / cfg.vehicle.physics_rate_hz
        self.ticks_per_step = max(1, round(self.scale.to_seconds(self.task.dt) / self.physics_dt))
        self.ticks_per_telemetry = max(1, round(cfg.vehicle.physics_rate_hz
                                                / cfg.telemetry_rate_hz))
        self.ticks_per_heartbeat = max(1, round(cfg.vehicle.physics_rate_hz
                                                / cfg.heartbeat_rate_hz))
        self.events.log("started", ports=self.ports, twin=[list(u.twin_addr) for u in self.uavs],
                        system_ids=[u.system_id for u in self.uavs],
                        layout_seed=cfg.layout_seed)
        self.boot = self.wall_start = time.monotonic()
        self._record(self.true_state())
        self.tick, self.end_tick = 0, None

    def emit(self) -> None:
        """The HEARTBEATs and telemetry due at this physics tick."""
        if self.tick % self.ticks_per_heartbeat == 0:
            for uav in self.uavs:
                self._send(uav, self._heartbeat(uav))
        if self.tick % self.ticks_per_telemetry == 0:
            self._send_telemetry()

    def advance(self) -> bool:
        """One physics tick: every vehicle steps; at task steps the task's rules (and onboard
        decisions) apply. False once the episode and `linger_s` after it are over."""
        for uav in self.uavs:
            uav.vehicle.step(self._velocity_command(uav))
        self.tick += 1
        self.clock = self.tick * self.physics_dt
        if self.end_tick is None and self.tick % self.ticks_per_step == 0:
            self._apply_task_rules()
            if self.pilots:
                self._onboard_decisions()
            steps = len(self.records) - 1
            if steps >= self.task.max_steps or all(u.status != dyn.FLYING for u in self.uavs):
                self.end_tick = self.tick + round(self.cfg.linger_s / self.physics_dt)
                self.events.log("episode_end", steps=steps, status=[u.status for u in self.uavs])
        return self.end_tick is None or self.tick < self.end_tick

    def run(self) -> dict[str, Any]:
        self.begin()
        while not self.stop_requested:
            self.emit()
            lag = time.monotonic() - self.wall_start - self.clock
            self.max_lag_s = max(self.max_lag_s, lag)
            if lag > self.cfg.max_lag_s:  # starved: the world pauses rather than rushing
                self.wall_start += lag
                self.paused_s += lag
                self.events.log("fell_behind", lag_s=round(lag, 3), clock=round(self.clock, 3))
                lag = 0.0
            self._receive(timeout=max(0.0, -lag))
            if not self.advance():
                break
        return self.finish()

    def _send_telemetry(self) -> None:
        time_ms = int(round(self.boot_time() * 1000))
        for uav in self.uavs:
            pos, vel = enu_to_ned(uav.vehicle.position), enu_to_ned(uav.vehicle.velocity)
            if self.cfg.position_noise_m:
                pos = pos + self.rng.normal(0.0, self.cfg.position_noise_m, 3)
            if self.cfg.velocity_noise_mps:
                vel = vel + self.rng.normal(0.0, self.cfg.velocity_noise_mps, 3)
            self._send(uav, uav.encoder.local_position(time_ms, pos, vel))

    def finish(self) -> dict[str, Any]:
        wall = time.monotonic() - self.boot
        summary = {"steps": len(self.records) - 1, "sim_s": self.clock, "wall_s": wall,
                   "real_time_factor": self.clock / wall if wall > 0 else None,
                   "max_lag_s": self.max_lag_s, "paused_s": self.paused_s, "final_status": [u.status for u in self.uavs],
                   "events": dict(self.events.counts)}
        if self.pilots:
            summary["onboard"] = [p.summary() for p in self.pilots]
        traj = self.trajectory()
        summary["metrics"] = evaluate_metrics(traj, self.task)
        if self.cfg.out_dir:
            out = Path(self.cfg.out_dir)
            out.mkdir(parents=True, exist_ok=True)
            traj.memmap(out / "trajectory")
            write_json_atomic(out / "metrics.json", summary["metrics"], indent=1)
            if self.pilots:  # every onboard decision: what the UAV observed and did
                records = sorted((r for p in self.pilots for r in p.records),
                                 key=lambda r: (r["clock"], r["uav"]))
                with open(out / "onboard.jsonl", "w") as f:
                    f.writelines(json.dumps(record) + "\n" for record in records)
            write_json_atomic(out / "summary.json", {**summary, "config": asdict(self.cfg)},
                              indent=1, default=str)
        self.events.log("finished", **{k: v for k, v in summary.items() if k != "metrics"})
        self.close()
        return summary

    def close(self) -> None:
        for uav in self.uavs:
            self.selector.unregister(uav.sock)
            uav.sock.close()
        self.selector.close()
        self.events.close()


@reports_config_errors
def main(argv: list[str] | None = None) -> None:
    cfg = config_from_cli(FleetConfig, "flock-fleet", __doc__.splitlines()[0], "fleet.yaml", argv)
    torch.set_num_threads(1)
    summary = run_until_stopped(Fleet(cfg), "fleet_ports")
    print(json.dumps({k: summary[k] for k in ("steps", "real_time_factor", "final_status")}),
          flush=True)


if __name__ == "__main__":
    main()
