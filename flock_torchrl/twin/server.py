"""`flock-twin`: the twin server. It listens for each UAV's telemetry on its own UDP port
(`base_port + i`, PX4 SITL's offboard port of instance i when the base is 14540), estimates
every UAV's state (estimator.py), keeps a `FlockingEnv` mirror (num_envs = 1) in that state and,
in `central` mode, flies the fleet with a policy: every control step (the task's dt) it resets
the mirror to the estimated state (`reset(td, set_state=True, set_motion=True)`), runs the
policy on the mirror's observation, turns each action into a velocity with the task's motion
rule and sends it as a SET_POSITION_TARGET_LOCAL_NED to the address the UAV's telemetry came
from. `monitor` mode estimates and mirrors but sends no set-point. In `onboard` mode the UAVs
decide for themselves with an exported actor (onboard.py): every control step the twin relays
to each flying UAV its estimates of the other UAVs (HEARTBEAT with the status and
LOCAL_POSITION_NED, packed with their system ids and the twin's component id, one datagram).

Safety: a UAV whose newest sample is older than `stale_after_s` is stale and gets no set-point
(the fleet's failsafe then holds it); in the mirror it sits at its last estimate with zero
velocity. Events (`stale`, `recovered`, `desync`, `resynced`, `malformed_packet`,
`out_of_order_sample`, `foreign_system`, `fleet_clock_reset`, `status`) go to `events.jsonl`.
After each step the mirror is stepped with the same actions: its prediction of the next state
against the filter's estimate at that time, once telemetry of it arrives, is the digital model's
one-step error (`model_error`). The mirror's
velocity response is the digital model's (`velocity_lag`, or `velocity_omega` and
`velocity_zeta`), fitted to the telemetry in flight with `calibrate_after_steps`
(calibration.py).

With `engage_offboard` (for PX4 vehicles, protocol.py) the twin arms each UAV it streams
set-points to and switches it to OFFBOARD, again every `engage_retry_s` while its HEARTBEAT
says another mode (`engage_request`, `offboard_engaged`, `offboard_lost`, `command_ack`
events).
"""

from __future__ import annotations

import json
import math
import selectors
import socket
import time
from collections import deque
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from flock_torchrl import dynamics as dyn
from flock_torchrl.envs.flocking import FlockingEnv
from flock_torchrl.envs.history import NeighbourWindow
from flock_torchrl.policies import POLICY_NAMES
from flock_torchrl.results import write_json_atomic
from flock_torchrl.rollout import layouts_td
from flock_torchrl.task import TaskConfig
from flock_torchrl.twin.calibration import (MODELS, TASK_MODEL, CommandLog, Sample,
                                            VelocityModel, accel_from_history, calibrate,
                                            fitted_model, predict, predict_motion)
from flock_torchrl.twin.config import config_from_cli, reports_config_errors, run_until_stopped
from flock_torchrl.twin.continual import ContinualConfig, ContinualLearner
from flock_torchrl.twin.estimator import EstimatorConfig, KalmanTrack
from flock_torchrl.twin.events import EventLog
from flock_torchrl.twin.protocol import (MAV_STATE_TO_STATUS, PX4_OFFBOARD, TWIN_COMPONENT,
                                         Encoder, decode_datagram, mavlink)
from flock_torchrl.twin.scale import (TwinScale, finite_positive, require, resolvable_host,
                                      writable_path)

MODES = ("central", "monitor", "onboard")
MAX_DATAGRAM = 65535
CLOCK_RESET_S = 2.0  # a sample this much older than the newest means the fleet restarted
SUMMARY_EVERY_TICKS = 20  # summary.json is rewritten this often, and at the end
TIMESYNC_KEEP = 5  # replies kept; the one with the smallest round trip sets the offset


@dataclass
class TwinConfig:
    n_agents: int = 6  # must match the fleet
    n_obstacles: int = 6
    max_steps: int = 150
    layout_seed: int = 0  # the twin knows the scene: layouts_td(task, 1, layout_seed)
    host: str = "127.0.0.1"
    base_port: int = 14540  # UAV i's telemetry arrives at base_port + i (0: any free ports)
    ports: list[int] = field(default_factory=list)  # explicit ports per UAV (overrides base)
    system_id_base: int = 1  # UAV i is MAVLink system system_id_base + i
    system_id: int = 255  # the twin's own MAVLink system id (a ground station's usual one)
    mode: str = "central"  # central: command every UAV; monitor: estimate and mirror only;
    # onboard: relay the other UAVs' estimates to each UAV, which runs its own exported actor
    policy: str = "apf_spread"  # a registered controller name or a trained run / policy.pt
    stale_after_s: float = 0.3  # newest sample older than this: stale, no set-point
    desync_innovation: float = 0.05  # task units: innovation above this ...
    desync_samples: int = 3  # ... for this many samples in a row flags desync
    heartbeat_rate_hz: float = 1.0
    timesync_rate_hz: float = 1.0
    altitude_gain: float = 1.0  # /s: vertical set-point per metre of altitude error
    duration_s: float = 60.0  # the twin stops after this long ...
    done_linger_s: float = 0.5  # ... or this long after every UAV reported arrived/collided
    out_dir: str | None = None  # events.jsonl, ticks.jsonl (as it goes), summary.json (each s)
    ready_file: str | None = None  # {"ports": [...]} written once the sockets are bound
    velocity_lag: float = 1.0  # the digital model's velocity response (1: the task's instant one)
    velocity_omega: float | None = None  # the second-order response instead (per task second;
    # velocity_lag must be 1; null: none)
    velocity_zeta: float = 0.41  # ... its damping
    calibrate_after_steps: int = 0  # fit the digital model to the telemetry after this many
    # control steps and use it from then on (0: never)
    calibration_model: str = "lag"  # what the fit fits: lag (velocity_lag) | second_order
    # (velocity_omega and velocity_zeta, 1-8 steps ahead)
    calibration_horizon_steps: int = 1  # the lag's fit minimises the prediction error this far
    # ahead (task steps)
    predict_with_model: bool = False  # mirror each UAV where the digital model puts it when the
    # next set-point reaches it (under the set-points in flight); False: the filter's estimate now
    engage_offboard: bool = False  # central mode: arm PX4 UAVs and switch them to OFFBOARD
    engage_retry_s: float = 0.5  # ... again after this long while a UAV is in another mode
    continual: ContinualConfig = field(default_factory=ContinualConfig)  # online fine-tuning
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    scale: TwinScale = field(default_factory=TwinScale)

    def __post_init__(self) -> None:
        require(isinstance(self.n_agents, int) and 1 <= self.n_agents <= 250,
                f"twin.n_agents={self.n_agents!r} must be an int in [1, 250]")
        require(isinstance(self.n_obstacles, int) and self.n_obstacles >= 0,
                f"twin.n_obstacles={self.n_obstacles!r} must be an int >= 0")
        require(isinstance(self.max_steps, int) and self.max_steps >= 1,
                f"twin.max_steps={self.max_steps!r} must be an int >= 1")
        require(isinstance(self.base_port, int) and 0 <= self.base_port <= 65535 - self.n_agents,
                f"twin.base_port={self.base_port!r} must be a port in "
                f"[0, {65535 - self.n_agents}]")
        require(not self.ports or (len(self.ports) == self.n_agents and all(
            isinstance(p, int) and 0 < p <= 65535 for p in self.ports)),
                f"twin.ports={self.ports!r} must be empty or {self.n_agents} ports")
        require(isinstance(self.system_id_base, int)
                and 1 <= self.system_id_base <= 255 - self.n_agents,
                f"twin.system_id_base={self.system_id_base!r} must be in "
                f"[1, {255 - self.n_agents}]")
        require(isinstance(self.system_id, int) and 1 <= self.system_id <= 255 and not (
            self.system_id_base <= self.system_id < self.system_id_base + self.n_agents),
                f"twin.system_id={self.system_id!r} must be in [1, 255] and not a UAV's id")
        require(self.mode in MODES, f"twin.mode={self.mode!r} must be one of {MODES}")
        require(isinstance(self.policy, str) and self.policy != "",
                f"twin.policy={self.policy!r} must be a policy name or path")
        for name in ("stale_after_s", "desync_innovation", "heartbeat_rate_hz",
                     "timesync_rate_hz", "altitude_gain", "duration_s", "done_linger_s"):
            finite_positive(f"twin.{name}", getattr(self, name))
        require(isinstance(self.velocity_lag, (int, float)) and 0 < self.velocity_lag <= 1,
                f"twin.velocity_lag={self.velocity_lag!r} must be in (0, 1]")
        require(self.velocity_omega is None or (isinstance(self.velocity_omega, (int, float))
                                                and math.isfinite(self.velocity_omega)
                                                and self.velocity_omega > 0),
                f"twin.velocity_omega={self.velocity_omega!r} must be null or a finite number > 0")
        require(isinstance(self.velocity_zeta, (int, float)) and math.isfinite(self.velocity_zeta)
                and self.velocity_zeta >= 0,
                f"twin.velocity_zeta={self.velocity_zeta!r} must be a finite number >= 0")
        require(self.velocity_omega is None or self.velocity_lag == 1,
                f"twin.velocity_lag={self.velocity_lag!r} must be 1 with twin.velocity_omega="
                f"{self.velocity_omega!r} (one velocity response)")
        require(self.calibration_model in MODELS,
                f"twin.calibration_model={self.calibration_model!r} must be one of {MODELS}")
        require(isinstance(self.calibrate_after_steps, int) and self.calibrate_after_steps >= 0,
                f"twin.calibrate_after_steps={self.calibrate_after_steps!r} must be an int >= 0")
        require(isinstance(self.calibration_horizon_steps, int)
                and self.calibration_horizon_steps >= 1,
                f"twin.calibration_horizon_steps={self.calibration_horizon_steps!r} must be an "
                f"int >= 1")
        require(isinstance(self.engage_offboard, bool),
                f"twin.engage_offboard={self.engage_offboard!r} must be true or false")
        finite_positive("twin.engage_retry_s", self.engage_retry_s)
        require(isinstance(self.predict_with_model, bool),
                f"twin.predict_with_model={self.predict_with_model!r} must be true or false")
        require(isinstance(self.desync_samples, int) and self.desync_samples >= 1,
                f"twin.desync_samples={self.desync_samples!r} must be an int >= 1")
        resolvable_host("twin.host", self.host)
        writable_path("twin.out_dir", self.out_dir, folder=True)
        writable_path("twin.ready_file", self.ready_file, folder=False)

    def task(self) -> TaskConfig:
        return TaskConfig().replace(n_agents=self.n_agents, n_obstacles=self.n_obstacles,
                                    max_steps=self.max_steps)


class TwinUAV:
    """What the twin knows of one UAV."""

    def __init__(self, index: int, system_id: int, sock: socket.socket, cfg: TwinConfig,
                 heading: float):
        self.index, self.system_id, self.sock = index, system_id, sock
        self.track = KalmanTrack(cfg.estimator)
        self.fleet_addr: tuple[str, int] | None = None
        self.offset: float | None = None  # fleet clock - twin clock, seconds
        self.offset_source = "none"
        self.timesync: deque[tuple[float, float]] = deque(maxlen=TIMESYNC_KEEP)  # (rtt, offset)
        self.timesync_requested = False
        self.newest_stamp_ms: int | None = None
        self.down_m: float | None = None
        self.status = dyn.FLYING
        self.heading = heading  # the heading of the last commanded velocity
        self.stale = True
        self.ever_heard = False
        self.acquired = False  # was fresh once
        self.desync_run = 0
        self.desync = False
        self.samples = 0
        self.commands = 0
        self.px4 = False  # its HEARTBEAT comes from a PX4 autopilot
        self.offboard: bool | None = None  # in PX4's OFFBOARD mode, as last heard
        self.next_engage = 0.0  # twin clock of the next arm / OFFBOARD request
        self.relays = 0  # onboard mode: datagrams of the others' states sent to it
        self.relay_stamp_ms = -1  # the newest stamp of those
        self.max_command_age_s = 0.0
        self.innovations: list[float] = []
        self.model_errors: list[float] = []
        # the mirror's predictions of where the UAV will be, as (task time, position), scored
        # against the filter's estimate at that time once telemetry of it arrives
        self.pending_predictions: deque[tuple[float, np.ndarray]] = deque()
        self.samples_log: list[Sample] = []  # telemetry on the twin's clock, task units
        self.commands_log = CommandLog()  # set-points sent, and the downlink delay estimate
        self.prediction_errors: dict[str, list[float]] = {"task_model": [], "digital_model": []}


class TwinServer:
    def __init__(self, cfg: TwinConfig, events: EventLog | None = None,
                 learner: ContinualLearner | None = None):
        """`learner`: a continual learner of an earlier flight to go on with (its actor's
        weights fly from the start), instead of a new one from `cfg.continual`."""
        from flock_torchrl.evaluate import load_policy

        self.cfg = cfg
        self.task = cfg.task()
        self.scale = cfg.scale
        out = Path(cfg.out_dir) if cfg.out_dir else None
        self.out = out
        self.events = events or EventLog("twin", out / "events.jsonl" if out else None)
        self.layout = layouts_td(self.task, 1, cfg.layout_seed)
        self.policy = load_policy(cfg.policy, self.task) if cfg.mode == "central" else None
        self.learner = None
        if cfg.continual.checkpoint is not None:
            require(self.policy is not None and cfg.policy not in POLICY_NAMES,
                    f"twin.continual.checkpoint={cfg.continual.checkpoint!r} needs mode=central "
                    f"and a trained policy (twin.policy={cfg.policy!r}, mode={cfg.mode!r})")
            if learner is None:
                learner = ContinualLearner(cfg.continual, self.policy.module, self.task)
            else:
                learner.serve(self.policy.module)
            self.learner = learner
        self._flown: tuple | None = None  # the last step's (observation, action, state, commanded)
        self.history = NeighbourWindow(self.policy.neighbour_history if self.policy else "frames",
                                       self.policy.history_length if self.policy else 1,
                                       self.task)
        self.model = VelocityModel(cfg.velocity_lag, cfg.velocity_omega, cfg.velocity_zeta)
        self.calibration: dict[str, Any] | None = None
        self.mirror = self._make_mirror()
        start = self.layout["agents", "pos"][0]
        towards = self.layout["target_pos"][0] - start.mean(0)
        self.start_heading = math.atan2(float(towards[1]), float(towards[0]))
        if self.policy is not None:  # the first call of an LSTM actor takes ~0.4 s: not in flight
            with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
                obs = self.mirror.reset(self.layout.clone(), set_state=True)
                self.policy.module(self._with_history(obs))
            self.history.clear()
        self.selector = selectors.DefaultSelector()
        self.uavs: list[TwinUAV] = []
        for i in range(cfg.n_agents):
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            port = cfg.ports[i] if cfg.ports else (cfg.base_port + i if cfg.base_port else 0)
            sock.bind((cfg.host, port))
            sock.setblocking(False)
            uav = TwinUAV(i, cfg.system_id_base + i, sock, cfg, self.start_heading)
            self.uavs.append(uav)
            self.selector.register(sock, selectors.EVENT_READ, uav)
        self.encoder = Encoder(cfg.system_id, TWIN_COMPONENT)
        # onboard mode: the other UAVs' estimates go out under their system ids
        self.relay_encoders = [Encoder(u.system_id, TWIN_COMPONENT) for u in self.uavs]
        self.start = time.monotonic()
        self.ticks: list[dict[str, Any]] = []
        self._ticks_file = self._telemetry_file = None
        self.step_s = self.scale.to_seconds(self.task.dt)
        if out is not None:  # written as the run goes, so a crashed twin leaves its record
            out.mkdir(parents=True, exist_ok=True)
            self._ticks_file = open(out / "ticks.jsonl", "w", buffering=1)
            self._telemetry_file = open(out / "telemetry.jsonl", "w", buffering=1)
            self._log_record({"kind": "header", "dt": self.task.dt})
        self.stop_requested = False
        if cfg.ready_file:
            path = Path(cfg.ready_file)
            tmp = path.with_name(path.name + ".tmp")
            tmp.write_text(json.dumps({"ports": self.ports}))
            tmp.replace(path)

    def _make_mirror(self) -> FlockingEnv:
        # the link's delays are the twin's to predict across (predict_with_model), not the
        # mirror's to queue: it is reset to the estimated state every tick
        mirror = FlockingEnv(num_envs=1, task=self.task.replace(**self.model.task_keys(),
                                                                command_delay_steps=0))
        # a mid-flight mirror state may hold arrived or collided UAVs, or none flying
        mirror._allow_done_after_reset = True
        return mirror

    @property
    def ports(self) -> list[int]:
        return [uav.sock.getsockname()[1] for uav in self.uavs]

    def now(self) -> float:
        return time.monotonic() - self.start

    # ------------------------------------------------------------------ receiving
    def _receive(self, timeout: float) -> None:
        for key, _ in self.selector.select(timeout=timeout):
            uav: TwinUAV = key.data
            while True:
                try:
                    data, addr = uav.sock.recvfrom(MAX_DATAGRAM)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError as error:
                    self.events.log("socket_error", uav=uav.index, error=str(error))
                    break
                self.datagram(uav, data, addr, self.now())

    def datagram(self, uav: TwinUAV, data: bytes, addr: tuple[str, int],
                 received: float) -> None:
        """Take one datagram that arrived at `uav`'s port from `addr` at `received`."""
        messages, errors = decode_datagram(data)
        for reason in errors:
            self.events.log("malformed_packet", uav=uav.index, reason=reason, size=len(data))
        for message in messages:
            if message.get_srcSystem() != uav.system_id:
                self.events.log("foreign_system", uav=uav.index,
                                system_id=message.get_srcSystem())
                continue
            uav.fleet_addr = addr
            self._handle(uav, message, received)

    def _handle(self, uav: TwinUAV, message, received: float) -> None:
        kind = message.get_type()
        if kind == "LOCAL_POSITION_NED":
            self._telemetry(uav, message, received)
        elif kind == "HEARTBEAT":
            status = MAV_STATE_TO_STATUS.get(message.system_status)
            if status is not None and status != uav.status:
                uav.status = status
                self.events.log("status", uav=uav.index, status=status)
            if message.autopilot == mavlink.MAV_AUTOPILOT_PX4:
                uav.px4 = True
                offboard = message.custom_mode == PX4_OFFBOARD
                if offboard != uav.offboard and (offboard or uav.offboard):
                    self.events.log("offboard_engaged" if offboard else "offboard_lost",
                                    uav=uav.index, clock=round(received, 3))
                uav.offboard = offboard
        elif kind == "COMMAND_ACK":
            self.events.log("command_ack", uav=uav.index, command=message.command,
                            result=message.result)
        elif kind == "TIMESYNC" and message.tc1 != 0:
            rtt = received - message.ts1 * 1e-9
            if 0 <= rtt < 5.0:
                uav.timesync.append((rtt, message.tc1 * 1e-9 - (message.ts1 * 1e-9 + rtt / 2)))
                uav.offset = min(uav.timesync)[1]
                uav.offset_source = "timesync"
                uav.commands_log.delay = self.scale.to_task_time(min(uav.timesync)[0] / 2)
                self._log_record({"kind": "delay", "uav": uav.index,
                                  "delay": uav.commands_log.delay})

    def _telemetry(self, uav: TwinUAV, message, received: float) -> None:
        stamp = message.time_boot_ms
        if uav.newest_stamp_ms is not None and stamp < uav.newest_stamp_ms - CLOCK_RESET_S * 1e3:
            self.events.log("fleet_clock_reset", uav=uav.index, stamp_ms=stamp,
                            newest_ms=uav.newest_stamp_ms)
            uav.track.reset()
            uav.pending_predictions.clear()
            uav.timesync.clear()
            uav.offset, uav.offset_source, uav.newest_stamp_ms = None, "none", None
        if uav.newest_stamp_ms is not None and stamp <= uav.newest_stamp_ms:
            self.events.log("out_of_order_sample", uav=uav.index, stamp_ms=stamp,
                            newest_ms=uav.newest_stamp_ms)
            return
        uav.newest_stamp_ms = stamp
        fleet_time = stamp * 1e-3
        if uav.offset_source != "timesync":  # zero latency assumed until TIMESYNC answers
            bound = fleet_time - received
            uav.offset = bound if uav.offset is None else max(uav.offset, bound)
            uav.offset_source = "receipt"
        sample_time = fleet_time - uav.offset
        values = [message.x, message.y, message.z, message.vx, message.vy, message.vz]
        if not all(math.isfinite(v) for v in values):
            self.events.log("malformed_packet", uav=uav.index, reason="non-finite telemetry")
            return
        pos = self.scale.ned_to_task(np.array(values[:3]))
        vel = self.scale.ned_vel_to_task(np.array(values[3:]))
        uav.down_m = message.z
        self._record_sample(uav, Sample(self.scale.to_task_time(sample_time), pos, vel))
        before = None if uav.track.time is None else (uav.track.time, uav.track.x[:2].copy())
        innovation = uav.track.update(self.scale.to_task_time(sample_time), pos, vel)
        if innovation is None:  # older than the state: the offset moved under it
            self.events.log("out_of_order_sample", uav=uav.index, stamp_ms=stamp,
                            newest_ms=uav.newest_stamp_ms)
            return
        uav.samples += 1
        uav.ever_heard = True
        uav.innovations.append(innovation)
        self._score_predictions(uav, before)
        if innovation > self.cfg.desync_innovation:
            uav.desync_run += 1
            if uav.desync_run >= self.cfg.desync_samples and not uav.desync:
                uav.desync = True
                self.events.log("desync", uav=uav.index, innovation=round(innovation, 4))
        else:
            uav.desync_run = 0
            if uav.desync:
                uav.desync = False
                self.events.log("resynced", uav=uav.index)

    def _score_predictions(self, uav: TwinUAV, before: tuple[float, np.ndarray] | None) -> None:
        """`model_error`: each prediction of the mirror for a time the filter has now passed,
        against the filter's estimate then (interpolated between its states before and after
        the new sample; not scored across a gap of over two task steps)."""
        t1, p1 = uav.track.time, uav.track.x[:2]
        while uav.pending_predictions and uav.pending_predictions[0][0] <= t1:
            t, predicted = uav.pending_predictions.popleft()
            if before is None or not before[0] <= t or t1 - before[0] > 2 * self.task.dt:
                continue
            t0, p0 = before  # t0 < t1: the filter took no sample as old as its state
            estimate = p0 + (p1 - p0) * (t - t0) / (t1 - t0)
            uav.model_errors.append(float(np.linalg.norm(estimate - predicted)))

    def _record_sample(self, uav: TwinUAV, sample: Sample) -> None:
        """Keep the sample; while the UAV is commanded and the digital model is not the task's
        (calibrated or configured), score both models' prediction of it from the previous one."""
        last = uav.samples_log[-1] if uav.samples_log else None
        sample.accel = accel_from_history(uav.samples_log[-2:] + [sample], self.task.dt)
        uav.samples_log.append(sample)
        self._log_record({"kind": "sample", "uav": uav.index, "t": sample.t,
                          "pos": sample.pos.tolist(), "vel": sample.vel.tolist()})
        log = uav.commands_log
        if last is None or last.t < log.first_effective \
                or not 0 < sample.t - last.t <= 4 * self.task.dt or uav.status != dyn.FLYING:
            return
        if self.model.is_task_model:  # the digital model is the task's: nothing to compare
            return
        for name, model in (("task_model", TASK_MODEL), ("digital_model", self.model)):
            predicted, _ = predict(last.pos, last.vel, last.t, sample.t, log, model, self.task.dt,
                                   last.accel)
            uav.prediction_errors[name].append(float(np.linalg.norm(predicted - sample.pos)))

    def _log_record(self, row: dict[str, Any]) -> None:
        if self._telemetry_file is not None:
            self._telemetry_file.write(json.dumps(row) + "\n")

    def _calibrate(self) -> None:
        """Fit the digital model (`calibration_model`) to the telemetry so far and use it."""
        try:
            result = calibrate({u.index: u.samples_log for u in self.uavs},
                               {u.index: u.commands_log for u in self.uavs}, self.task.dt,
                               self.cfg.calibration_horizon_steps,
                               model=self.cfg.calibration_model)
        except ValueError as error:
            self.events.log("calibration_failed", reason=str(error))
            return
        self.calibration = result
        self.model = fitted_model(result)
        self.mirror = self._make_mirror()
        self.events.log("calibrated", **{k: round(v, 6) if isinstance(v, float) else v
                                         for k, v in result.items()})

    def _track_seconds(self, uav: TwinUAV) -> float:
        """When `uav`'s newest sample was taken, on the twin's clock (the filter runs in task
        time, as its velocities are task units per task second)."""
        return self.scale.to_seconds(uav.track.time)

    # ------------------------------------------------------------------ control step
    def _mirror_state(self, now: float) -> tuple[TensorDict, list[float]]:
        """The mirror's state at `now`, and the task time each UAV's state is for (with
        `predict_with_model`, when a set-point sent now lands)."""
        start_pos = self.layout["agents", "pos"][0]
        speed = self.task.start_speed_fraction * self.task.v_max
        pos, vel, accel, times = [], [], [], []
        for uav in self.uavs:
            # dv/dt of the newest sample (the second-order model's; None: not known)
            newest = uav.samples_log[-1].accel if uav.samples_log else None
            w = np.zeros(2)
            t = self.scale.to_task_time(now)
            if uav.track.time is None:  # never heard: the layout's start state
                pos.append(start_pos[uav.index].double().numpy())
                vel.append(speed * np.array([math.cos(uav.heading), math.sin(uav.heading)]))
            elif uav.stale:  # the fleet holds it: last estimate, at rest
                pos.append(uav.track.x[:2].copy())
                vel.append(np.zeros(2))
            elif self.cfg.predict_with_model and uav.commands_log.times:
                t += uav.commands_log.delay
                p, v, w = predict_motion(uav.track.x[:2], uav.track.x[2:], uav.track.time, t,
                                         uav.commands_log, self.model, self.task.dt, newest)
                pos.append(p)
                vel.append(v)
            else:
                x, _ = uav.track.predict(t)
                pos.append(x[:2])
                vel.append(x[2:])
                w = w if newest is None else newest
            accel.append(w)
            times.append(t)
        td = self.layout.clone()
        td.set(("agents", "pos"), torch.as_tensor(np.stack(pos), dtype=torch.float32)[None])
        td.set(("agents", "vel"), torch.as_tensor(np.stack(vel), dtype=torch.float32)[None])
        if self.model.omega is not None:  # the mirror's second-order response starts from it
            td.set(("agents", "accel"),
                   torch.as_tensor(np.stack(accel), dtype=torch.float32)[None])
        td.set(("agents", "heading"), torch.tensor([[u.heading for u in self.uavs]]))
        td.set(("agents", "status"), torch.tensor([[u.status for u in self.uavs]]))
        return td, times

    def _with_history(self, obs: TensorDict) -> TensorDict:
        """`obs` with the neighbour window `[1, N, L, 5 K_obs]` the policy reads (what
        `envs.history.with_neighbour_history` gives a trained actor)."""
        return self.history.append(obs)

    @torch.no_grad()
    def control_step(self) -> dict[str, Any]:
        now = self.now()
        for uav in self.uavs:
            age = math.inf if uav.track.time is None else now - self._track_seconds(uav)
            stale = age > self.cfg.stale_after_s
            if uav.status != dyn.FLYING:  # done: never commanded again, its silence is no event
                uav.stale = stale
                uav.pending_predictions.clear()
                continue
            if stale and not uav.stale and uav.ever_heard:
                self.events.log("stale", uav=uav.index, age_s=round(age, 3))
            elif not stale and uav.stale:
                self.events.log("recovered" if uav.acquired else "acquired", uav=uav.index,
                                age_s=round(age, 3))
                uav.acquired = True
            uav.stale = stale
        state, state_times = self._mirror_state(now)
        obs = self.mirror.reset(state, set_state=True, set_motion=True)
        tick = {"t": round(now, 3),
                "age_s": [None if u.track.time is None else round(now - self._track_seconds(u), 3)
                          for u in self.uavs],
                "stale": [u.stale for u in self.uavs],
                "innovation": [u.track.last_innovation for u in self.uavs],
                "status": [u.status for u in self.uavs], "commanded": [],
                "pos": state.get(("agents", "pos"))[0].tolist(),
                "vel": state.get(("agents", "vel"))[0].tolist()}
        if self.cfg.mode == "onboard":
            self._relay(state, tick, now)
        if self.policy is None:
            return self._keep(tick)
        seen = self._with_history(obs.clone())
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            action = self.policy.module(seen).get(("agents", "action"))
        task = self.task
        heading = obs.get(("agents", "heading"))
        if task.action_mode == "heading":
            vel, new_heading = dyn.heading_mode_velocity(action, heading, task.v_min, task.v_max,
                                                         task.theta_max)
        else:
            vel, new_heading = dyn.force_mode_velocity(action, obs.get(("agents", "vel")),
                                                       heading, task.max_accel, task.v_min,
                                                       task.v_max, task.dt)
        tick["command"] = vel[0].tolist()
        predicted = self.mirror.step(obs.set(("agents", "action"), action))
        predicted_pos = predicted.get(("next", "agents", "pos"))[0].double().numpy()
        for uav in self.uavs:
            if uav.stale or uav.status != dyn.FLYING or uav.fleet_addr is None:
                continue
            vel_ned = self.scale.task_vel_to_ned(vel[0, uav.index].double().numpy())
            if uav.down_m is not None:
                vel_ned[2] = self.cfg.altitude_gain * (-self.scale.altitude_m - uav.down_m)
            self._send(uav, self.encoder.velocity_setpoint(int(now * 1e3) + 1, uav.system_id,
                                                           vel_ned))
            uav.heading = float(new_heading[0, uav.index])
            uav.commands_log.add(self.scale.to_task_time(now), vel[0, uav.index].double().numpy())
            self._log_record({"kind": "command", "uav": uav.index,
                              "t": uav.commands_log.times[-1],
                              "command": vel[0, uav.index].tolist()})
            uav.commands += 1
            uav.max_command_age_s = max(uav.max_command_age_s, now - self._track_seconds(uav))
            uav.pending_predictions.append((state_times[uav.index] + task.dt,
                                            predicted_pos[uav.index]))
            tick["commanded"].append(uav.index)
        if self.learner is not None:
            self._learn(seen, action, state, tick)
        return self._keep(tick)

    def _learn(self, seen: TensorDict, action: torch.Tensor, state: TensorDict,
               tick: dict[str, Any]) -> None:
        """Continual update: the transition of the last step's commanded UAVs that are fresh
        now goes to the learner; its updates; weights pushed to the policy in service."""
        if self._flown is not None:
            obs, last_action, last_state, commanded = self._flown
            fresh = torch.tensor([[not u.stale for u in self.uavs]])
            self.learner.add(obs, last_action, last_state, seen, state, commanded & fresh)
        commanded = torch.zeros(1, len(self.uavs), dtype=torch.bool)
        commanded[0, tick["commanded"]] = True
        self._flown = (seen.select("agents").clone(), action.clone(), state, commanded)
        with torch.enable_grad():  # control_step runs without
            pushed = self.learner.step()
        if pushed:
            self.events.log("policy_updated", updates=self.learner.updates,
                            transitions=len(self.learner.buffer), **self.learner.last_losses)

    def _relay(self, state: TensorDict, tick: dict[str, Any], now: float) -> None:
        """Onboard mode: send each flying UAV the twin's estimates of the others (`state`,
        predicted to `now`), stamped with `now` on that UAV's clock."""
        pos = state.get(("agents", "pos"))[0].double().numpy()
        vel = state.get(("agents", "vel"))[0].double().numpy()
        heard = [u for u in self.uavs if u.track.time is not None]  # never heard: nothing to tell
        for uav in heard:
            if not uav.stale and np.linalg.norm(vel[uav.index]) > 1e-3:
                uav.heading = math.atan2(vel[uav.index, 1], vel[uav.index, 0])
        tick["relayed"] = []
        for uav in self.uavs:
            if uav.status != dyn.FLYING or uav.fleet_addr is None or uav.offset is None:
                continue
            # the twin's present on the UAV's clock; kept increasing per UAV (a refined clock
            # offset may step back a few ms), so the UAV can tell a reordered datagram
            stamp = max(0, round((now + uav.offset) * 1e3), uav.relay_stamp_ms + 1)
            uav.relay_stamp_ms = stamp
            data = b"".join(
                self.relay_encoders[j.index].uav_heartbeat(j.status, j.stale)
                + self.relay_encoders[j.index].local_position(
                    stamp, self.scale.task_to_ned(pos[j.index]),
                    self.scale.task_vel_to_ned(vel[j.index]))
                for j in heard if j is not uav)
            if data:
                self._send(uav, data)
                uav.relays += 1
                tick["relayed"].append(uav.index)

    def _keep(self, tick: dict[str, Any]) -> dict[str, Any]:
        self.ticks.append(tick)
        if self._ticks_file is not None:
            self._ticks_file.write(json.dumps(tick, default=str) + "\n")
        return tick

    def _send(self, uav: TwinUAV, data: bytes) -> None:
        try:
            uav.sock.sendto(data, uav.fleet_addr)
        except OSError as error:
            self.events.log("socket_error", uav=uav.index, error=str(error))

    # ------------------------------------------------------------------ main loop
    def begin(self) -> None:
        self.events.log("started", ports=self.ports, mode=self.cfg.mode, policy=self.cfg.policy,
                        layout_seed=self.cfg.layout_seed)
        self.next_tick, self.next_heartbeat, self.next_timesync = self.step_s, 0.0, 0.0
        self.done_since = None

    def service(self) -> bool:
        """HEARTBEAT, TIMESYNC and the control step where due at `now()`. False once every UAV
        reported arrived or collided `done_linger_s` ago."""
        cfg, now = self.cfg, self.now()
        if now >= self.next_heartbeat:
            self.next_heartbeat += 1.0 / cfg.heartbeat_rate_hz
            for uav in self.uavs:
                if uav.fleet_addr is not None:
                    self._send(uav, self.encoder.twin_heartbeat())
        periodic = now >= self.next_timesync
        if periodic:
            self.next_timesync += 1.0 / cfg.timesync_rate_hz
        for uav in self.uavs:  # also at once when a UAV is first heard
            if uav.fleet_addr is not None and (periodic or not uav.timesync_requested):
                self._send(uav, self.encoder.timesync(0, int(self.now() * 1e9)))
                uav.timesync_requested = True
        if now >= self.next_tick:
            self.next_tick = max(self.next_tick + self.step_s, now)
            self.control_step()
            if cfg.engage_offboard and cfg.mode == "central":
                self._engage_offboard(now)
            if len(self.ticks) % SUMMARY_EVERY_TICKS == 0:
                self._write_summary()
            if len(self.ticks) == cfg.calibrate_after_steps:
                self._calibrate()
        if all(u.ever_heard and u.status != dyn.FLYING for u in self.uavs):
            self.done_since = now if self.done_since is None else self.done_since
            if now - self.done_since >= cfg.done_linger_s:
                return False
        return True

    def _engage_offboard(self, now: float) -> None:
        """Arm and switch to OFFBOARD each flying PX4 UAV that set-points stream to and that
        is in another mode (PX4 takes the switch only while set-points arrive)."""
        for uav in self.uavs:
            if (uav.px4 and not uav.offboard and uav.status == dyn.FLYING and uav.commands
                    and not uav.stale and now >= uav.next_engage):
                uav.next_engage = now + self.cfg.engage_retry_s
                self._send(uav, self.encoder.arm(uav.system_id))
                self._send(uav, self.encoder.set_mode_offboard(uav.system_id))
                self.events.log("engage_request", uav=uav.index, clock=round(now, 3))

    def run(self) -> dict[str, Any]:
        self.begin()
        while not self.stop_requested and self.now() < self.cfg.duration_s:
            self._receive(timeout=max(0.0, self.next_tick - self.now()))
            if not self.service():
                break
        return self.finish()

    def summary(self) -> dict[str, Any]:
        def stats(values):
            values = [v for v in values if math.isfinite(v)]
            return {"mean": float(np.mean(values)) if values else None,
                    "max": float(np.max(values)) if values else None, "count": len(values)}

        pooled = {k: stats([e for u in self.uavs for e in u.prediction_errors[k]])
                  for k in ("task_model", "digital_model")}
        return {"mode": self.cfg.mode, "policy": self.cfg.policy, "run_s": self.now(),
                "velocity_lag": self.model.alpha, "velocity_omega": self.model.omega,
                "velocity_zeta": self.model.zeta, "calibration": self.calibration,
                "continual": self.learner.summary() if self.learner is not None else None,
                "prediction_error": pooled,
                "ticks": len(self.ticks), "events": dict(self.events.counts),
                "uavs": [{"samples": u.samples, "commands": u.commands, "relays": u.relays,
                          "max_command_age_s": u.max_command_age_s,
                          "innovation": stats(u.innovations),
                          "model_error": stats(u.model_errors),
                          "prediction_error": {k: stats(v)
                                               for k, v in u.prediction_errors.items()},
                          "downlink_delay": u.commands_log.delay, "status": u.status,
                          "clock_offset_source": u.offset_source} for u in self.uavs]}

    def _write_summary(self) -> dict[str, Any]:
        summary = self.summary()
        if self.out is not None:
            write_json_atomic(self.out / "summary.json", {**summary, "config": asdict(self.cfg)},
                              indent=1, default=str)
        return summary

    def finish(self) -> dict[str, Any]:
        summary = self._write_summary()
        for file in (self._ticks_file, self._telemetry_file):
            if file is not None:
                file.close()
        self.events.log("finished", ticks=len(self.ticks), events=dict(self.events.counts))
        for uav in self.uavs:
            self.selector.unregister(uav.sock)
            uav.sock.close()
        self.selector.close()
        self.events.close()
        return summary


@reports_config_errors
def main(argv: list[str] | None = None) -> None:
    cfg = config_from_cli(TwinConfig, "flock-twin", __doc__.splitlines()[0], "twin.yaml", argv)
    torch.set_num_threads(1)
    summary = run_until_stopped(TwinServer(cfg), "twin_ports")
    print(json.dumps({"ticks": summary["ticks"], "events": summary["events"]}), flush=True)


if __name__ == "__main__":
    main()
