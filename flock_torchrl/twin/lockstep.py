"""The fleet and the twin on one simulated clock, in one process.

The same `Fleet` (rotorpy vehicles, autopilot, failsafe, task rules) and `TwinServer`
(estimator, mirror, policy, staleness) exchange the same MAVLink datagrams through the same link
impairments (`links.LinkQueue`), but no socket carries them and no wall clock paces them: each
physics tick of the fleet, the datagrams due by then are delivered, the twin serves what is due,
and the vehicles step. A flight is therefore reproducible and as fast as the CPU allows, and a
busy machine cannot starve it, which the sim-to-real sweep (report.py) needs; the twin's own
compute time is taken as zero. The UDP flights of harness.py remain the end-to-end test.

```
python -m flock_torchrl.twin.lockstep --out runs/lockstep layout_seed=2 uplink.latency_s=0.1
```
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch

from flock_torchrl.results import write_json_atomic
from flock_torchrl.twin.config import build, merge, parse_overrides, reports_config_errors
from flock_torchrl.twin.fleet import Fleet, FleetConfig
from flock_torchrl.twin.links import LinkConfig, LinkQueue, LinksConfig
from flock_torchrl.twin.scale import TwinConfigError, require
from flock_torchrl.twin.server import TwinConfig, TwinServer

CLOCK_EPSILON_S = 1e-9  # the twin's schedule is a float sum of steps; tick times are products


class _LockstepFleet(Fleet):
    def __init__(self, cfg: FleetConfig, links: LinkQueue):
        super().__init__(cfg)
        self.links = links

    def boot_time(self) -> float:
        return self.clock

    def _send(self, uav, data: bytes) -> None:
        if self._can_send(uav):
            self.links.submit(uav.index, "uplink", data, self.clock, self.clock)


class _LockstepTwin(TwinServer):
    def __init__(self, cfg: TwinConfig, links: LinkQueue, fleet: Fleet, learner=None):
        self.links, self.fleet = links, fleet
        super().__init__(cfg, learner=learner)

    def now(self) -> float:
        return self.fleet.clock + CLOCK_EPSILON_S

    def _send(self, uav, data: bytes) -> None:
        self.links.submit(uav.index, "downlink", data, self.now(), self.now())


@dataclass
class LockstepFlight:
    """One flight: the fleet's, twin's and links' settings (shared keys set once here)."""

    n_agents: int = 6
    n_obstacles: int = 6
    max_steps: int = 150
    layout_seed: int = 0
    policy: str = "apf_spread"  # the twin's (central mode)
    uplink: LinkConfig = field(default_factory=LinkConfig)
    downlink: LinkConfig = field(default_factory=LinkConfig)
    link_seed: int = 0
    scale: dict[str, Any] = field(default_factory=dict)  # TwinScale keys, for fleet and twin
    fleet: dict[str, Any] = field(default_factory=dict)  # other FleetConfig keys
    twin: dict[str, Any] = field(default_factory=dict)  # other TwinConfig keys

    def configs(self) -> tuple[FleetConfig, TwinConfig, LinksConfig]:
        shared = {"n_agents": self.n_agents, "n_obstacles": self.n_obstacles,
                  "max_steps": self.max_steps, "layout_seed": self.layout_seed,
                  "scale": self.scale}
        for side, extra in (("fleet", self.fleet), ("twin", self.twin)):
            for key in extra:
                require(key not in shared, f"{side}.{key}={extra[key]!r}: {key} is set once for "
                        f"the fleet and the twin, by the flight's own {key} (a report's "
                        f"report.{key})")
        fleet = build(FleetConfig, merge({"base_port": 0, **self.fleet}, shared), "fleet.")
        twin = build(TwinConfig, merge({"base_port": 0, "policy": self.policy, **self.twin},
                                       shared), "twin.")
        links = LinksConfig(n_agents=self.n_agents, uplink=self.uplink, downlink=self.downlink,
                            seed=self.link_seed, listen_base_port=0)
        return fleet, twin, links


def fly(flight: LockstepFlight, learner=None) -> dict[str, Any]:
    """Fly `flight` to its end on the simulated clock; the fleet's summary (with `metrics`,
    F1-F9 of its true trajectory), the twin's summary, the links' counts, the fleet's
    `trajectory` (`[1, T + 1]`, `STATE_KEYS`), the fleet's onboard pilots (`fleet_pilots`, their
    `records` hold every onboard decision) and the `twin_server` itself (its UAVs' telemetry
    and set-point logs are what calibration reads). `learner`: the twin's continual learner
    of an earlier flight (`twin_server.learner`) to go on with."""
    fleet_cfg, twin_cfg, links_cfg = flight.configs()
    links = LinkQueue(links_cfg)
    fleet = _LockstepFleet(fleet_cfg, links)
    twin = _LockstepTwin(twin_cfg, links, fleet, learner)
    fleet.begin()
    twin.begin()
    # the fleet's clock also stamps its datagrams, so the wall-clock start of `begin` is undone
    fleet.boot = fleet.wall_start = 0.0
    twin_serving = True

    def deliver() -> None:
        for uav, direction, data, arrival in links.due(twin.now()):
            if direction == "uplink":
                twin.datagram(twin.uavs[uav], data, ("lockstep", uav), twin.now())
            else:
                fleet.datagram(fleet.uavs[uav], data)
            links.delivered(uav, direction, twin.now() - arrival)

    while not fleet.stop_requested:
        fleet.emit()
        deliver()
        if twin_serving:
            twin_serving = twin.service() and twin.now() < twin_cfg.duration_s
        deliver()
        if not fleet.advance():
            break
    twin_summary = twin.finish()
    trajectory = fleet.trajectory()
    fleet_summary = fleet.finish()
    return {"fleet": fleet_summary, "twin": twin_summary, "links": links.summary(),
            "trajectory": trajectory, "twin_server": twin, "fleet_pilots": fleet.pilots}


@reports_config_errors
def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=None, help="write flight.json here")
    parser.add_argument("overrides", nargs="*", help="key=value of LockstepFlight "
                        "(uplink.latency_s=0.1, fleet.vehicle.model=hummingbird, ...)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    try:
        flight = build(LockstepFlight, parse_overrides(args.overrides))
        flight.configs()
    except TwinConfigError as error:
        parser.error(str(error))
    result = fly(flight)
    for key in ("twin_server", "trajectory", "fleet_pilots"):
        result.pop(key)
    if args.out:
        write_json_atomic(Path(args.out) / "flight.json", {"flight": asdict(flight), **result},
                          indent=1, default=str)
    metrics = result["fleet"]["metrics"]
    print(json.dumps({k: metrics[k]["mean"] for k in ("F1_arrival_rate", "F3_collision_rate",
                                                       "F7_neighbour_distance")}))


if __name__ == "__main__":
    main()
