"""End to end over real UDP on loopback: flock-twin and flock-fleet as separate processes, the
link relays between them, apf_spread flying 6 rotorpy UAVs through obstacles to the target."""

from __future__ import annotations

import json

import pytest
from tensordict import TensorDict

from flock_torchrl.envs import FlockingEnv
from flock_torchrl.metrics import evaluate_metrics
from flock_torchrl.policies import make_policy
from flock_torchrl.rollout import fly_episodes, layouts_td
from flock_torchrl.task import TaskConfig
from flock_torchrl.twin.harness import FlightConfig, run_flight

pytestmark = pytest.mark.realtime

LAYOUT_SEED = 2  # docs/digital_twin.md: apf_spread clears obstacles by 3-7 cm; this layout
# is one it flies on the rotorpy fleet (6/6 with exact state; over loopback F1 was 1.0 in
# 4 runs and 0.67 in 1, two UAVs touching)


@pytest.fixture(scope="module")
def clean_flight(tmp_path_factory):
    out = tmp_path_factory.mktemp("flight")
    return out, run_flight(FlightConfig(layout_seed=LAYOUT_SEED, timeout_s=90), out)


def test_apf_spread_flies_the_fleet_to_the_target(clean_flight):
    out, result = clean_flight
    assert result["fleet_rc"] == 0 and result["twin_rc"] == 0
    metrics = result["fleet"]["metrics"]
    assert metrics["F1_arrival_rate"]["mean"] >= 0.5
    assert metrics["F4_stray_rate"]["mean"] == 0.0
    env = FlockingEnv(num_envs=1, task=TaskConfig())
    reference = evaluate_metrics(fly_episodes(env, make_policy("apf_spread", env.task),
                                              layouts_td(env.task, 1, LAYOUT_SEED)), env.task)
    assert reference["F1_arrival_rate"]["mean"] == 1.0
    # the fleet flies slower to the target than the kinematic model, never faster
    assert metrics["F6_arrival_time"]["mean"] >= reference["F6_arrival_time"]["mean"] - 3


def test_metrics_come_from_the_fleets_recorded_state(clean_flight):
    out, result = clean_flight
    traj = TensorDict.load_memmap(out / "fleet" / "trajectory")
    assert traj.batch_size == (1, 151)
    recomputed = evaluate_metrics(traj, TaskConfig())
    assert recomputed == json.loads((out / "fleet" / "metrics.json").read_text())


def test_clean_links_every_uav_commanded_from_fresh_state_only(clean_flight):
    _, result = clean_flight
    twin = result["twin"]
    assert "malformed_packet" not in twin["events"]
    for uav in twin["uavs"]:
        assert uav["commands"] > 30
        assert uav["max_command_age_s"] <= 0.3
        assert uav["clock_offset_source"] == "timesync"
    for direction in result["links"].values():
        assert direction["loss_fraction"] == 0.0


def test_clean_links_no_staleness_while_the_fleet_keeps_real_time(clean_flight):
    _, result = clean_flight
    if result["fleet"]["max_lag_s"] > 0.15:
        # a starved fleet process sends nothing while it lags: the twin is right to mark it
        pytest.skip(f"the fleet fell {result['fleet']['max_lag_s']:.2f} s behind real time")
    assert "stale" not in result["twin"]["events"]
    assert "failsafe_hold" not in result["fleet"]["events"]
    # the estimator tracks: small on average; a sample delayed by the fleet's lag may be off by
    # the distance flown meanwhile (v_max x lag, task units)
    worst = 0.05 + TaskConfig().v_max * result["fleet"]["max_lag_s"]
    for uav in result["twin"]["uavs"]:
        assert uav["innovation"]["mean"] < 0.01, uav["innovation"]
        assert uav["innovation"]["max"] < worst, (uav["innovation"], worst)
