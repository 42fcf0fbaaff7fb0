"""The twin server: estimator, mirror and central control, driven by scripted UAV sockets."""

from __future__ import annotations

import math
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from flock_torchrl import dynamics as dyn
from flock_torchrl.envs import FlockingEnv
from flock_torchrl.rollout import layouts_td
from flock_torchrl.twin.config import load_config
from flock_torchrl.twin.estimator import EstimatorConfig, KalmanTrack
from flock_torchrl.twin.protocol import UAV_COMPONENT, Encoder, decode_datagram
from flock_torchrl.twin.scale import TwinConfigError, TwinScale
from flock_torchrl.twin.server import TwinConfig, TwinServer

pytestmark = pytest.mark.realtime

PAUSE = (0.8, 1.6)  # UAV 1 sends no telemetry in this window (seconds of the script)


def test_mirror_reset_takes_a_mid_flight_state():
    env = FlockingEnv(num_envs=1, n_agents=3, n_obstacles=1, seed=0)
    td = layouts_td(env.task, 1, 0)
    td.set(("agents", "vel"), torch.tensor([[[0.1, 0.0], [0.0, 0.2], [0.0, 0.0]]]))
    td.set(("agents", "heading"), torch.tensor([[0.0, 1.5, -1.0]]))
    td.set(("agents", "status"), torch.tensor([[dyn.FLYING, dyn.FLYING, dyn.ARRIVED]]))
    env._allow_done_after_reset = True
    out = env.reset(td.clone(), set_state=True, set_motion=True)
    assert torch.equal(out["agents", "vel"], td["agents", "vel"])
    assert torch.equal(out["agents", "heading"], td["agents", "heading"])
    assert out["agents", "status"].tolist() == [[0, 0, 1]]
    fresh = env.reset(td.clone(), set_state=True)  # without set_motion: the start state
    assert fresh["agents", "status"].tolist() == [[0, 0, 0]]
    assert torch.allclose(fresh["agents", "vel"].norm(dim=-1), torch.full((1, 3), 0.15))


def test_kalman_track_predicts_across_a_gap_and_rejects_old_samples():
    track = KalmanTrack(EstimatorConfig())
    vel = np.array([0.3, -0.1])
    for k in range(10):
        t = 0.05 * k
        assert track.update(t, np.array([0.1, 0.2]) + vel * t, vel) == pytest.approx(0, abs=1e-6)
    x, p = track.predict(0.45 + 0.5)  # half a second without samples
    assert np.allclose(x[:2], np.array([0.1, 0.2]) + vel * 0.95, atol=1e-6)
    assert p[0, 0] > track.p[0, 0]  # uncertainty grows over the gap
    assert track.update(0.3, np.zeros(2), np.zeros(2)) is None


@pytest.fixture(scope="module")
def scripted_fleet():
    """A 2-UAV twin (central, apf_spread) fed by scripted UAV sockets for 2.4 s."""
    cfg = TwinConfig(n_agents=2, n_obstacles=1, base_port=0, duration_s=2.4, stale_after_s=0.3)
    server = TwinServer(cfg)
    runner = threading.Thread(target=server.run)
    layout = layouts_td(server.task, 1, cfg.layout_seed)
    scale = TwinScale()
    start = layout["agents", "pos"][0].double().numpy()
    towards = layout["target_pos"][0].double().numpy() - start.mean(0)
    vel = 0.15 * towards / np.linalg.norm(towards)
    socks, encoders = [], []
    for i in range(2):
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", 0))
        sock.setblocking(False)
        socks.append(sock)
        encoders.append(Encoder(i + 1, UAV_COMPONENT))
    twin_addrs = [("127.0.0.1", p) for p in server.ports]
    commands = {0: [], 1: []}
    runner.start()
    t0 = time.monotonic()
    sent_faults = False
    while runner.is_alive():
        now = time.monotonic() - t0
        for i in range(2):
            if i == 1 and PAUSE[0] <= now < PAUSE[1]:
                continue
            pos = scale.task_to_ned(start[i] + vel * now)
            packet = encoders[i].local_position(int(now * 1000), pos, scale.task_vel_to_ned(vel))
            if now < 0.1 or int(now * 20) % 20 == 0:
                packet += encoders[i].uav_heartbeat(dyn.FLYING, False)
            socks[i].sendto(packet, twin_addrs[i])
        if not sent_faults and now > 0.4:
            sent_faults = True
            socks[0].sendto(b"\xfd\x09garbage", twin_addrs[0])
            socks[0].sendto(encoders[0].local_position(10, [1, 2, 3], [0, 0, 0])[:15], twin_addrs[0])
            socks[0].sendto(encoders[0].local_position(int(now * 1000) - 200, [0, 0, 0],
                                                       [0, 0, 0]), twin_addrs[0])
            socks[0].sendto(Encoder(77, 1).uav_heartbeat(dyn.FLYING, False), twin_addrs[0])
        for i, sock in enumerate(socks):
            while True:
                try:
                    data, _ = sock.recvfrom(4096)
                except BlockingIOError:
                    break
                messages, _ = decode_datagram(data)
                commands[i] += [(now, m) for m in messages
                                if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
        time.sleep(0.05)
    runner.join()
    for sock in socks:
        sock.close()
    return {"server": server, "commands": commands, "summary": server.summary()}


def test_every_fresh_uav_gets_a_velocity_setpoint_each_step(scripted_fleet):
    commands = scripted_fleet["commands"][0]
    assert len(commands) >= 30  # 20 per second over ~2 s of fresh telemetry
    for _, m in commands:
        assert m.target_system == 1
        speed = math.hypot(m.vx, m.vy)
        assert speed <= 0.3 * TwinScale().speed_per_unit + 1e-6


def test_a_uav_that_stops_reporting_goes_stale_gets_no_setpoint_and_recovers(scripted_fleet):
    events = scripted_fleet["summary"]["events"]
    assert events["stale"] == 1 and events["recovered"] == 1
    times = np.array([t for t, _ in scripted_fleet["commands"][1]])
    stale_from = PAUSE[0] + 0.3 + 0.1  # stale limit plus a control step and some slack
    assert not ((times > stale_from) & (times < PAUSE[1])).any()
    assert (times > PAUSE[1]).any()
    for tick in scripted_fleet["server"].ticks:
        assert not any(tick["stale"][i] for i in tick["commanded"])
    for uav in scripted_fleet["summary"]["uavs"]:
        assert uav["max_command_age_s"] <= 0.3


def test_bad_packets_are_logged_and_ignored(scripted_fleet):
    events = scripted_fleet["summary"]["events"]
    assert events["malformed_packet"] >= 2
    assert events["out_of_order_sample"] >= 1
    assert events["foreign_system"] == 1
    innovation = scripted_fleet["summary"]["uavs"][0]["innovation"]
    assert innovation["max"] < 0.01  # the stale zero-position sample never reached the filter


def test_estimate_follows_the_reported_motion(scripted_fleet):
    server = scripted_fleet["server"]
    assert server.uavs[0].track.time is not None
    assert np.linalg.norm(server.uavs[0].track.x[2:]) == pytest.approx(0.15, abs=0.01)


@pytest.mark.parametrize("override, message", [
    ("mode=swarm", "mode='swarm'"),
    ("stale_after_s=0", "stale_after_s=0"),
    ("system_id=1", "system_id=1"),
    ("estimator.accel_std=-1", "accel_std=-1"),
    ("ports=[1, 2]", r"ports=\[1, 2\]"),
    ("layout_seed=abc", "layout_seed='abc' must be an integer"),
    ("host=bad..host", "twin.host='bad..host' does not resolve"),
    (f"ready_file={Path(__file__).parent}", "ready_file=.* is a folder, not a file"),
    (f"out_dir={__file__}/run", "out_dir=.* is a file, not a folder"),
])
def test_bad_twin_settings_are_rejected_by_name(override, message):
    with pytest.raises(TwinConfigError, match=message):
        load_config(TwinConfig, None, [override])


def test_a_trained_bcddpg_actor_commands_every_uav_with_its_neighbour_window():
    # stale_after_s past the three steps' wall time, however slow a cold first actor call is:
    # the samples below are given once, at the start
    server = TwinServer(TwinConfig(base_port=0, stale_after_s=5.0,
                                   policy="results/train_seed0/bcddpg_seed0_best.pt"))
    try:
        assert server.policy.history_length == 4
        start = server.layout["agents", "pos"][0].double().numpy()
        sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sink.bind(("127.0.0.1", 0))
        now = server.now()
        for uav in server.uavs:
            uav.track.update(now, start[uav.index], np.array([0.15, 0.0]))
            uav.fleet_addr = sink.getsockname()
        steps = [server.control_step() for _ in range(3)]
        assert all(step["commanded"] == list(range(6)) for step in steps)
        window = server.history.window
        assert server.history.steps == 3 and window.shape == (1, 6, 4, 25)
        flags = window[..., 4::5]  # before the first step empty, then all five neighbours
        assert torch.equal(flags[..., 0, :], torch.zeros(1, 6, 5))
        assert torch.equal(flags[..., 1:, :], torch.ones(1, 6, 3, 5))
        sink.settimeout(1.0)
        messages, errors = decode_datagram(sink.recvfrom(4096)[0])
        assert not errors and messages[0].get_type() == "SET_POSITION_TARGET_LOCAL_NED"
        sink.close()
    finally:
        server.finish()


def test_the_shipped_configs_load():
    from pathlib import Path

    from flock_torchrl.twin.fleet import FleetConfig
    from flock_torchrl.twin.links import LinksConfig

    conf = Path(__file__).resolve().parents[1] / "conf" / "twin"
    assert load_config(FleetConfig, conf / "fleet.yaml").telemetry_rate_hz == 20.0
    assert load_config(TwinConfig, conf / "twin.yaml").policy == "apf_spread"
    assert load_config(LinksConfig, conf / "links.yaml").uplink.latency_s == 0.0
    from flock_torchrl.twin.report import ReportConfig

    report = load_config(ReportConfig, conf / "report.yaml")
    assert (report.layouts, report.digital_model_layouts, len(report.variants)) == (4, 200, 6)


def test_calibration_recovers_a_known_velocity_lag():
    from flock_torchrl.twin.calibration import CommandLog, Sample, calibrate

    rng = np.random.default_rng(0)
    alpha, dt = 0.3, 0.05
    samples, logs = {}, {}
    for uav in range(2):
        pos, vel, log, record = np.zeros(2), np.zeros(2), CommandLog(), []
        for k in range(100):
            command = rng.uniform(-0.3, 0.3, 2)
            record.append(Sample(k * dt, pos.copy(), vel.copy()))
            log.add(k * dt, command)
            vel = vel + alpha * (command - vel)
            pos = pos + vel * dt
        samples[uav], logs[uav] = record, log
    # a UAV whose set-points end at step 60 (arrived): it brakes to a hold the model does not
    # describe, and those samples are left out of the fit
    pos, vel, log, record = np.zeros(2), np.zeros(2), CommandLog(), []
    for k in range(100):
        record.append(Sample(k * dt, pos.copy(), vel.copy()))
        if k < 60:
            command = rng.uniform(-0.3, 0.3, 2)
            log.add(k * dt, command)
            vel = vel + alpha * (command - vel)
        else:
            vel = 0.5 * vel
        pos = pos + vel * dt
    samples[2], logs[2] = record, log
    assert logs[2].commanded_until(dt) == pytest.approx(60 * dt)
    result = calibrate(samples, logs, dt, horizon_steps=4)
    assert result["alpha"] == pytest.approx(alpha, abs=1e-3)
    for horizon in ("one_step", "4_steps"):
        assert result[horizon]["calibrated"] < 1e-4 * result[horizon]["task_model"]
    with pytest.raises(ValueError, match="calibration needs"):
        calibrate({0: samples[0][:5]}, {0: logs[0]}, dt)


def second_order_telemetry(omega: float, zeta: float, dt: float, fine: int = 400):
    """Telemetry of three UAVs under an underdamped response (2 samples per step, a random
    set-point each step; UAV 2 no longer commanded after step 60, braked to rest)."""
    from flock_torchrl.twin.calibration import CommandLog, Sample

    rng = np.random.default_rng(0)
    samples, logs = {}, {}
    for uav in range(3):
        pos, vel, accel, log, record = np.zeros(2), np.zeros(2), np.zeros(2), CommandLog(), []
        for k in range(120):
            commanded = uav < 2 or k < 60
            if commanded:
                log.add(k * dt, rng.uniform(-0.3, 0.3, 2))
            for j in range(fine):  # semi-implicit Euler, fine enough to stand for the vehicle
                if j % (fine // 2) == 0:
                    record.append(Sample(k * dt + j * dt / fine, pos.copy(), vel.copy()))
                target = log.commands[-1] if commanded else np.zeros(2)
                accel = accel + dt / fine * (omega ** 2 * (target - vel)
                                             - 2 * zeta * omega * accel)
                vel = vel + dt / fine * accel
                pos = pos + dt / fine * vel
        samples[uav], logs[uav] = record, log
    return samples, logs


def test_second_order_calibration_recovers_a_known_response():
    """The fit finds omega and zeta within 5 % (w from a three-point difference of samples a
    half step apart limits it), predicts 10x better than the task's model at 1-8 steps on the
    held-out half, and leaves the uncommanded UAV's braking out."""
    from flock_torchrl.twin.calibration import (calibrate, fitted_model, second_order_pairs,
                                                set_accelerations)

    omega, zeta, dt = 15.0, 0.4, 0.05
    samples, logs = second_order_telemetry(omega, zeta, dt)
    result = calibrate(samples, logs, dt, model="second_order")
    assert (result["omega"], result["zeta"]) == pytest.approx((omega, zeta), rel=0.05)
    assert fitted_model(result).task_keys() == {"velocity_lag": 1.0,
                                                "velocity_omega": result["omega"],
                                                "velocity_zeta": result["zeta"]}
    for horizon in ("one_step", "2_steps", "4_steps", "8_steps"):
        assert result[horizon]["calibrated"] < 0.1 * result[horizon]["task_model"]
    lag = calibrate(samples, logs, dt, horizon_steps=4)
    assert lag["model"] == "lag"
    assert result["4_steps"]["calibrated"] < 0.3 * lag["4_steps"]["calibrated"]
    set_accelerations(samples, dt)
    assert samples[0][0].accel is None and samples[0][1].accel is None
    assert samples[0][2].accel is not None
    one, eight = (second_order_pairs(samples, logs, dt, h) for h in (1, 8))
    assert all(a.t < 60 * dt for a, _, log in one if log is logs[2])
    assert all(b.t <= 61 * dt + 1e-9 for _, b, log in eight if log is logs[2])
    with pytest.raises(ValueError, match="'third_order' must be one of"):
        calibrate(samples, logs, dt, model="third_order")


def test_second_order_prediction_flies_as_flocking_env():
    """`predict` with the second-order model carries a UAV through set-points held over whole
    task steps as FlockingEnv's second-order response does, from the same velocity and dv/dt."""
    from flock_torchrl.twin.calibration import CommandLog, VelocityModel, predict_motion

    model = VelocityModel(omega=15.9, zeta=0.41)
    env = FlockingEnv(num_envs=1, n_agents=2, n_obstacles=0, seed=0)
    env = FlockingEnv(num_envs=1, task=env.task.replace(**model.task_keys()), seed=0)
    task = env.task
    td = env.reset()
    pos0, vel0 = env.pos[0, 0].double().numpy(), env.vel[0, 0].double().numpy()
    log = CommandLog()
    for k in range(5):
        action = torch.tensor([[[0.4 - 0.2 * k, 0.3 * (-1) ** k]] * 2])
        command = dyn.heading_mode_velocity(action, env.heading, task.v_min, task.v_max,
                                            task.theta_max)[0][0, 0]
        log.add(k * task.dt, command.double().numpy())
        td = env.step(td.set(("agents", "action"), action))["next"]
    pos, vel, accel = predict_motion(pos0, vel0, 0.0, 5 * task.dt, log, model, task.dt)
    assert pos == pytest.approx(env.pos[0, 0].double().numpy(), abs=1e-5)
    assert vel == pytest.approx(env.vel[0, 0].double().numpy(), abs=1e-5)
    assert accel == pytest.approx(env.accel[0, 0].double().numpy(), abs=1e-3)
    assert np.abs(accel).max() > 0.1  # the response is still moving
    with pytest.raises(ValueError, match="velocity_lag=0.5 must be 1 with velocity_omega = 15.9"):
        VelocityModel(alpha=0.5, omega=15.9)
