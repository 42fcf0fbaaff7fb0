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
pytestmark = pytest.mark.skipif(not BCDDPG.exists(), reason="no trained actor in results/")
LAYOUT_SEED = 5  # the actor brings 6/6 to the target in FlockingEnv here


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    out = tmp_path_factory.mktemp("export")
    export_policy(BCDDPG, out, steps=2)
    return out


@pytest.mark.parametrize("runtime", ["onnx", "torchscript"])
def test_pilot_observes_and_acts_as_in_flockingenv(exported, runtime):
    policy = load_trained_policy(BCDDPG)
    task = policy.config.env.task_config()
    actor = load_onboard_actor(str(exported), runtime, task)
    env = with_neighbour_history(FlockingEnv(num_envs=1, task=task), policy.history_length)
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
    for i, pilot in enumerate(fleet["onboard"]):
        flying_steps = int((status[1:flown + 1, i] == dyn.FLYING).sum())
        # the first relay may miss the first step or two; after that, one decision per step
        assert flying_steps - 3 <= pilot["decisions"] <= flying_steps, (i, pilot, flying_steps)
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
        flying = traj["agents", "status"][step] == dyn.FLYING
        others = [(pos[j] - pos[i]).norm() for j in range(6) if j != i and flying[j]]
        if others and o[14] == 1.0:  # slot 0 present: the nearest flying neighbour
            errors.append(abs(float(o[10:12].norm()) - float(min(others))))
    assert len(errors) > 0.9 * len(records)
    assert np.median(errors) < 0.005 and max(errors) < 0.05  # task units; 0.005 = 2.5 cm
