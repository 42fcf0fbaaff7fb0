"""Impaired links: a UDP relay per UAV that sits between the fleet and the twin.

```
 fleet UAV i  --uplink-->   [relay i: fleet side | twin side]   --> twin port i
 (any port)   <--downlink-- (listen port i)       (ephemeral)   <-- (replies to sender)
```
UAV i sends to the relay's listen port i; the relay forwards each datagram from its twin-side
socket to twin port i, and forwards the twin's replies to the address UAV i last sent from.
Each direction has its own `LinkConfig` and its own random stream (seeded from `seed`, the UAV
index and the direction), so runs repeat. Per datagram, in order:

1. outage windows: dropped if its arrival time (seconds since the relay started) lies in one;
2. loss windows `[start, end, p]`: dropped with probability p inside the window;
3. Gilbert-Elliott state: good -> bad with `burst_enter`, bad -> good with `burst_exit`, one
   transition per datagram; dropped with `burst_loss` in the bad state, with `loss` in the good;
4. delay: `latency_s` plus uniform in `[0, jitter_s]`, plus `reorder_delay_s` with probability
   `reorder` (which makes it arrive after later datagrams);
5. damage: one random bit flipped with probability `corrupt`, else cut to a random shorter
   length with probability `truncate`.

Stationary loss without windows: (r loss + p burst_loss) / (p + r), p = burst_enter,
r = burst_exit (`LinkConfig.expected_loss`).
"""

from __future__ import annotations

import argparse
import heapq
import math
import selectors
import socket
import threading
import time
from dataclasses import InitVar, dataclass, field
from typing import Any

import numpy as np

from flock_torchrl.twin.config import load_config, reports_config_errors
from flock_torchrl.twin.events import EventLog
from flock_torchrl.twin.scale import require, resolvable_host, writable_path

MAX_DATAGRAM = 65535
DIRECTIONS = ("uplink", "downlink")  # fleet -> twin, twin -> fleet


def _probability(name: str, value: float) -> None:
    require(isinstance(value, (int, float)) and 0.0 <= value <= 1.0,
            f"{name}={value!r} must be a probability in [0, 1]")


def _non_negative(name: str, value: float) -> None:
    require(isinstance(value, (int, float)) and math.isfinite(value) and value >= 0,
            f"{name}={value!r} must be a finite number >= 0")


@dataclass
class LinkConfig:
    latency_s: float = 0.0  # one-way delay of every datagram
    jitter_s: float = 0.0  # extra delay, uniform in [0, jitter_s]
    loss: float = 0.0  # i.i.d. loss probability (in the good state)
    burst_enter: float = 0.0  # Gilbert-Elliott: P(good -> bad) per datagram
    burst_exit: float = 1.0  # P(bad -> good) per datagram; mean burst = 1 / burst_exit
    burst_loss: float = 1.0  # loss probability in the bad state
    reorder: float = 0.0  # probability a datagram is held back by reorder_delay_s
    reorder_delay_s: float = 0.0
    corrupt: float = 0.0  # probability a delivered datagram gets one random byte flipped
    truncate: float = 0.0  # probability a delivered datagram is cut to a random shorter length
    outages: list[list[float]] = field(default_factory=list)  # [start_s, end_s): drop all
    loss_windows: list[list[float]] = field(default_factory=list)  # [start_s, end_s, p]
    config_key: InitVar[str] = "link"  # how errors name it (twin.config.build: its key)

    def __post_init__(self, config_key: str) -> None:
        self.validate(config_key)

    def validate(self, prefix: str = "link") -> None:
        for name in ("latency_s", "jitter_s", "reorder_delay_s"):
            _non_negative(f"{prefix}.{name}", getattr(self, name))
        for name in ("loss", "burst_enter", "burst_loss", "reorder", "corrupt", "truncate"):
            _probability(f"{prefix}.{name}", getattr(self, name))
        _probability(f"{prefix}.burst_exit", self.burst_exit)
        require(self.burst_enter == 0 or self.burst_exit > 0,
                f"{prefix}.burst_exit={self.burst_exit!r} must be > 0 when burst_enter > 0 "
                f"(a burst would never end)")
        for window in self.outages:
            require(isinstance(window, (list, tuple)) and len(window) == 2
                    and all(isinstance(v, (int, float)) for v in window)
                    and 0 <= window[0] < window[1],
                    f"{prefix}.outages entry {window!r} must be [start_s, end_s], "
                    f"0 <= start < end")
        for window in self.loss_windows:
            require(isinstance(window, (list, tuple)) and len(window) == 3
                    and all(isinstance(v, (int, float)) for v in window)
                    and 0 <= window[0] < window[1] and 0 <= window[2] <= 1,
                    f"{prefix}.loss_windows entry {window!r} must be [start_s, end_s, p], "
                    f"0 <= start < end, p in [0, 1]")

    @property
    def expected_loss(self) -> float:
        """Stationary loss probability outside the windows."""
        p, r = self.burst_enter, self.burst_exit
        if p == 0:
            return self.loss
        return (r * self.loss + p * self.burst_loss) / (p + r)

    @property
    def is_perfect(self) -> bool:
        return self == LinkConfig()


class Impairment:
    """The per-datagram decision of one link direction: `decide(t)` -> delay in s, or a drop
    reason (`"outage"`, `"window"`, `"burst"`, `"loss"`). `t` is seconds since the link started."""

    def __init__(self, cfg: LinkConfig, seed: int | list[int]):
        self.cfg = cfg
        self.rng = np.random.default_rng(np.random.SeedSequence(seed))
        self.bad = False

    def decide(self, t: float) -> float | str:
        cfg = self.cfg
        if any(start <= t < end for start, end in cfg.outages):
            return "outage"
        for start, end, p in cfg.loss_windows:
            if start <= t < end and self.rng.random() < p:
                return "window"
        if cfg.burst_enter > 0:
            self.bad = (self.rng.random() >= cfg.burst_exit) if self.bad \
                else (self.rng.random() < cfg.burst_enter)
        if self.bad:
            if self.rng.random() < cfg.burst_loss:
                return "burst"
        elif cfg.loss > 0 and self.rng.random() < cfg.loss:
            return "loss"
        delay = cfg.latency_s
        if cfg.jitter_s > 0:
            delay += self.rng.uniform(0.0, cfg.jitter_s)
        if cfg.reorder > 0 and self.rng.random() < cfg.reorder:
            delay += cfg.reorder_delay_s
        return delay

    def mutate(self, data: bytes) -> tuple[bytes, str | None]:
        """The datagram as delivered: maybe one byte flipped (`"corrupted"`) or cut short
        (`"truncated"`)."""
        cfg = self.cfg
        if cfg.corrupt > 0 and self.rng.random() < cfg.corrupt and data:
            buf = bytearray(data)
            buf[int(self.rng.integers(len(buf)))] ^= 1 << int(self.rng.integers(8))
            return bytes(buf), "corrupted"
        if cfg.truncate > 0 and self.rng.random() < cfg.truncate and len(data) > 1:
            return data[:int(self.rng.integers(1, len(data)))], "truncated"
        return data, None


@dataclass
class LinksConfig:
    n_agents: int = 6  # relays, one per UAV
    listen_host: str = "127.0.0.1"  # where the fleet sends
    listen_base_port: int = 14560  # UAV i sends to listen_base_port + i (0: any free port)
    twin_host: str = "127.0.0.1"
    twin_base_port: int = 14540  # relay i forwards to twin_base_port + i
    twin_ports: list[int] = field(default_factory=list)  # explicit twin ports (overrides base)
    uplink: LinkConfig = field(default_factory=LinkConfig)  # fleet -> twin (telemetry)
    downlink: LinkConfig = field(default_factory=LinkConfig)  # twin -> fleet (commands)
    seed: int = 0
    events_path: str | None = None  # JSON-lines event log (None: logging only)
    clock_from_first_datagram: bool = False  # window times count from the fleet's first datagram

    def __post_init__(self) -> None:
        require(isinstance(self.n_agents, int) and self.n_agents >= 1,
                f"links.n_agents={self.n_agents!r} must be an int >= 1")
        for name in ("listen_base_port", "twin_base_port"):
            port = getattr(self, name)
            require(isinstance(port, int) and 0 <= port <= 65535 - self.n_agents,
                    f"links.{name}={port!r} must be a port in [0, {65535 - self.n_agents}]")
        require(self.twin_base_port > 0, f"links.twin_base_port={self.twin_base_port!r} "
                                         f"must be > 0 (the twin's fixed ports)")
        require(not self.twin_ports or (len(self.twin_ports) == self.n_agents and all(
            isinstance(p, int) and 0 < p <= 65535 for p in self.twin_ports)),
                f"links.twin_ports={self.twin_ports!r} must be empty or {self.n_agents} ports")
        require(isinstance(self.seed, int), f"links.seed={self.seed!r} must be an int")
        self.uplink.validate("links.uplink")
        self.downlink.validate("links.downlink")
        resolvable_host("links.listen_host", self.listen_host)
        resolvable_host("links.twin_host", self.twin_host)
        writable_path("links.events_path", self.events_path, folder=False)


class DirectionStats:
    def __init__(self):
        self.received = 0
        self.delivered = 0
        self.dropped: dict[str, int] = {"outage": 0, "window": 0, "burst": 0, "loss": 0}
        self.mutated: dict[str, int] = {"corrupted": 0, "truncated": 0}
        self.delays: list[float] = []  # measured: send time - arrival time

    def summary(self) -> dict[str, Any]:
        delays = np.asarray(self.delays) if self.delays else np.zeros(1)
        return {"received": self.received, "delivered": self.delivered, "dropped": dict(self.dropped),
                "mutated": dict(self.mutated),
                "loss_fraction": 1 - self.delivered / self.received if self.received else None,
                "delay_mean_s": float(delays.mean()), "delay_min_s": float(delays.min()),
                "delay_max_s": float(delays.max())}


class LinkQueue:
    """The impairments of `LinksConfig` on datagrams in flight, on any clock: `submit` a datagram
    as it enters UAV i's link in one direction, take the survivors from `due(now)`. The relays
    run it on the wall clock, `lockstep.py` on the simulation's."""

    def __init__(self, cfg: LinksConfig):
        self.impairments = {(i, d): Impairment(getattr(cfg, d), [cfg.seed, i, k])
                            for i in range(cfg.n_agents) for k, d in enumerate(DIRECTIONS)}
        self.stats = {(i, d): DirectionStats() for i in range(cfg.n_agents) for d in DIRECTIONS}
        self._queue: list[tuple[float, int, int, str, bytes, float]] = []
        self._order = 0

    def submit(self, uav: int, direction: str, data: bytes, arrival: float,
               link_time: float) -> None:
        """`data` entered the link at `arrival`; `link_time` is the link clock's reading then
        (outage and loss windows count on it)."""
        stats = self.stats[(uav, direction)]
        stats.received += 1
        impairment = self.impairments[(uav, direction)]
        decision = impairment.decide(link_time)
        if isinstance(decision, str):
            stats.dropped[decision] += 1
            return
        data, mutation = impairment.mutate(data)
        if mutation is not None:
            stats.mutated[mutation] += 1
        self._order += 1
        heapq.heappush(self._queue, (arrival + decision, self._order, uav, direction, data,
                                     arrival))

    def next_due(self) -> float | None:
        return self._queue[0][0] if self._queue else None

    def due(self, now: float):
        """Yield `(uav, direction, data, arrival)` of every datagram due by `now`, in order."""
        while self._queue and self._queue[0][0] <= now:
            _, _, uav, direction, data, arrival = heapq.heappop(self._queue)
            yield uav, direction, data, arrival

    def delivered(self, uav: int, direction: str, delay: float) -> None:
        stats = self.stats[(uav, direction)]
        stats.delivered += 1
        stats.delays.append(delay)

    def summary(self) -> dict[str, Any]:
        return {f"{d}/{i}": self.stats[(i, d)].summary() for (i, d) in self.stats}


class LinkRelays:
    """The N relays of `LinksConfig`, served by one background thread (`start`, `stop`)."""

    def __init__(self, cfg: LinksConfig):
        self.cfg = cfg
        self.events = EventLog("links", cfg.events_path)
        self.selector = selectors.DefaultSelector()
        self.fleet_socks: list[socket.socket] = []
        self.twin_socks: list[socket.socket] = []
        self.fleet_peers: list[tuple[str, int] | None] = [None] * cfg.n_agents
        ports = cfg.twin_ports or [cfg.twin_base_port + i for i in range(cfg.n_agents)]
        self.twin_addrs = [(cfg.twin_host, port) for port in ports]
        self.links = LinkQueue(cfg)
        self.stats = self.links.stats
        self._clock_started = False
        self._stop = threading.Event()
        self._serving = threading.Event()
        self._thread: threading.Thread | None = None
        self._wake_r, self._wake_w = socket.socketpair()
        for i in range(cfg.n_agents):
            port = cfg.listen_base_port + i if cfg.listen_base_port else 0
            fleet_sock = _udp_socket(cfg.listen_host, port)
            twin_sock = _udp_socket(cfg.listen_host, 0)
            self.fleet_socks.append(fleet_sock)
            self.twin_socks.append(twin_sock)
            self.selector.register(fleet_sock, selectors.EVENT_READ, (i, "uplink"))
            self.selector.register(twin_sock, selectors.EVENT_READ, (i, "downlink"))
        self.selector.register(self._wake_r, selectors.EVENT_READ, None)
        self.start_time = time.monotonic()

    @property
    def clock_started(self) -> bool:
        """Whether the window clock runs (always, unless it waits for the first datagram)."""
        return self._clock_started or not self.cfg.clock_from_first_datagram

    @property
    def listen_ports(self) -> list[int]:
        return [s.getsockname()[1] for s in self.fleet_socks]

    def start(self) -> "LinkRelays":
        self.start_time = time.monotonic()
        self._thread = threading.Thread(target=self._serve, name="link-relays", daemon=True)
        self._thread.start()
        self._serving.wait(timeout=5)  # a datagram sent before would wait in the socket
        self.events.log("started", listen_ports=self.listen_ports,
                        twin_ports=[a[1] for a in self.twin_addrs])
        return self

    def stop(self) -> dict[str, Any]:
        self._stop.set()
        self._wake_w.send(b"x")
        if self._thread is not None:
            self._thread.join(timeout=5)
        summary = self.summary()
        self.events.log("stopped", stats=summary)
        for sock in self.fleet_socks + self.twin_socks + [self._wake_r, self._wake_w]:
            sock.close()
        self.selector.close()
        self.events.close()
        return summary

    def summary(self) -> dict[str, Any]:
        return self.links.summary()

    def _serve(self) -> None:
        self._serving.set()
        while not self._stop.is_set():
            now = time.monotonic()
            due = self.links.next_due()
            timeout = max(0.0, due - now) if due is not None else 0.1
            for key, _ in self.selector.select(timeout=min(timeout, 0.1)):
                if key.data is None:
                    key.fileobj.recv(16)
                    continue
                self._receive(key.fileobj, *key.data)
            self._deliver_due()

    def _receive(self, sock: socket.socket, uav: int, direction: str) -> None:
        while True:
            try:
                data, addr = sock.recvfrom(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as error:  # e.g. ICMP port unreachable reported on Linux
                self.events.log("socket_error", uav=uav, direction=direction, error=str(error))
                return
            if direction == "uplink":
                self.fleet_peers[uav] = addr
                if self.cfg.clock_from_first_datagram and not self._clock_started:
                    self._clock_started = True
                    self.start_time = time.monotonic()
                    self.events.log("clock_started", uav=uav)
            elif addr != self.twin_addrs[uav]:
                self.events.log("foreign_datagram", uav=uav, sender=list(addr))
                continue
            arrival = time.monotonic()
            self.links.submit(uav, direction, data, arrival, arrival - self.start_time)

    def _deliver_due(self) -> None:
        for uav, direction, data, arrival in self.links.due(time.monotonic()):
            if direction == "uplink":
                sock, addr = self.twin_socks[uav], self.twin_addrs[uav]
            else:
                sock, addr = self.fleet_socks[uav], self.fleet_peers[uav]
            try:
                sock.sendto(data, addr)
            except OSError as error:
                self.events.log("socket_error", uav=uav, direction=direction, error=str(error))
                continue
            self.links.delivered(uav, direction, time.monotonic() - arrival)


def _udp_socket(host: str, port: int) -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    sock.bind((host, port))
    sock.setblocking(False)
    return sock


@reports_config_errors
def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="impaired UDP relays between fleet and twin")
    parser.add_argument("--config", default=None, help="YAML file (conf/twin/links.yaml)")
    parser.add_argument("--duration", type=float, default=None, help="seconds, default: forever")
    parser.add_argument("overrides", nargs="*", help="key=value, e.g. uplink.latency_s=0.1")
    args = parser.parse_args(argv)
    cfg = load_config(LinksConfig, args.config, args.overrides)
    relays = LinkRelays(cfg).start()
    print(f"links: listening on {relays.listen_ports}, forwarding to "
          f"{[a[1] for a in relays.twin_addrs]}", flush=True)
    try:
        deadline = None if args.duration is None else time.monotonic() + args.duration
        while deadline is None or time.monotonic() < deadline:
            time.sleep(0.2)
    except KeyboardInterrupt:
        pass
    finally:
        relays.stop()


if __name__ == "__main__":
    main()
