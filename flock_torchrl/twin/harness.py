"""One flight over real UDP on loopback: `flock-twin` and `flock-fleet` as separate processes,
the impaired link relays (links.py) between them in this process.

```
python -m flock_torchrl.twin.harness --out runs/flight layout_seed=2 uplink.latency_s=0.05
```
Order: the twin starts and binds its ports (`ready.json`), the relays start towards them, the
fleet starts towards the relays. The flight ends when the fleet's episode ends; the twin stops
by itself once every UAV reported done (or gets SIGTERM). `restart_twin_at_s` kills the twin
(SIGKILL, a crash) that long after the fleet's first datagram and starts a new one on the same
ports. Everything lands in `out`: `twin/`, `twin_restarted/`, `fleet/`, `links.jsonl`,
`flight.json`.
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from flock_torchrl.results import write_json_atomic
from flock_torchrl.twin.config import (build, load_config, merge, parse_overrides,
                                       reports_config_errors)
from flock_torchrl.twin.links import LinkConfig, LinkRelays, LinksConfig
from flock_torchrl.twin.scale import TwinConfigError, require


@dataclass
class FlightConfig:
    n_agents: int = 6
    n_obstacles: int = 6
    max_steps: int = 150
    layout_seed: int = 0
    policy: str = "apf_spread"
    uplink: LinkConfig = field(default_factory=LinkConfig)
    downlink: LinkConfig = field(default_factory=LinkConfig)
    link_seed: int = 0
    fleet: list[str] = field(default_factory=list)  # extra flock-fleet overrides
    twin: list[str] = field(default_factory=list)  # extra flock-twin overrides
    restart_twin_at_s: float | None = None  # crash and restart the twin then
    timeout_s: float = 120.0  # the whole flight, startup included

    def __post_init__(self) -> None:
        require(isinstance(self.n_agents, int) and self.n_agents >= 1,
                f"flight.n_agents={self.n_agents!r} must be an int >= 1")
        require(self.restart_twin_at_s is None or self.restart_twin_at_s > 0,
                f"flight.restart_twin_at_s={self.restart_twin_at_s!r} must be > 0 or None")
        require(self.timeout_s > 0, f"flight.timeout_s={self.timeout_s!r} must be > 0")

    def check_processes(self) -> None:
        """The fleet's and the twin's settings as the flight will start them, checked before
        either process starts."""
        from flock_torchrl.twin.fleet import FleetConfig
        from flock_torchrl.twin.server import TwinConfig

        for name, cls, overrides in (
                ("fleet", FleetConfig, self.fleet),
                ("twin", TwinConfig, [f"policy={self.policy}", *self.twin])):
            try:
                load_config(cls, None, [*_common(self), *overrides])
            except TwinConfigError as error:
                raise TwinConfigError(f"flight.{name}: {error}") from error


def _common(cfg: FlightConfig) -> list[str]:
    return [f"n_agents={cfg.n_agents}", f"n_obstacles={cfg.n_obstacles}",
            f"max_steps={cfg.max_steps}", f"layout_seed={cfg.layout_seed}"]


def start_twin(cfg: FlightConfig, out: Path, ports: list[int] | None,
               deadline: float) -> tuple[subprocess.Popen, list[int]]:
    out.mkdir(parents=True, exist_ok=True)
    ready = out / "ready.json"
    port_arg = f"ports={ports}".replace(" ", "") if ports else "base_port=0"
    cmd = [sys.executable, "-m", "flock_torchrl.twin.server", *_common(cfg),
           f"policy={cfg.policy}", port_arg, f"out_dir={out}", f"ready_file={ready}", *cfg.twin]
    proc = subprocess.Popen(cmd, stdout=open(out / "stdout.txt", "w"), stderr=subprocess.STDOUT)
    while not ready.exists():
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            raise RuntimeError(f"the twin did not start: {(out / 'stdout.txt').read_text()}")
        time.sleep(0.05)
    return proc, json.loads(ready.read_text())["ports"]


def run_flight(cfg: FlightConfig, out: str | Path) -> dict[str, Any]:
    cfg.check_processes()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    deadline = time.monotonic() + cfg.timeout_s
    twin, ports = start_twin(cfg, out / "twin", None, deadline)
    relays = LinkRelays(LinksConfig(
        n_agents=cfg.n_agents, listen_base_port=0, twin_ports=ports, uplink=cfg.uplink,
        downlink=cfg.downlink, seed=cfg.link_seed, events_path=str(out / "links.jsonl"),
        clock_from_first_datagram=True)).start()
    fleet_out = out / "fleet"
    fleet_out.mkdir(parents=True, exist_ok=True)
    fleet = subprocess.Popen(
        [sys.executable, "-m", "flock_torchrl.twin.fleet", *_common(cfg), "base_port=0",
         f"twin_ports={relays.listen_ports}".replace(" ", ""), f"out_dir={fleet_out}",
         *cfg.fleet], stdout=open(fleet_out / "stdout.txt", "w"), stderr=subprocess.STDOUT)
    restarted = None
    try:
        while fleet.poll() is None:
            if time.monotonic() > deadline:
                raise RuntimeError("the flight ran past flight.timeout_s")
            if (cfg.restart_twin_at_s is not None and restarted is None
                    and relays.clock_started
                    and time.monotonic() - relays.start_time >= cfg.restart_twin_at_s):
                twin.kill()
                twin.wait()
                twin, _ = start_twin(cfg, out / "twin_restarted", ports, deadline)
                restarted = time.monotonic() - relays.start_time
            time.sleep(0.05)
        try:
            twin.wait(timeout=3.0)
        except subprocess.TimeoutExpired:
            twin.send_signal(signal.SIGTERM)
            twin.wait(timeout=10.0)
    finally:
        for proc in (fleet, twin):
            if proc.poll() is None:
                proc.kill()
        links = relays.stop()
    twin_dir = out / ("twin_restarted" if restarted is not None else "twin")
    result = {"fleet": _read(fleet_out / "summary.json"), "twin": _read(twin_dir / "summary.json"),
              "twin_first": _read(out / "twin" / "summary.json") if restarted is not None else None,
              "links": links, "twin_restarted_at_s": restarted,
              "fleet_rc": fleet.returncode, "twin_rc": twin.returncode,
              "config": asdict(cfg)}
    write_json_atomic(out / "flight.json", result, indent=1, default=str)
    return result


def _read(path: Path) -> dict[str, Any] | None:
    return json.loads(path.read_text()) if path.exists() else None


@reports_config_errors
def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="one flight of fleet and twin over loopback")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("overrides", nargs="*", help="key=value, e.g. uplink.loss=0.05")
    args = parser.parse_args(argv)
    cfg = build(FlightConfig, merge({}, parse_overrides(args.overrides)))
    result = run_flight(cfg, args.out)
    twin_dir = "twin" if result["twin_restarted_at_s"] is None else "twin_restarted"
    for name, folder in (("fleet", "fleet"), ("twin", twin_dir)):
        if result[f"{name}_rc"] != 0:
            raise SystemExit(f"error: the {name} exited with {result[f'{name}_rc']}; its output: "
                             f"{Path(args.out) / folder / 'stdout.txt'}")
    metrics = result["fleet"]["metrics"] if result["fleet"] else {}
    print(json.dumps({k: v.get("mean") for k, v in metrics.items() if isinstance(v, dict)}))


if __name__ == "__main__":
    main()
