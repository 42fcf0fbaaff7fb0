"""The fleet: rotorpy multirotors behind real MAVLink sockets, driven by a scripted 'twin'."""

from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from flock_torchrl.twin.config import load_config
from flock_torchrl.twin.fleet import Fleet, FleetConfig
from flock_torchrl.twin.protocol import (IGNORE_VELOCITY, VELOCITY_ONLY, Encoder, TWIN_COMPONENT,
                                         decode_datagram)
from flock_torchrl.twin.scale import TwinConfigError
from flock_torchrl.twin.vehicle import VehicleConfig, step_response

pytestmark = pytest.mark.realtime

COMMAND_UNTIL_S = 1.0  # UAV 0 gets north 1 m/s set-points until then, UAV 1 never a valid one


def _twin_socket() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.setblocking(False)
    return sock


@pytest.fixture(scope="module")
def scripted_flight(tmp_path_factory):
    """A 2-UAV fleet flown for 3 s by a script; returns what the script saw and the fleet's
    summary and event counts."""
    out = tmp_path_factory.mktemp("fleet")
    socks = [_twin_socket(), _twin_socket()]
    cfg = FleetConfig(n_agents=2, n_obstacles=0, max_steps=60, base_port=0, linger_s=0.0,
                      twin_ports=[s.getsockname()[1] for s in socks], out_dir=str(out))
    fleet = Fleet(cfg)
    fleet_addrs = [("127.0.0.1", p) for p in fleet.ports]
    result: dict = {}
    runner = threading.Thread(target=lambda: result.update(summary=fleet.run()))
    runner.start()
    twin = Encoder(250, TWIN_COMPONENT)
    received = {0: [], 1: []}
    start = time.monotonic()
    stamp = 1000
    sent_bad = False
    while runner.is_alive() and time.monotonic() - start < 10:
        now = time.monotonic() - start
        stamp += 50
        if now < COMMAND_UNTIL_S:
            socks[0].sendto(twin.velocity_setpoint(stamp, 1, [1.0, 0.0, 0.0]), fleet_addrs[0])
        if not sent_bad and now > 0.2:
            sent_bad = True
            good = twin.velocity_setpoint(stamp, 2, [1.0, 0.0, 0.0])
            for bad in (b"\x00garbage", good[:20], twin.velocity_setpoint(stamp, 1, [1, 0, 0]),
                        twin.pack(mavlink.MAVLink_set_position_target_local_ned_message(
                            stamp, 2, 1, mavlink.MAV_FRAME_LOCAL_NED, VELOCITY_ONLY
                            | IGNORE_VELOCITY, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0))):
                socks[1].sendto(bad, fleet_addrs[1])
            socks[0].sendto(twin.velocity_setpoint(stamp - 500, 1, [-1.0, 0.0, 0.0]),
                            fleet_addrs[0])  # older than the newest: dropped
            socks[0].sendto(twin.timesync(0, 123456789), fleet_addrs[0])
        for i, sock in enumerate(socks):
            while True:
                try:
                    data, _ = sock.recvfrom(4096)
                except BlockingIOError:
                    break
                received[i].append((time.monotonic() - start, decode_datagram(data)))
        time.sleep(0.05)
    runner.join()
    for sock in socks:
        sock.close()
    return {"received": received, "summary": result["summary"], "fleet": fleet}


def _messages(flight, uav, kind):
    return [(t, m) for t, (msgs, _) in flight["received"][uav] for m in msgs
            if m.get_type() == kind]


def test_each_uav_is_its_own_mavlink_system_with_heartbeat_and_20hz_position(scripted_flight):
    for uav in (0, 1):
        positions = _messages(scripted_flight, uav, "LOCAL_POSITION_NED")
        heartbeats = _messages(scripted_flight, uav, "HEARTBEAT")
        assert {m.get_srcSystem() for _, m in positions + heartbeats} == {uav + 1}
        assert len(heartbeats) >= 2
        sim_s = scripted_flight["summary"]["sim_s"]
        assert abs(len(positions) - 20 * sim_s) <= 3
        stamps = [m.time_boot_ms for _, m in positions]
        gaps = np.diff(stamps)
        assert stamps == sorted(stamps) and (gaps >= 49).all()
        # a stamp runs 50 ms per step plus the pauses of a fleet that fell behind (under load)
        paused_ms = 1000 * scripted_flight["summary"]["paused_s"]
        assert (gaps - 50).clip(min=0).sum() <= paused_ms + len(gaps)
        if paused_ms == 0:
            assert np.allclose(gaps, 50, atol=1)


def test_uav_follows_velocity_setpoints(scripted_flight):
    positions = _messages(scripted_flight, 0, "LOCAL_POSITION_NED")
    during = [m for _, m in positions if 0.7 <= m.time_boot_ms / 1000 <= COMMAND_UNTIL_S]
    assert during
    for m in during:
        assert m.vx == pytest.approx(1.0, abs=0.15)
        assert abs(m.vy) < 0.15 and abs(m.vz) < 0.1


def test_uav_holds_position_when_setpoints_stop(scripted_flight):
    events = scripted_flight["summary"]["events"]
    assert events["failsafe_hold"] == 2  # UAV 0 after its commands stop, UAV 1 from the start
    for uav in (0, 1):
        last = [m for _, m in _messages(scripted_flight, uav, "LOCAL_POSITION_NED")][-6:]
        speeds = [np.hypot(m.vx, m.vy) for m in last]
        drift = np.hypot(last[-1].x - last[0].x, last[-1].y - last[0].y)
        assert max(speeds) < 0.25 and drift < 0.1


def test_malformed_truncated_foreign_and_stale_setpoints_are_logged_and_ignored(scripted_flight):
    events = scripted_flight["summary"]["events"]
    assert events["malformed_packet"] >= 2  # garbage, truncated
    assert events["rejected_setpoint"] == 2  # wrong target system, position-only type mask
    assert events["out_of_order_setpoint"] == 1
    # UAV 1 never flew a rejected set-point: it only braked from its start velocity
    positions = [m for _, m in _messages(scripted_flight, 1, "LOCAL_POSITION_NED")]
    assert max(m.vx for m in positions[10:]) < 0.5


def test_timesync_request_gets_the_fleet_clock(scripted_flight):
    replies = [m for _, m in _messages(scripted_flight, 0, "TIMESYNC")]
    assert len(replies) == 1 and replies[0].ts1 == 123456789 and 0 < replies[0].tc1 < 3e9


def test_fleet_records_its_true_state_as_a_trajectory(scripted_flight):
    traj = scripted_flight["fleet"].trajectory()
    assert traj.batch_size == (1, 61)
    assert traj["agents", "pos"].shape == (1, 61, 2, 2)
    metrics = scripted_flight["summary"]["metrics"]
    assert metrics["F1_arrival_rate"]["mean"] == 0.0  # 3 s is far too short to arrive
    assert metrics["F4_stray_rate"]["mean"] == 1.0


def test_rotorpy_tracks_a_velocity_step_at_the_default_rate():
    response = step_response(VehicleConfig(), speed_mps=1.5, duration_s=2.0)
    assert response["t63_s"] < 0.3
    assert response["overshoot_pct"] < 30
    assert abs(response["steady_state_ratio"] - 1) < 0.05
    assert abs(response["altitude_change_m"]) < 0.03


@pytest.mark.parametrize("override, message", [
    ("telemetry_rate_hz=0", "telemetry_rate_hz=0"),
    ("n_agents=0", "n_agents=0"),
    ("vehicle.physics_rate_hz=20", "physics_rate_hz=20"),
    ("scale.metres_per_unit=-1", "metres_per_unit=-1"),
    ("silent_uavs=[7]", "silent_uavs=[7]"),
    ("not_a_key=1", "not_a_key"),
    ("noise_seed=abc", "noise_seed='abc' must be an integer"),
    ("vehicle.physics_rate_hz=fast", "vehicle.physics_rate_hz='fast' must be"),
    ("twin_host=bad..host", "twin_host='bad..host' does not resolve"),  # UDP would drop silently
    ("host=bad..host", "fleet.host='bad..host' does not resolve"),
    (f"out_dir={__file__}/run", "out_dir=.*test_twin_fleet.py' is a file, not a folder"),
    (f"out_dir={__file__}", "out_dir=.* is a file, not a folder"),
])
def test_bad_fleet_settings_are_rejected_by_name(override, message):
    with pytest.raises(TwinConfigError, match=message.replace("[", r"\[").replace("]", r"\]")):
        load_config(FleetConfig, None, [override])


def test_offline_flight_on_vehicles_records_the_task_state():
    from flock_torchrl.policies import make_policy
    from flock_torchrl.rollout import layouts_td
    from flock_torchrl.task import TaskConfig
    from flock_torchrl.twin.offline import fly_on_vehicles
    from flock_torchrl.twin.scale import TwinScale

    task = TaskConfig().replace(n_agents=2, n_obstacles=1, max_steps=8)
    traj = fly_on_vehicles(make_policy("greedy", task), task, layouts_td(task, 1, 0),
                           TwinScale(), VehicleConfig())
    assert traj.batch_size == (1, 9)
    moved = traj["agents", "pos"][0, -1] - traj["agents", "pos"][0, 0]
    to_target = traj["target_pos"][0, 0] - traj["agents", "pos"][0, 0]
    assert ((moved * to_target).sum(-1) > 0).all()  # both flew towards the target
