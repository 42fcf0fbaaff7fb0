"""`flock-bench`: throughput benchmarks of the flocking pipeline.

Subcommands:
    env     FlockingEnv against VMAS's `flocking` scenario: raw step, torchrl `EnvBase.step`,
            a torchrl `Collector`, and a memory-bandwidth floor for one step (`bench/env.py`).
    train   BCDDPG against DDPG as `flock-train` builds them: collection frames/s (Collector
            with the exploration policy) and optimizer updates/s on replay samples, plus a
            breakdown of one update (`bench/train.py`).
    algos   the same timers for every algorithm of conf/algo (bcddpg, ddpg, td3, maddpg), each
            also relative to DDPG measured in the same run (`bench/train.py`).
    collect one collector process against `--workers` (MultiSyncCollector) at total batch
            sizes B (`bench/collect.py`).

Every figure is the median of `--repeats` timed repeats after a warm-up; the compared subjects
are timed interleaved (A, B, A, B, ...) so that load from other processes hits both alike.
`--json PATH` writes every figure, including each repeat's time.

Examples:
    flock-bench env --threads 1 --json bench_env.json
    flock-bench train --threads 1 --json bench_train.json
    flock-bench algos --threads 1 --json bench_algos.json
"""

from __future__ import annotations

import argparse
import sys

from flock_torchrl.bench import collect as collect_bench
from flock_torchrl.bench import env as env_bench
from flock_torchrl.bench import export as export_bench
from flock_torchrl.bench import train as train_bench


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="flock-bench", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    env_bench.add_parser(sub)
    train_bench.add_parser(sub)
    collect_bench.add_parser(sub)
    export_bench.add_parser(sub)
    return parser


def run(argv: list[str] | None = None) -> dict:
    """Parse `argv` (default: sys.argv[1:]), run the subcommand and return its figures."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        getattr(args, "check", lambda _: None)(args)  # what argparse alone cannot check
    except ValueError as error:
        parser.error(str(error))
    args.argv = argv[1:]
    return args.func(args)


def main(argv: list[str] | None = None) -> int:
    """Console entry point `flock-bench`."""
    run(argv)
    return 0


__all__ = ["build_parser", "main", "run"]
