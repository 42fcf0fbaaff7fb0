"""Faults over real UDP. One flight: a 30 % loss burst, a 5 s outage, reordering and jitter
all along, corrupted and truncated datagrams, a UAV that stops reporting. Another: the twin
killed and restarted mid-flight. Nothing may crash, every event is logged, and no UAV is ever
commanded from stale state."""

from __future__ import annotations

import json

import pytest

from flock_torchrl import dynamics as dyn
from flock_torchrl.twin.events import read_events
from flock_torchrl.twin.harness import FlightConfig, run_flight
from flock_torchrl.twin.links import LinkConfig

LOSS_BURST = [1.5, 2.5, 0.3]  # [start_s, end_s, loss], seconds from the fleet's first datagram
OUTAGE = [2.5, 7.5]  # late enough that the start formation has spread out
N = 3  # fewer UAVs than the clean flight: fewer UAV-UAV collisions muddle the fault checks
SILENT_UAV, SILENT_AFTER_S = 2, 1.0  # fleet clock: before the faults, while every UAV flies
RESTART_AT_S = 1.5
STALE_AFTER_S = 0.3

pytestmark = [pytest.mark.slow,  # two flights of 10-15 s and five process starts
              pytest.mark.realtime]


@pytest.fixture(scope="module")
def faulty_flight(tmp_path_factory):
    """Loss burst, outage, reordering, damage and a silent UAV on one flight."""
    out = tmp_path_factory.mktemp("faults")
    link = LinkConfig(latency_s=0.02, jitter_s=0.01, reorder=0.05, reorder_delay_s=0.08,
                      corrupt=0.03, truncate=0.03, loss_windows=[LOSS_BURST], outages=[OUTAGE])
    # layout 4: the two UAVs left flying collided with each other while holding in the outage in
    # 1 of 15 flights measured (layout 2: 4 of 19)
    cfg = FlightConfig(n_agents=N, layout_seed=4, max_steps=240, uplink=link, downlink=link,
                       fleet=[f"silent_uavs=[{SILENT_UAV}]", f"silent_after_s={SILENT_AFTER_S}"],
                       twin=[f"stale_after_s={STALE_AFTER_S}", "duration_s=40"], timeout_s=100)
    return out, run_flight(cfg, out)


@pytest.fixture(scope="module")
def restarted_flight(tmp_path_factory):
    """The twin killed (SIGKILL) and started again on the same ports mid-flight."""
    out = tmp_path_factory.mktemp("restart")
    # room for a slow restart (12 s on a loaded machine): the flight ends once all UAVs are done
    cfg = FlightConfig(n_agents=N, layout_seed=2, max_steps=600, restart_twin_at_s=RESTART_AT_S,
                       twin=[f"stale_after_s={STALE_AFTER_S}", "duration_s=40"], timeout_s=100)
    return out, run_flight(cfg, out)


def _events(path, kind):
    return [e for e in read_events(path) if e["kind"] == kind]


def _done_before(out, clock_s):
    """UAVs that arrived or collided before `clock_s` of the fleet's clock."""
    return {e["uav"] for e in _events(out / "fleet" / "events.jsonl", "status")
            if e["step"] * 0.05 < clock_s}


def test_nothing_crashes(faulty_flight, restarted_flight):
    for _, result in (faulty_flight, restarted_flight):
        assert result["fleet_rc"] == 0 and result["twin_rc"] == 0
        assert result["fleet"]["steps"] > 0 and result["twin"]["ticks"] > 0
    assert restarted_flight[1]["twin_restarted_at_s"] is not None


def test_the_links_applied_the_burst_and_the_outage(faulty_flight):
    _, result = faulty_flight
    assert set(result["links"]) == {f"{d}/{i}" for d in ("uplink", "downlink") for i in range(N)}
    for name, direction in result["links"].items():
        if name.endswith(f"/{SILENT_UAV}"):  # silent before the faults: nothing to drop
            continue
        assert direction["dropped"]["outage"] > 0, name
        assert direction["dropped"]["window"] > 0, name


def test_the_fleet_holds_through_the_outage_and_resumes(faulty_flight):
    out, _ = faulty_flight
    holds = _events(out / "fleet" / "events.jsonl", "failsafe_hold")
    recovered = _events(out / "fleet" / "events.jsonl", "failsafe_recovered")
    # a UAV that arrived or collided before its set-points timed out holds anyway, unlogged;
    # the silent UAV has held since it fell silent
    flying = set(range(N)) - _done_before(out, OUTAGE[0] + 0.6) - {SILENT_UAV}
    assert flying
    in_outage = [e for e in holds if OUTAGE[0] < e["boot_s"] < OUTAGE[0] + 1.0]
    assert {e["uav"] for e in in_outage} == flying
    after = [e for e in recovered if OUTAGE[1] <= e["boot_s"] < OUTAGE[1] + 1.0]
    resumable = flying - _done_before(out, OUTAGE[1] + 1.0)
    if not resumable:  # resuming after a hold is also checked on the restarted flight
        pytest.skip("the UAVs that held collided with each other before the outage ended")
    assert {e["uav"] for e in after} == resumable


def test_the_twin_marks_uavs_stale_in_the_outage_and_recovers(faulty_flight):
    out, _ = faulty_flight
    stale = _events(out / "twin" / "events.jsonl", "stale")
    recovered = _events(out / "twin" / "events.jsonl", "recovered")
    assert {e["uav"] for e in stale} >= set(range(N)) - _done_before(out, OUTAGE[0])
    # one that arrived or collided unseen in the outage is done when its reports resume
    flying_after = set(range(N)) - _done_before(out, OUTAGE[1]) - {SILENT_UAV}
    assert {e["uav"] for e in recovered} >= flying_after
    assert SILENT_UAV not in {e["uav"] for e in recovered}


def test_no_uav_is_ever_commanded_from_stale_state(faulty_flight, restarted_flight):
    for out, name in ((faulty_flight[0], "twin"), (restarted_flight[0], "twin"),
                      (restarted_flight[0], "twin_restarted")):
        ticks = [json.loads(line) for line in (out / name / "ticks.jsonl").read_text().splitlines()]
        assert ticks
        for tick in ticks:
            for uav in tick["commanded"]:
                assert not tick["stale"][uav] and tick["age_s"][uav] <= STALE_AFTER_S
        summary = json.loads((out / name / "summary.json").read_text())
        assert all(u["max_command_age_s"] <= STALE_AFTER_S for u in summary["uavs"])


def test_a_uav_that_stops_reporting_is_never_commanded_again(faulty_flight):
    out, result = faulty_flight
    assert SILENT_UAV not in _done_before(out, SILENT_AFTER_S)  # it fell silent in flight
    ticks = [json.loads(line) for line in (out / "twin" / "ticks.jsonl").read_text().splitlines()]
    assert ticks[-1]["stale"][SILENT_UAV]
    changes = [e["kind"] for e in read_events(out / "twin" / "events.jsonl")
               if e.get("uav") == SILENT_UAV and e["kind"] in ("stale", "recovered")]
    assert changes == ["stale"]  # silent from then on: not even the outage's end revives it
    # within 1 s of falling silent it holds (no set-point for command_timeout_s, 0.5 s), and
    # holds to the end: it is never commanded to resume
    fleet_events = read_events(out / "fleet" / "events.jsonl")
    held = [e for e in fleet_events if e["kind"] == "failsafe_hold" and e["uav"] == SILENT_UAV]
    assert held and SILENT_AFTER_S < held[0]["clock"] < SILENT_AFTER_S + 1.0
    assert not [e for e in fleet_events
                if e["kind"] == "failsafe_recovered" and e["uav"] == SILENT_UAV]
    assert result["fleet"]["final_status"][SILENT_UAV] != dyn.ARRIVED  # it held: never arrived


def test_the_restarted_twin_takes_over(restarted_flight):
    out, result = restarted_flight
    commanded = {i for i, u in enumerate(result["twin"]["uavs"]) if u["commands"] > 0}
    taken_over = {e["uav"] for e in _events(out / "fleet" / "events.jsonl",
                                            "setpoint_clock_reset")}
    assert taken_over and taken_over <= commanded
    held = {e["uav"] for e in _events(out / "fleet" / "events.jsonl", "failsafe_hold")
            if e["boot_s"] > RESTART_AT_S}
    resumed = {e["uav"] for e in _events(out / "fleet" / "events.jsonl", "failsafe_recovered")
               if e["boot_s"] > RESTART_AT_S}
    assert held and resumed  # the fleet held while no twin ran, then flew on ...
    assert held - resumed <= _done_before(out, float("inf"))  # ... unless hit while holding
    assert result["fleet"]["metrics"]["F1_arrival_rate"]["mean"] > 0


def test_reordered_datagrams_are_logged_and_dropped(faulty_flight):
    _, result = faulty_flight
    assert result["twin"]["events"].get("out_of_order_sample", 0) > 0
    assert result["fleet"]["events"].get("out_of_order_setpoint", 0) > 0


def test_damaged_datagrams_are_logged_and_ignored_on_both_ends(faulty_flight):
    out, result = faulty_flight
    assert result["twin"]["events"].get("malformed_packet", 0) > 0
    assert result["fleet"]["events"].get("malformed_packet", 0) > 0
    damaged = (_events(out / "fleet" / "events.jsonl", "malformed_packet")
               + _events(out / "twin" / "events.jsonl", "malformed_packet"))
    assert any("truncated" in e["reason"] for e in damaged)
    assert any("bad data" in e["reason"] for e in damaged)


def test_every_json_file_of_a_flight_is_strict_json(faulty_flight, restarted_flight):
    # the restarted flight keeps fleet.silent_after_s at its default, infinity: written as null
    for out, _ in (faulty_flight, restarted_flight):
        files = sorted(out.rglob("*.json"))
        assert {"flight.json", "summary.json", "metrics.json"} <= {p.name for p in files}
        for path in files:
            json.loads(path.read_text(),
                       parse_constant=lambda token, path=path: pytest.fail(f"{path} holds {token}"))
    flight = json.loads((restarted_flight[0] / "flight.json").read_text())
    assert flight["fleet"]["config"]["silent_after_s"] is None
