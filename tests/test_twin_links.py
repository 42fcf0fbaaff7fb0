"""The impaired UDP relays, with real datagrams on loopback."""

from __future__ import annotations

import socket
import struct
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from flock_torchrl.twin.links import Impairment, LinkConfig, LinkRelays, LinksConfig
from flock_torchrl.twin.scale import TwinConfigError

pytestmark = pytest.mark.realtime

HEADER = struct.Struct("<Id")  # sequence number, send time (monotonic)


def _socket(port: int = 0) -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", port))
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
    return sock


class Bench:
    """One relay between a 'fleet' socket and a 'twin' socket."""

    def __init__(self, uplink: LinkConfig | None = None, downlink: LinkConfig | None = None):
        self.twin = _socket()
        self.fleet = _socket()
        cfg = LinksConfig(n_agents=1, listen_base_port=0,
                          twin_ports=[self.twin.getsockname()[1]],
                          uplink=uplink or LinkConfig(), downlink=downlink or LinkConfig(),
                          seed=7)
        self.relays = LinkRelays(cfg).start()
        self.relay_addr = ("127.0.0.1", self.relays.listen_ports[0])

    def send_up(self, count: int, interval_s: float) -> list[float]:
        """Send `count` datagrams; returns their send times relative to the relay start."""
        times = []
        for seq in range(count):
            now = time.monotonic()
            self.fleet.sendto(HEADER.pack(seq, now), self.relay_addr)
            times.append(now - self.relays.start_time)
            time.sleep(interval_s)
        return times

    def receive(self, sock: socket.socket, settle_s: float = 0.3) -> list[tuple[int, float]]:
        """(sequence, delay) of what arrives until nothing came for `settle_s`."""
        sock.settimeout(settle_s)
        got = []
        while True:
            try:
                data, _ = sock.recvfrom(2048)
            except socket.timeout:
                return got
            seq, sent = HEADER.unpack(data[:HEADER.size])
            got.append((seq, time.monotonic() - sent))

    def close(self) -> dict:
        summary = self.relays.stop()
        self.twin.close()
        self.fleet.close()
        return summary


@pytest.fixture
def bench_factory():
    benches = []

    def make(**kwargs) -> Bench:
        benches.append(Bench(**kwargs))
        return benches[-1]

    yield make
    for bench in benches:
        bench.close()


def test_perfect_link_delivers_every_datagram_both_ways(bench_factory):
    bench = bench_factory()
    bench.send_up(50, 0.001)
    got = bench.receive(bench.twin)
    assert [seq for seq, _ in got] == list(range(50))
    # the twin replies to the sender, i.e. the relay, which passes it back to the fleet socket
    bench.twin.sendto(HEADER.pack(99, time.monotonic()), ("127.0.0.1", _relay_twin_port(bench)))
    assert [seq for seq, _ in bench.receive(bench.fleet)] == [99]


def _relay_twin_port(bench: Bench) -> int:
    return bench.relays.twin_socks[0].getsockname()[1]


def test_latency_and_jitter_bound_every_delay(bench_factory):
    bench = bench_factory(uplink=LinkConfig(latency_s=0.05, jitter_s=0.02))
    # received while sending: a datagram read only after the sending loop would count its wait
    sender = threading.Thread(target=bench.send_up, args=(60, 0.002))
    sender.start()
    delays = np.array([d for _, d in bench.receive(bench.twin)])
    sender.join()
    assert len(delays) == 60
    assert delays.min() >= 0.05
    assert 0.05 < delays.mean() < 0.05 + 0.02 + 0.01  # uniform jitter: mean latency + 0.01


def test_iid_loss_fraction_is_close_to_the_setting(bench_factory):
    bench = bench_factory(uplink=LinkConfig(loss=0.2))
    bench.send_up(600, 0.0005)
    received = len(bench.receive(bench.twin))
    assert abs((1 - received / 600) - 0.2) < 0.05  # 3 standard deviations of 600 draws
    assert bench.relays.stats[(0, "uplink")].dropped["loss"] == 600 - received


def test_burst_loss_follows_gilbert_elliott(bench_factory):
    cfg = LinkConfig(burst_enter=0.05, burst_exit=0.25, burst_loss=1.0)
    assert cfg.expected_loss == pytest.approx(0.05 / 0.30)
    bench = bench_factory(uplink=cfg)
    bench.send_up(1200, 0.0003)
    seqs = {seq for seq, _ in bench.receive(bench.twin)}
    lost = np.array([seq not in seqs for seq in range(1200)])
    runs = np.diff(np.flatnonzero(np.diff(np.r_[0, lost.astype(int), 0])))[::2]
    assert abs(lost.mean() - cfg.expected_loss) < 0.07
    assert 2.5 < runs.mean() < 6.5  # geometric bursts of mean 1 / burst_exit = 4


def test_outage_drops_everything_in_its_window_and_nothing_outside(bench_factory):
    bench = bench_factory(uplink=LinkConfig(outages=[[0.3, 0.6]]))
    sent = np.array(bench.send_up(180, 0.005))
    seqs = {seq for seq, _ in bench.receive(bench.twin)}
    delivered = np.array([seq in seqs for seq in range(len(sent))])
    margin = 0.01  # send time vs the relay's arrival time
    inside = (sent > 0.3 + margin) & (sent < 0.6 - margin)
    outside = (sent < 0.3 - margin) | (sent > 0.6 + margin)
    assert inside.sum() > 30 and not delivered[inside].any()
    assert delivered[outside].all()


def test_reordering_delivers_everything_some_out_of_order(bench_factory):
    bench = bench_factory(uplink=LinkConfig(reorder=0.2, reorder_delay_s=0.03))
    bench.send_up(200, 0.002)
    order = [seq for seq, _ in bench.receive(bench.twin)]
    assert sorted(order) == list(range(200))
    inversions = sum(1 for a, b in zip(order, order[1:]) if b < a)
    assert inversions > 10


def test_impairment_is_seeded():
    cfg = LinkConfig(loss=0.1, jitter_s=0.01, burst_enter=0.02, burst_exit=0.3)
    first = [Impairment(cfg, [3, 0, 0]).decide(0.0) for _ in range(1)]
    a, b, c = Impairment(cfg, [3, 0, 0]), Impairment(cfg, [3, 0, 0]), Impairment(cfg, [4, 0, 0])
    seq_a = [a.decide(0.01 * k) for k in range(300)]
    assert seq_a == [b.decide(0.01 * k) for k in range(300)]
    assert seq_a != [c.decide(0.01 * k) for k in range(300)]
    assert first[0] == seq_a[0]


@pytest.mark.parametrize("kwargs, message", [
    ({"loss": 1.5}, "loss=1.5"),
    ({"latency_s": -0.1}, "latency_s=-0.1"),
    ({"outages": [[2.0, 1.0]]}, "[2.0, 1.0]"),
    ({"loss_windows": [[0.0, 1.0]]}, "[0.0, 1.0]"),
    ({"burst_enter": 0.1, "burst_exit": 0.0}, "burst_exit=0.0"),
])
def test_bad_link_settings_are_rejected_by_name(kwargs, message):
    with pytest.raises(TwinConfigError, match=message.replace("[", r"\[").replace("]", r"\]")):
        LinkConfig(**kwargs)


def test_a_bad_link_setting_is_named_by_its_key_and_ends_the_command_without_a_traceback():
    from flock_torchrl.twin.config import build
    from flock_torchrl.twin.harness import FlightConfig

    with pytest.raises(TwinConfigError, match=r"^uplink\.loss=2 must be a probability"):
        build(FlightConfig, {"uplink": {"loss": 2}})
    with pytest.raises(TwinConfigError, match=r"^downlink\.jitter_s=-1 must be"):
        build(LinksConfig, {"downlink": {"jitter_s": -1}})
    result = subprocess.run([sys.executable, "-m", "flock_torchrl.twin.links",
                             "downlink.jitter_s=-1"], capture_output=True, text=True, timeout=120)
    assert result.returncode == 2
    assert "links.py: error: downlink.jitter_s=-1 must be" in result.stderr
    assert "Traceback" not in result.stderr


def test_corrupted_and_truncated_datagrams_are_delivered_damaged(bench_factory):
    bench = bench_factory(uplink=LinkConfig(corrupt=0.2, truncate=0.2))
    payload = bytes(range(64))
    for _ in range(200):
        bench.fleet.sendto(payload, bench.relay_addr)
        time.sleep(0.0005)
    bench.twin.settimeout(0.3)
    got = []
    while True:
        try:
            got.append(bench.twin.recvfrom(2048)[0])
        except socket.timeout:
            break
    assert len(got) == 200
    flipped = sum(len(d) == 64 and d != payload for d in got)
    cut = sum(len(d) < 64 for d in got)
    assert abs(flipped - 40) < 20 and abs(cut - 32) < 18  # 0.2 and 0.8 * 0.2 of 200
    assert all(bin(a ^ b).count("1") <= 1 for d in got if len(d) == 64 for a, b in zip(d, payload))
