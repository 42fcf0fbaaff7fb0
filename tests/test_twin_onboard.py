"""Onboard mode (flock_torchrl/twin/onboard.py): each UAV runs the exported actor on its own
observation. Without the network, the pilot's observation and action equal FlockingEnv's and the
trained actor's; over real UDP on loopback (fleet and twin processes, relays between), every
flying UAV decides every step from the twin's relayed estimates, and no set-point is sent."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

from flock_torchrl import dynamics as dyn
from flock_torchrl.checkpoint import load_trained_policy
from flock_torchrl.envs import FlockingEnv, with_neighbour_history
from flock_torchrl.rollout import layouts_td
from flock_torchrl.task import TaskConfig
from flock_torchrl.twin.config import load_config
from flock_torchrl.twin.export import export_policy
from flock_torchrl.twin.fleet import FleetConfig
from flock_torchrl.twin.harness import FlightConfig, run_flight
from flock_torchrl.twin.onboard import OnboardPilot, load_onboard_actor
from flock_torchrl.twin.scale import TwinConfigError

ROOT = Path(__file__).resolve().parents[1]
BCDDPG = ROOT / "results/train_seed0/bcddpg_seed0_best.pt"
TRACKS = ROOT / "results/recipes/bcddpg_c256trk_m6_seed0_best.pt"  # env.neighbour_history=tracks
pytestmark = [pytest.mark.skipif(not BCDDPG.exists(), reason="no trained actor in results/"),
              pytest.mark.realtime]
LAYOUT_SEED = 5  # the actor brings 6/6 to the target in FlockingEnv here
STARVED_S = 0.15  # the fleet fell this far behind real time: the twin's estimates run ahead


def _starved(result) -> bool:
    # a starved fleet pauses its world while the twin's predictions go on (docs/digital_twin.md)
    return result["fleet"]["max_lag_s"] > STARVED_S


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    out = tmp_path_factory.mktemp("export")
    export_policy(BCDDPG, out, steps=2)
    return out


@pytest.fixture(scope="module")
def exported_tracks(tmp_path_factory):
    out = tmp_path_factory.mktemp("export_tracks")
    export_policy(TRACKS, out, steps=2)
    return out


@pytest.mark.parametrize("runtime", ["onnx", "torchscript"])
def test_pilot_observes_and_acts_as_in_flockingenv(exported, runtime):
    _pilots_observe_and_act_as_in_flockingenv(BCDDPG, exported, runtime)


def test_a_pilot_of_a_tracks_actor_builds_the_tracks_window(exported_tracks):
    assert json.loads((exported_tracks / "export.json").read_text())[
        "neighbour_history"] == "tracks"
    _pilots_observe_and_act_as_in_flockingenv(TRACKS, exported_tracks, "torchscript")


def _pilots_observe_and_act_as_in_flockingenv(source, exported, runtime):
    policy = load_trained_policy(source)
    task = policy.config.env.task_config()
    actor = load_onboard_actor(str(exported), runtime, task)
    env = with_neighbour_history(FlockingEnv(num_envs=1, task=task), policy.history_length,
                                 policy.neighbour_history)
    layout = layouts_td(task, 1, LAYOUT_SEED)
    compared = 0
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.reset(layout.clone(), set_state=True)
        pilots = [OnboardPilot(i, actor, task, layout[0], 0.0, 0.3) for i in range(6)]
        for _ in range(40):
            td = policy.module(td)
            pos, vel = (td["agents", k][0].double().numpy() for k in ("pos", "vel"))
            flying = (td["agents", "status"][0] == dyn.FLYING).numpy()
            for i, pilot in enumerate(pilots):
                pilot.heading = float(td["agents", "heading"][0, i])
                obs = pilot.observation_of(pos, vel, flying)
                assert torch.allclose(obs, td["agents", "observation"][0, i:i + 1], atol=1e-6)
                action = pilot.act(obs)  # the pilot's own window, advanced every step
                assert torch.allclose(pilot.window, td["agents", "neighbour_history"][0, i:i + 1],
                                      atol=1e-6)
                assert torch.allclose(action, td["agents", "action"][0, i:i + 1], atol=1e-5)
                compared += 1
            td = step_mdp(env.step(td), keep_other=True)
    assert compared == 240


def test_bad_onboard_settings_are_rejected_by_name(exported, tmp_path):
    with pytest.raises(TwinConfigError, match="onboard_runtime='tflite'"):
        load_config(FleetConfig, None, ["onboard_runtime=tflite"])
    with pytest.raises(TwinConfigError, match="neighbour_timeout_s=0"):
        load_config(FleetConfig, None, ["neighbour_timeout_s=0"])
    with pytest.raises(TwinConfigError, match="not an export folder"):
        load_onboard_actor(str(tmp_path), "onnx", TaskConfig())
    with pytest.raises(TwinConfigError, match="observation sizes"):
        load_onboard_actor(str(exported), "onnx", TaskConfig().replace(n_observed_obstacles=2))


@pytest.fixture(scope="module")
def onboard_flight(exported, tmp_path_factory):
    out = tmp_path_factory.mktemp("onboard_flight")
    cfg = FlightConfig(layout_seed=LAYOUT_SEED, max_steps=60, timeout_s=60,
                       policy="apf_spread",  # not loaded: the twin only relays in onboard mode
                       twin=["mode=onboard"], fleet=[f"onboard_policy={exported}"])
    return out, run_flight(cfg, out)


def test_onboard_flight_every_uav_decides_every_step_from_relayed_states(onboard_flight):
    out, result = onboard_flight
    assert result["fleet_rc"] == 0 and result["twin_rc"] == 0
    fleet, twin = result["fleet"], result["twin"]
    for name in ("rejected_relay", "rejected_setpoint", "malformed_packet"):
        assert name not in fleet["events"], fleet["events"]
    for uav in twin["uavs"]:
        assert uav["commands"] == 0  # the twin commands nothing
        assert uav["relays"] >= 10
    traj = TensorDict.load_memmap(out / "fleet" / "trajectory")
    status = traj["agents", "status"][0]  # [T + 1, N]
    flown = int(fleet["steps"])
    missed = 3 if not _starved(result) else flown // 2
    for i, pilot in enumerate(fleet["onboard"]):
        flying_steps = int((status[1:flown + 1, i] == dyn.FLYING).sum())
        # the first relay may miss the first step or two; after that, one decision per step
        assert flying_steps - missed <= pilot["decisions"] <= flying_steps, (
            i, pilot, flying_steps, fleet["max_lag_s"])
        assert pilot["decision_ms_median"] < 20


def test_onboard_decisions_are_the_trained_actors_on_what_the_uav_saw(onboard_flight):
    out, result = onboard_flight
    records = [json.loads(line) for line in (out / "fleet" / "onboard.jsonl").open()]
    assert len(records) == sum(p["decisions"] for p in result["fleet"]["onboard"])
    policy = load_trained_policy(BCDDPG)
    obs = torch.tensor([r["observation"] for r in records])
    window = torch.tensor([r["window"] for r in records])
    s_f, s_c, s_o = obs.split([10, 25, 12], dim=-1)
    agents = TensorDict({"observation": obs, "obs_target": s_f, "obs_neighbours": s_c,
                         "obs_obstacles": s_o, "neighbour_history": window},
                        batch_size=[len(records)])
    with torch.no_grad():
        reference = policy.module(TensorDict({"agents": agents}, batch_size=[len(records)]))
    assert torch.allclose(torch.tensor([r["action"] for r in records]),
                          reference["agents", "action"], atol=1e-5)
    # own state from the UAV itself, neighbours from the twin's relayed estimates
    traj = TensorDict.load_memmap(out / "fleet" / "trajectory")[0]
    target = traj["target_pos"][0]
    task = TaskConfig().replace(max_steps=60)
    errors = []
    for r in records:
        step, i = round(r["clock"] / task.dt), r["uav"]
        pos, vel = traj["agents", "pos"][step], traj["agents", "vel"][step]
        o = torch.tensor(r["observation"])
        assert torch.allclose(o[0:2], target - pos[i], atol=1e-5)
        assert torch.allclose(o[2:4], vel[i], atol=1e-5)
        true_offsets = torch.stack([pos[j] - pos[i] for j in range(6) if j != i])
        for slot in o[10:35].view(5, 5):  # u_j - u_i, v_j, flag per neighbour slot
            if slot[4] == 1.0:  # a relayed neighbour: how far from the nearest true UAV
                errors.append(float((true_offsets - slot[:2]).norm(dim=-1).min()))
    assert len(errors) > len(records)  # several neighbours per decision
    # task units; 0.01 = 5 cm. A starved fleet process sends and takes relays late (measured
    # 0.017 with three training jobs on the two cores)
    median_bound = 0.03 if _starved(result) else 0.01
    assert np.median(errors) < median_bound, (np.median(errors), result["fleet"]["max_lag_s"])
    if not _starved(result):
        assert max(errors) < 0.05, (max(errors), result["fleet"]["max_lag_s"])


def test_fleet_takes_relays_and_logs_bad_ones(exported):
    import socket

    from flock_torchrl.twin.fleet import Fleet
    from flock_torchrl.twin.protocol import TWIN_COMPONENT, Encoder

    fleet = Fleet(FleetConfig(n_agents=6, base_port=0, twin_base_port=9,
                              onboard_policy=str(exported)))
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    to_uav0 = ("127.0.0.1", fleet.ports[0])
    pos, vel = np.array([1.0, 2.0, -1.5]), np.array([0.5, 0.0, 0.0])
    try:
        good = Encoder(2, TWIN_COMPONENT)  # UAV 1's state, relayed by the twin
        sender.sendto(good.uav_heartbeat(dyn.FLYING, False) + good.local_position(500, pos, vel),
                      to_uav0)
        sender.sendto(good.local_position(400, pos, vel), to_uav0)  # reordered: older stamp
        sender.sendto(Encoder(2, 1).local_position(600, pos, vel), to_uav0)  # UAV 1's autopilot
        sender.sendto(Encoder(77, TWIN_COMPONENT).local_position(600, pos, vel), to_uav0)
        sender.sendto(Encoder(1, TWIN_COMPONENT).local_position(600, pos, vel), to_uav0)  # itself
        sender.sendto(Encoder(255, TWIN_COMPONENT).velocity_setpoint(700, 1, vel), to_uav0)
        for _ in range(20):
            fleet._receive(timeout=0.05)
            if fleet.events.counts.get("rejected_relay", 0) >= 4:
                break
        pilot = fleet.pilots[0]
        assert set(pilot.neighbours) == {1}
        neighbour = pilot.neighbours[1]
        assert neighbour.stamp_ms == 500 and neighbour.status == dyn.FLYING
        np.testing.assert_allclose(neighbour.pos, fleet.scale.ned_to_task(pos))
        assert fleet.events.counts["rejected_relay"] == 4  # reordered, autopilot, foreign, self
        assert fleet.events.counts["rejected_setpoint"] == 1  # onboard: the UAV decides itself
        assert pilot.informed(fleet.clock)
    finally:
        sender.close()
        fleet.close()


def test_onboard_uavs_stop_deciding_in_an_outage_hold_and_resume(exported):
    """Onboard mode through a 1 s outage of every link (lockstep flight, simulated clock, no
    obstacles, the flock at half speed so that it is still flying then): the
    UAVs stop deciding once their relays are older than neighbour_timeout_s, the failsafe holds
    them, the twin marks them stale; after the outage they decide again and fly on."""
    from flock_torchrl.twin.links import LinkConfig
    from flock_torchrl.twin.lockstep import LockstepFlight, fly

    outage = LinkConfig(outages=[[0.5, 1.5]])
    result = fly(LockstepFlight(n_agents=6, n_obstacles=0, max_steps=50, layout_seed=5,
                                uplink=outage, downlink=outage, scale={"seconds_per_unit": 2.0},
                                twin={"mode": "onboard"},
                                fleet={"onboard_policy": str(exported),
                                       "onboard_runtime": "torchscript"}))
    fleet, twin = result["fleet"], result["twin"]
    assert fleet["events"].get("failsafe_hold", 0) >= 1
    assert fleet["events"].get("failsafe_recovered", 0) >= 1
    assert twin["events"].get("stale", 0) >= 1 and twin["events"].get("recovered", 0) >= 1
    assert all(u["commands"] == 0 for u in twin["uavs"])  # onboard: the twin commands nothing
    timeout = 0.3 + 0.1  # neighbour_timeout_s, plus the task step (0.1 s at this scale)
    for pilot in fleet["onboard"]:
        assert pilot["decisions"] > 20
    clocks = sorted(r["clock"] for p in result["fleet_pilots"] for r in p.records)
    assert not [c for c in clocks if 0.5 + timeout < c < 1.5]  # no decision from stale relays
    assert [c for c in clocks if c > 1.6]  # they decide again after the outage
    for pilot in result["fleet_pilots"]:
        # the window went on advancing in the gap, by frames without the unheard neighbours
        # (all slots absent: zero): the first decision after it sees the gap, as in training
        assert pilot.uninformed_steps >= 5
        first_after = next(r for r in pilot.records if r["clock"] > 1.5)
        window = np.asarray(first_after["window"])
        assert np.all(window[:-1] == 0) and np.any(window[-1] != 0), window


def test_onboard_uavs_fly_through_a_loss_burst_damaged_and_reordered_datagrams(exported):
    """Onboard mode (lockstep) with a 30 % loss window, corrupted, truncated and reordered
    datagrams on every link: nothing crashes, both sides log the damaged datagrams, the fleet
    drops the relays that arrive out of order, and the UAVs go on deciding from relays."""
    from flock_torchrl.twin.links import LinkConfig
    from flock_torchrl.twin.lockstep import LockstepFlight, fly

    bad = LinkConfig(loss_windows=[[0.5, 2.5, 0.3]], corrupt=0.05, truncate=0.05, reorder=0.1,
                     reorder_delay_s=0.25, jitter_s=0.02)
    result = fly(LockstepFlight(n_agents=6, n_obstacles=0, max_steps=50, layout_seed=5,
                                uplink=bad, downlink=bad, link_seed=1,
                                scale={"seconds_per_unit": 2.0}, twin={"mode": "onboard"},
                                fleet={"onboard_policy": str(exported),
                                       "onboard_runtime": "torchscript"}))
    fleet, twin = result["fleet"], result["twin"]
    assert fleet["events"].get("malformed_packet", 0) >= 1
    assert twin["events"].get("malformed_packet", 0) >= 1
    assert fleet["events"].get("rejected_relay", 0) >= 1  # older than the newest taken
    assert all(u["commands"] == 0 for u in twin["uavs"])
    flying = result["trajectory"]["agents", "status"][0, 1:] == dyn.FLYING
    assert sum(p.decisions > 30 for p in result["fleet_pilots"]) >= 3
    for i, pilot in enumerate(result["fleet_pilots"]):
        # one window frame every step it flew, decided or not
        assert pilot.decisions + pilot.uninformed_steps == int(flying[:, i].sum())
