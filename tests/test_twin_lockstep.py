"""The fleet and twin on one simulated clock (lockstep.py), online calibration of the digital
model, model-based prediction across latency, and the sim-to-real report (report.py)."""

import json

import numpy as np
import pytest
import torch

from flock_torchrl.metrics import evaluate_metrics
from flock_torchrl.twin.links import LinkConfig
from flock_torchrl.twin.lockstep import LockstepFlight, fly
from flock_torchrl.twin.report import ReportConfig, Variant, run
from flock_torchrl.twin.scale import TwinConfigError

SHORT = {"n_agents": 3, "max_steps": 40, "layout_seed": 2}


def test_a_lockstep_flight_is_reproducible_and_scored_on_the_fleets_own_state():
    first = fly(LockstepFlight(**SHORT))
    second = fly(LockstepFlight(**SHORT))
    assert torch.equal(first["trajectory"]["agents", "pos"], second["trajectory"]["agents", "pos"])
    traj = first["trajectory"]
    assert traj.shape == (1, 41)
    # the fleet's metrics are those of its own recorded true states
    task = first["twin_server"].task
    assert first["fleet"]["metrics"] == evaluate_metrics(traj, task)
    # every control step commanded every flying UAV from fresh state
    ticks = first["twin_server"].ticks
    assert len(ticks) >= 39
    assert all(not any(t["stale"][i] for i in t["commanded"]) for t in ticks)
    assert sum(len(t["commanded"]) for t in ticks) > 3 * 30
    moved = (traj["agents", "pos"][0, -1] - traj["agents", "pos"][0, 0]).norm(dim=-1)
    assert (moved > 0.3).all()  # 40 steps of apf_spread towards the target


def test_latency_and_loss_reach_the_twin_as_configured():
    link = LinkConfig(latency_s=0.1, loss=0.2)
    result = fly(LockstepFlight(**{**SHORT, "max_steps": 120}, uplink=link, downlink=link,
                                link_seed=3))
    twin = result["twin_server"]
    for uav in twin.uavs:  # TIMESYNC (1 Hz) over a symmetric 100 ms link: half the round trip
        assert uav.commands_log.delay == pytest.approx(0.1, abs=0.011)
    links = result["links"]
    sent = sum(v["received"] for v in links.values())
    lost = sum(v["dropped"]["loss"] for v in links.values())
    assert 0.15 < lost / sent < 0.25
    assert all(v["delay_min_s"] >= 0.1 - 1e-9 for v in links.values() if v["delivered"])
    # samples reach the twin at least 100 ms old: the newest age behind a command shows it
    assert all(u["max_command_age_s"] >= 0.1 for u in result["twin"]["uavs"])


def test_online_calibration_at_least_halves_the_prediction_error(tmp_path, capsys):
    flights = {model: fly(LockstepFlight(n_agents=6, max_steps=100, layout_seed=2,
                                         twin={"calibrate_after_steps": 40,
                                               "calibration_model": model,
                                               "out_dir": str(tmp_path / model)}))["twin"]
               for model in ("lag", "second_order")}
    twin = flights["lag"]
    assert twin["events"].get("calibrated") == 1
    assert 0.01 < twin["velocity_lag"] < 0.5
    assert twin["calibration"]["one_step"]["ratio"] < 0.5  # held out within the first 40 steps
    # every sample after the fit, predicted from the previous one by both models
    pooled = twin["prediction_error"]
    assert pooled["digital_model"]["count"] > 6 * 40
    assert pooled["digital_model"]["mean"] < 0.5 * pooled["task_model"]["mean"]
    # the second-order response: the vehicle's underdamped one (about 8 per second, zeta 0.4
    # measured), fitted 1-8 steps ahead, predicts the samples after the fit 4x better than the lag
    twin = flights["second_order"]
    assert twin["events"].get("calibrated") == 1
    assert twin["velocity_lag"] == 1.0
    assert 5.0 < twin["velocity_omega"] < 12.0 and 0.2 < twin["velocity_zeta"] < 0.7
    assert twin["calibration"]["one_step"]["ratio"] < 0.05
    assert twin["calibration"]["8_steps"]["ratio"] < 0.5
    second = twin["prediction_error"]
    assert second["digital_model"]["count"] == pooled["digital_model"]["count"]
    assert second["digital_model"]["mean"] < 0.25 * pooled["digital_model"]["mean"]
    # the flight's record refitted offline, on all its samples
    from flock_torchrl.twin.calibration import main

    capsys.readouterr()
    main([str(tmp_path / "second_order" / "telemetry.jsonl"), "--model", "second_order"])
    offline = json.loads(capsys.readouterr().out)
    assert offline["model"] == "second_order" and 5.0 < offline["omega"] < 12.0
    assert offline["one_step"]["pairs"] > second["digital_model"]["count"] / 2


def test_model_prediction_puts_the_mirror_where_the_uav_is_when_the_set_point_arrives():
    """Across 100 ms each way, the filter's estimate now lags the UAV that the next set-point
    will reach; the digital model with the set-points in flight predicts it."""
    link = LinkConfig(latency_s=0.1)
    errors, model_errors = {}, {}
    for name, twin in (("filter", {"velocity_lag": 0.09}),
                       ("model", {"velocity_lag": 0.09, "predict_with_model": True}),
                       # the online fit of this vehicle at this scale (above)
                       ("second_order", {"velocity_omega": 7.44, "velocity_zeta": 0.44,
                                         "predict_with_model": True})):
        result = fly(LockstepFlight(**SHORT, uplink=link, downlink=link, twin=twin))
        true = result["trajectory"]["agents", "pos"][0]  # [T + 1, N, 2], one row per task step
        gaps = []
        for k, tick in enumerate(result["twin_server"].ticks[5:35], start=6):
            arrival = min(k + 2, true.shape[0] - 1)  # the set-point of tick k lands 2 steps on
            for i in tick["commanded"]:
                gaps.append(float(np.linalg.norm(np.array(tick["pos"][i]) - true[arrival, i].numpy())))
        errors[name] = float(np.mean(gaps))
        scored = [u["model_error"] for u in result["twin"]["uavs"]]
        assert all(m["count"] > 30 for m in scored)
        model_errors[name] = float(np.mean([m["mean"] for m in scored]))
    assert errors["model"] < 0.5 * errors["filter"], errors
    assert errors["second_order"] < 0.5 * errors["model"], errors
    # model_error scores each prediction against the estimate of the time it is for, once the
    # telemetry of then arrives: the second-order mirror, predicting across both delays and a
    # step, beats the filter's extrapolation across one delay and a step
    assert model_errors["second_order"] < 0.75 * model_errors["filter"], model_errors


def test_the_report_compares_digital_model_and_fleet(tmp_path):
    cfg = ReportConfig(variants=[Variant(name="apf", policy="apf_spread"),
                                 Variant(name="apf_twin", policy="apf_spread",
                                         twin={"velocity_lag": "calibrated",
                                               "predict_with_model": True},
                                         conditions=[[0.0, 0.0], [0.1, 0.0]])],
                       latencies_s=[0.0, 0.1], losses=[0.0, 0.5], layouts=2, n_agents=3,
                       calibration_layouts=1, calibration_seed=2, max_steps=60,
                       digital_model_layouts=5,
                       workers=2)  # cells flown in two processes, reported in grid order
    report = run(cfg, tmp_path)
    saved = json.loads((tmp_path / "report.json").read_text(),
                       parse_constant=lambda token: pytest.fail(f"report.json holds {token}"))
    assert saved["velocity_lag"] == report["velocity_lag"] == report["calibration"]["alpha"]
    assert report["calibration"]["one_step"]["ratio"] < 0.5
    plain, twin = report["variants"]["apf"], report["variants"]["apf_twin"]
    for entry in (plain, twin):
        assert entry["digital_model"]["task_model"]["velocity_lag"] == 1.0
        assert entry["digital_model"]["calibrated"]["velocity_lag"] == report["velocity_lag"]
        delayed = entry["digital_model"]["calibrated_with_link_delay"]
        # the round trip of 0 and 2 x 100 ms in task steps of 50 ms
        assert [delayed[k]["command_delay_steps"] for k in ("0.0", "0.1")] == [0, 4]
        assert delayed["0.0"]["metrics"] == entry["digital_model"]["calibrated"]["metrics"]
        for model in ("task_model", "calibrated"):  # more layouts, the fleet's first
            narrow, wide = entry["digital_model"][model], entry["digital_model_wide"][model]
            assert wide["velocity_lag"] == narrow["velocity_lag"] and wide["layouts"] == 5
            assert wide["per_layout_F1"][:2] == narrow["per_layout_F1"]
            assert len(wide["per_layout_F1"]) == 5
    assert [(f["latency_s"], f["loss"]) for f in plain["fleet"]] == [
        (0.0, 0.0), (0.0, 0.5), (0.1, 0.0), (0.1, 0.5)]  # the grid
    assert [(f["latency_s"], f["loss"]) for f in twin["fleet"]] == [(0.0, 0.0), (0.1, 0.0)]
    for entry in (plain, twin):
        for flights in entry["fleet"]:
            assert flights["metrics"]["F1_arrival_rate"]["mean"] == pytest.approx(
                np.mean(flights["per_layout_F1"]), abs=1e-6)
    assert plain["fleet"][0]["prediction_error"]["samples"] == 0  # the task's model: no score
    assert twin["fleet"][1]["prediction_error"]["ratio"] < 0.5
    assert (tmp_path / "sim_to_real_F1.png").stat().st_size > 10_000
    assert "| 100 ms | 0% |" in (tmp_path / "report.md").read_text()
    assert "| delay (steps) |" in (tmp_path / "report.md").read_text()
    assert "- digital model, calibrated model, on 5 layouts (the fleet's first): F1 " in (
        tmp_path / "report.md").read_text()


def test_the_report_calibrates_and_flies_the_second_order_model(tmp_path):
    cfg = ReportConfig(variants=[Variant(name="apf_twin", policy="apf_spread",
                                         twin={"velocity_lag": "calibrated",
                                               "predict_with_model": True},
                                         conditions=[[0.1, 0.0]])],
                       calibration_model="second_order", velocity_lag=None, layouts=1,
                       n_agents=3, calibration_layouts=1, calibration_seed=2, max_steps=60)
    report = run(cfg, tmp_path)
    fit = report["calibration"]
    assert fit["model"] == "second_order" and 5.0 < fit["omega"] < 12.0
    assert (report["velocity_lag"], report["velocity_omega"], report["velocity_zeta"]) == (
        1.0, fit["omega"], fit["zeta"])
    calibrated = report["variants"]["apf_twin"]["digital_model"]["calibrated"]
    assert calibrated["velocity_omega"] == fit["omega"]
    assert calibrated["metrics"] != report["variants"]["apf_twin"]["digital_model"][
        "task_model"]["metrics"]
    # the twin flew the fitted model: its per-sample prediction beats the task model's 10x
    assert report["variants"]["apf_twin"]["fleet"][0]["prediction_error"]["ratio"] < 0.1
    assert f"Digital model: second-order, omega {fit['omega']:.4g}" in (
        tmp_path / "report.md").read_text()


@pytest.mark.parametrize("values, named", [
    ({"losses": [1.5]}, "report.losses"), ({"layouts": 0}, "report.layouts"),
    ({"velocity_lag": 0.0}, "report.velocity_lag"), ({"variants": []}, "report.variants"),
    ({"workers": 0}, "report.workers"),
    ({"digital_model_layouts": 0}, "report.digital_model_layouts=0 must be an int >= 1"),
    ({"fleet": {"wings": 2}}, "wings"),
    ({"fleet": {"max_steps": 60}}, "fleet.max_steps=60: max_steps is set once"),
    ({"variants": [{"name": "x", "twin": {"n_agents": 3}}]}, "twin.n_agents=3"),
    ({"variants": [{"name": "x", "conditions": [[0.1]]}]}, "conditions"),
    ({"variants": [{"name": "x"}, {"name": "x"}]}, "must differ"),
    ({"variants": [{"name": "x", "policy": "nosuch"}]}, "variants.x..policy='nosuch' is neither"),
    ({"calibration_layouts": 0}, "report.calibration_layouts=0 must be >= 1"),
    ({"calibration_model": "cubic"}, "report.calibration_model='cubic' must be one of"),
    ({"calibration_model": "second_order", "velocity_lag": 0.2},
     "report.velocity_lag=0.2 must be null with calibration_model='second_order'"),
    ({"variants": [{"name": "x", "twin": {"stale_after_s": "calibrated"}}]},
     r"\['stale_after_s'\] cannot be 'calibrated'"),
])
def test_bad_report_settings_are_named(values, named):
    with pytest.raises(TwinConfigError, match=named):
        ReportConfig(**values)


def test_bad_twin_calibration_settings_are_named():
    with pytest.raises(TwinConfigError, match="twin.velocity_lag"):
        fly(LockstepFlight(**SHORT, twin={"velocity_lag": 1.5}))
    with pytest.raises(TwinConfigError, match="calibrate_after_steps"):
        fly(LockstepFlight(**SHORT, twin={"calibrate_after_steps": -1}))
    for twin, named in (({"velocity_omega": -1.0}, "twin.velocity_omega=-1.0 must be null or"),
                        ({"velocity_zeta": float("nan")}, "twin.velocity_zeta=nan"),
                        ({"velocity_omega": 8.0, "velocity_lag": 0.5},
                         "twin.velocity_lag=0.5 must be 1 with twin.velocity_omega=8.0"),
                        ({"calibration_model": "cubic"}, "twin.calibration_model='cubic'")):
        with pytest.raises(TwinConfigError, match=named):
            fly(LockstepFlight(**SHORT, twin=twin))


@pytest.mark.parametrize("source", ["run", "learner_state"])
def test_continual_update_fine_tunes_the_policy_in_service(source, tmp_path):
    from hydra import compose, initialize_config_dir

    from flock_torchrl import CONF_DIR
    from flock_torchrl.config import train_config_from_hydra
    from flock_torchrl.train import run as train

    overrides = ["env.n_agents=3", "env.num_envs=8", "experiment.total_frames=512",
                 "experiment.frames_per_batch=128", "experiment.warmup_frames=256",
                 "experiment.updates_per_batch=2", "experiment.batch_size=64",
                 "experiment.buffer_size=4000", "experiment.eval_every_frames=512",
                 "experiment.eval_episodes=2", "experiment.checkpoint_every_frames=512",
                 "experiment.final_eval=false", "experiment.max_wall_minutes=null",
                 "experiment.eval_on=training"]
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = train_config_from_hydra(compose("config", overrides=overrides))
    train(cfg, tmp_path / "run")
    served_before = torch.load(tmp_path / "run" / "policy.pt", weights_only=False)["actor"]
    learner = tmp_path / "run"
    if source == "learner_state":  # the small file: algorithm state without the replay buffer
        from flock_torchrl.twin.continual import save_learner_state

        learner = save_learner_state(tmp_path / "run", tmp_path / "learner.pt")
        assert learner.stat().st_size < 5e6
    result = fly(LockstepFlight(**SHORT, policy=str(tmp_path / "run"), twin={
        "continual": {"checkpoint": str(learner), "warmup": 30, "batch_size": 32,
                      "push_every_steps": 1}}))
    twin = result["twin_server"]
    summary = result["twin"]["continual"]
    commanded = sum(len(t["commanded"]) for t in twin.ticks[:-1])
    assert 0 < summary["transitions"] <= commanded  # one per UAV commanded and fresh after
    assert summary["updates"] >= 20
    assert summary["pushes"] == summary["updates"]  # one update and one push per step
    assert result["twin"]["events"]["policy_updated"] == summary["pushes"]
    served = twin.policy.module.state_dict()
    learned = twin.learner.algorithm.policy.state_dict()
    assert any(not torch.equal(served[k], served_before[k]) for k in served)
    assert all(torch.equal(served[k], learned[k]) for k in served)  # the last push
    # the next mission goes on with the same learner: its weights fly, its buffer grows
    flight = LockstepFlight(**{**SHORT, "layout_seed": 3}, policy=str(tmp_path / "run"),
                            twin={"continual": {"checkpoint": str(learner), "warmup": 30,
                                                "batch_size": 32, "push_every_steps": 1}})
    again = fly(flight, twin.learner)
    assert again["twin_server"].learner is twin.learner
    assert again["twin"]["continual"]["updates"] > summary["updates"]
    assert again["twin"]["continual"]["transitions"] > summary["transitions"]


def test_continual_update_needs_a_trained_policy():
    with pytest.raises(TwinConfigError, match="needs mode=central and a trained policy"):
        fly(LockstepFlight(**SHORT, twin={"continual": {"checkpoint": "/tmp"}}))
    with pytest.raises(TwinConfigError, match="continual.warmup"):
        fly(LockstepFlight(**SHORT, twin={"continual": {"warmup": -1}}))


def _events(path):
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_a_px4_fleet_follows_set_points_only_in_offboard_and_the_twin_engages_it(tmp_path):
    """PX4's offboard rules (fleet.autopilot px4): without the twin's arm and OFFBOARD
    requests the UAVs hold at the start; with them each UAV is switched once and flies."""
    plain = fly(LockstepFlight(**SHORT, fleet={"autopilot": "px4"}))
    start = plain["trajectory"]["agents", "pos"][0, 0]
    assert (plain["trajectory"]["agents", "pos"][0, -1] - start).norm(dim=-1).max() < 0.01
    assert all(u["commands"] > 30 for u in plain["twin"]["uavs"])  # streamed, not followed
    assert "mode" not in plain["fleet"]["events"]

    engaged = fly(LockstepFlight(**SHORT, fleet={"autopilot": "px4",
                                                 "out_dir": str(tmp_path / "fleet")},
                                 twin={"engage_offboard": True}))
    traj = engaged["trajectory"]
    assert ((traj["agents", "pos"][0, -1] - traj["agents", "pos"][0, 0]).norm(dim=-1) > 0.3).all()
    assert engaged["twin"]["events"]["offboard_engaged"] == 3
    commands = [e for e in _events(tmp_path / "fleet" / "events.jsonl") if e["kind"] == "command"]
    assert sorted(e["command"] for e in commands) == [176, 176, 176, 400, 400, 400]
    assert all(e["result"] == 0 for e in commands)  # MAV_RESULT_ACCEPTED
    assert engaged["twin"]["events"]["command_ack"] == 6


def test_a_px4_fleet_leaves_offboard_in_an_outage_and_the_twin_engages_it_again():
    outage = LinkConfig(outages=[[0.6, 1.2]])
    result = fly(LockstepFlight(**{**SHORT, "max_steps": 60}, uplink=outage, downlink=outage,
                                fleet={"autopilot": "px4"}, twin={"engage_offboard": True}))
    fleet, twin = result["fleet"]["events"], result["twin"]["events"]
    assert fleet["offboard_lost"] == 3  # every UAV fell back to HOLD when set-points stopped
    assert twin["offboard_lost"] >= 1 and twin["stale"] == 3 and twin["recovered"] == 3
    # each UAV still flying after the outage was switched to OFFBOARD again
    still_flying = 3 - fleet.get("status", 0)
    assert twin["offboard_engaged"] == 3 + still_flying
    assert all(not any(t["stale"][i] for i in t["commanded"])
               for t in result["twin_server"].ticks)


def test_a_px4_uav_refuses_offboard_without_a_set_point_stream(tmp_path):
    from flock_torchrl.twin.fleet import Fleet, FleetConfig
    from flock_torchrl.twin.protocol import TWIN_COMPONENT, Encoder

    fleet = Fleet(FleetConfig(n_agents=1, base_port=0, autopilot="px4",
                              out_dir=str(tmp_path)))
    try:
        uav, twin = fleet.uavs[0], Encoder(255, TWIN_COMPONENT)
        fleet.datagram(uav, twin.set_mode_offboard(uav.system_id))  # no set-point yet
        fleet.datagram(uav, twin.velocity_setpoint(10, uav.system_id, np.zeros(3)))
        fleet.datagram(uav, twin.set_mode_offboard(uav.system_id))
        fleet.datagram(uav, twin.command_long(uav.system_id, 400, 0))  # disarm in flight
        fleet.datagram(uav, twin.command_long(uav.system_id, 21))  # LAND: not supported
    finally:
        fleet.close()
    results = [e["result"] for e in _events(tmp_path / "events.jsonl") if e["kind"] == "command"]
    assert results == [1, 0, 2, 3]  # TEMPORARILY_REJECTED, ACCEPTED, DENIED, UNSUPPORTED
    assert uav.offboard


def test_bad_autopilot_settings_are_named():
    with pytest.raises(TwinConfigError, match="fleet.autopilot='ardupilot'"):
        fly(LockstepFlight(**SHORT, fleet={"autopilot": "ardupilot"}))
    with pytest.raises(TwinConfigError, match="twin.engage_offboard"):
        fly(LockstepFlight(**SHORT, twin={"engage_offboard": "yes"}))


def test_continual_update_can_run_beside_the_control_loop(tmp_path):
    """twin.continual.background: the updates run in a thread with the same budget; the loop
    only hands out credits and loads the actor weights the thread copied out."""
    from hydra import compose, initialize_config_dir

    from flock_torchrl import CONF_DIR
    from flock_torchrl.config import train_config_from_hydra
    from flock_torchrl.train import run as train

    overrides = ["env.n_agents=3", "env.num_envs=8", "experiment.total_frames=256",
                 "experiment.frames_per_batch=128", "experiment.warmup_frames=128",
                 "experiment.updates_per_batch=1", "experiment.batch_size=32",
                 "experiment.buffer_size=2000", "experiment.eval_every_frames=256",
                 "experiment.eval_episodes=2", "experiment.checkpoint_every_frames=256",
                 "experiment.final_eval=false", "experiment.max_wall_minutes=null",
                 "experiment.eval_on=training"]
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        train(train_config_from_hydra(compose("config", overrides=overrides)), tmp_path / "run")
    before = torch.load(tmp_path / "run" / "policy.pt", weights_only=False)["actor"]
    result = fly(LockstepFlight(**{**SHORT, "max_steps": 80}, policy=str(tmp_path / "run"),
                                twin={"continual": {"checkpoint": str(tmp_path / "run"),
                                                    "warmup": 30, "batch_size": 32,
                                                    "push_every_steps": 2,
                                                    "background": True}}))
    learner = result["twin_server"].learner
    try:
        assert learner.drain()
        credited = learner.updates
        summary = result["twin"]["continual"]
        assert summary["background"] and summary["updates"] >= 1
        # no more updates than the budget: one per control step after the warm-up
        assert credited <= learner.steps
        assert summary["pushes"] >= 1
        assert result["twin"]["events"]["policy_updated"] == summary["pushes"]
        served = result["twin_server"].policy.module.state_dict()
        assert any(not torch.equal(served[k], before[k]) for k in served)
    finally:
        learner.close()
    assert learner._thread is None
    # a step in which no UAV was commanded and fresh adds nothing, to a new learner as well
    from flock_torchrl.twin.continual import ContinualConfig, ContinualLearner

    twin = result["twin_server"]
    obs, action, state, _ = twin._flown
    fresh = ContinualLearner(ContinualConfig(checkpoint=str(tmp_path / "run")),
                             twin.policy.module, twin.task)
    nobody = torch.zeros(1, 3, dtype=torch.bool)
    assert fresh.add(obs, action, state, obs, state, nobody) == 0
    assert len(fresh.buffer) == 0
