"""`flock-bench train`: BCDDPG against DDPG as `flock-train` builds them.

Each algorithm is composed from the real `conf/` (`algo=bcddpg`, `algo=ddpg`) and built by
`Experiment` in a temporary run folder; its `.collector` (the exploration policy on
`with_neighbour_history(FlockingEnv)`), `.buffer` and `.algorithm` are then timed like the
training loop uses them:

    collect  `next(collector)`, `--collect-batches` batches of `frames_per_batch` frames
    store    `buffer.extend(algorithm.process_batch(batch))` of those batches
    sample   `buffer.sample()` (batch_size agent transitions), `--updates` times
    update   `algorithm.update(sample)` on those samples, `--updates` times

After a warm-up that pre-fills the buffer by collection, the eight timers run interleaved (collect
A, collect B, store A, store B, ...) `--repeats` times; figures are medians. A breakdown of one
update per algorithm follows (loss forwards, backward, optimizer steps, target update, the
actor's sub-modules, and the top operators of a torch.profiler run).

Example:
    flock-bench train --threads 1 --json bench_train.json
"""

from __future__ import annotations

import math
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

from flock_torchrl.bench.common import (clock, cpu_over_wall, fmt_rate, format_load, git_state,
                                        header, interleaved, json_output, loadavg,
                                        int_at_least, print_table, since, spread, write_json)

ALGOS = ("bcddpg", "ddpg")  # flock-bench train
ALL_ALGOS = ("bcddpg", "ddpg", "td3", "maddpg")  # flock-bench algos
PEER = "ddpg"  # every algorithm's figures are also given relative to this one
PHASES = ("collect", "store", "sample", "update")
TARGET_RATIO = 0.4  # project target: BCDDPG update >= 0.4x the speed of the DDPG update


# ---------------------------------------------------------------------------- building
def compose_config(algo: str | None, args, extra: tuple[str, ...] = ()):
    """The `TrainConfig` of `flock-train algo=<algo>` with the benchmark's overrides, then
    `extra` (a `--variant`'s; `algo` None: the algo is conf's default unless `extra` names one)."""
    from hydra import compose, initialize_config_dir

    from flock_torchrl import CONF_DIR
    from flock_torchrl.config import train_config_from_hydra

    overrides = ([f"algo={algo}"] if algo else []) + [
        f"threads={args.threads}", f"seed={args.seed}", f"env.num_envs={args.num_envs}",
        f"experiment.batch_size={args.batch_size}", *args.override, *extra]
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        raw = compose("config", overrides=overrides)
    b = args.num_envs
    fpb = args.frames_per_batch or b * math.ceil(raw.experiment.frames_per_batch / b)
    raw.experiment.frames_per_batch = fpb
    return train_config_from_hydra(raw)


class Subject:
    """One algorithm's Experiment and the state its timers hand on to each other."""

    def __init__(self, name: str, args, root: Path, variant: tuple[str, ...] | None = None):
        from flock_torchrl.experiment import Experiment

        self.name, self.args = name, args
        self.cfg = (compose_config(name, args) if variant is None
                    else compose_config(None, args, variant))
        self.experiment = Experiment(self.cfg, root / name)
        torch.set_num_threads(args.threads)
        self.algorithm, self.buffer = self.experiment.algorithm, self.experiment.buffer
        self.batches_iter = iter(self.experiment.collector)
        self.batches, self.samples = [], []
        self.frames_per_batch = self.cfg.experiment.frames_per_batch
        self.last_losses: dict = {}

    def collect(self, n: int) -> tuple[float, float]:
        t0 = clock()
        for _ in range(n):
            self.batches.append(next(self.batches_iter))
        elapsed = since(t0)
        for batch in self.batches[-n:]:
            assert batch.numel() == self.frames_per_batch, (batch.shape, self.frames_per_batch)
            self.algorithm.after_collection(batch.numel())
        return elapsed

    def store(self) -> tuple[float, float]:
        t0 = clock()
        for batch in self.batches:
            self.buffer.extend(self.algorithm.process_batch(batch))
        elapsed = since(t0)
        self.batches.clear()
        return elapsed

    def sample(self, n: int) -> tuple[float, float]:
        t0 = clock()
        self.samples = [self.buffer.sample() for _ in range(n)]
        return since(t0)

    def update(self) -> tuple[float, float]:
        update = self.algorithm.update
        t0 = clock()
        for sample in self.samples:
            losses = update(sample)
        elapsed = since(t0)
        self.last_losses = {k: float(v) for k, v in losses.items()}
        bad = {k: v for k, v in self.last_losses.items() if not math.isfinite(v)}
        if bad:
            raise RuntimeError(f"{self.name}: non-finite losses {bad}")
        self.samples = []
        return elapsed

    def prefill(self, frames: int) -> None:
        """Collect and store until `frames` frames went in (at least one batch)."""
        while True:
            self.collect(1)
            self.store()
            frames -= self.frames_per_batch
            if frames <= 0:
                break

    def close(self) -> None:
        self.experiment.collector.shutdown()


# ---------------------------------------------------------------------------- breakdown
def _timed(fn, n: int) -> float:
    """Median wall seconds of `fn(i)` over i < n."""
    times = []
    for i in range(n):
        t0 = time.perf_counter()
        fn(i)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def update_breakdown(subject: Subject, n: int, top: int) -> dict:
    """Median time of each part of one update (re-enacting `DDPG.update` step by step), of each
    actor sub-module's forward, and a torch.profiler table of `algorithm.update`."""
    alg = subject.algorithm
    samples = [subject.buffer.sample() for _ in range(n)]
    out = {"updates": n}
    if all(hasattr(alg, a) for a in ("loss", "actor_optimizer", "critic_optimizer",
                                     "target_updater", "_clip")):
        state = {}
        loss, opts = alg.loss, (alg.actor_optimizer, alg.critic_optimizer)

        def value_fwd(i):
            state["value"] = loss.loss_value(samples[i])[0]

        def actor_fwd(i):
            state["actor"] = loss.loss_actor(samples[i])[0]

        def backward(_):
            for opt in opts:
                opt.zero_grad(set_to_none=True)
            (state["actor"] + state["value"]).backward()

        def step(_):
            for opt in opts:
                alg._clip(opt)
                opt.step()

        parts = {"loss_value forward (critic; target actor + critic)": value_fwd,
                 "loss_actor forward (actor + critic)": actor_fwd,
                 "backward (both losses)": backward, "grad clip + Adam steps": step,
                 "target soft update": lambda _: alg.target_updater.step()}
        phase_times = {name: [] for name in parts}
        for i in range(n):
            for name, fn in parts.items():
                t0 = time.perf_counter()
                fn(i)
                phase_times[name].append(time.perf_counter() - t0)
        out["phases_s"] = {k: statistics.median(v) for k, v in phase_times.items()}
    out["actor_modules_s"] = actor_module_times(alg.policy, samples)
    out["profile"] = profile_update(alg, samples, top)
    return out


def _module_name(module) -> str:
    inner = getattr(module, "module", module)
    keys = getattr(module, "out_keys", [])
    key = keys[0][-1] if keys and isinstance(keys[0], tuple) else (keys[0] if keys else "")
    return f"{type(inner).__name__} -> {key}"


def actor_module_times(actor, samples) -> dict:
    """Median forward time (autograd on) of each module of the actor on the replay samples."""
    inner = getattr(actor, "module", None)
    modules = list(inner) if isinstance(inner, torch.nn.ModuleList) else [actor]
    tds = [s.clone() for s in samples]
    times = {_module_name(m): [] for m in modules}
    for td in tds:
        for module in modules:
            t0 = time.perf_counter()
            module(td)
            times[_module_name(module)].append(time.perf_counter() - t0)
    return {k: statistics.median(v) for k, v in times.items()}


def profile_update(alg, samples, top: int) -> list[dict]:
    """Operators with the most self CPU time over `algorithm.update` on `samples`."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for sample in samples:
            alg.update(sample)
    events = prof.key_averages()
    total = sum(e.self_cpu_time_total for e in events) or 1.0
    rows = sorted(events, key=lambda e: e.self_cpu_time_total, reverse=True)[:top]
    n = len(samples)
    return [{"op": e.key, "self_ms_per_update": e.self_cpu_time_total / 1e3 / n,
             "self_share": e.self_cpu_time_total / total, "calls_per_update": e.count / n}
            for e in rows]


# ---------------------------------------------------------------------------- figures
def figures(subjects: dict[str, Subject], times: dict, args) -> dict:
    out = {}
    for name, s in subjects.items():
        med = {p: statistics.median(times[f"{p}/{name}"]["wall_s"]) for p in PHASES}
        fpb, nb, nu = s.frames_per_batch, args.collect_batches, args.updates
        upb = s.cfg.experiment.updates_per_batch
        per_batch = med["collect"] / nb + med["store"] / nb
        per_update = (med["sample"] + med["update"]) / nu
        out[name] = {
            "median_s": med, "frames_per_batch": fpb,
            "spread": {p: spread(times[f"{p}/{name}"]["wall_s"]) for p in PHASES},
            "collect_frames_per_s": nb * fpb / med["collect"],
            "collect_agent_frames_per_s": nb * fpb * s.cfg.env.n_agents / med["collect"],
            "store_ms_per_batch": 1e3 * med["store"] / nb,
            "sample_ms": 1e3 * med["sample"] / nu, "update_ms": 1e3 * med["update"] / nu,
            "updates_per_s": nu / med["update"],
            "sample_and_update_per_s": nu / (med["sample"] + med["update"]),
            "loop_updates_per_batch": upb,
            "loop_frames_per_s": fpb / (per_batch + upb * per_update),
            "cpu_over_wall": cpu_over_wall(times, [f"{p}/{name}" for p in PHASES]),
            "last_losses": s.last_losses}
    rates = ("collect_frames_per_s", "updates_per_s", "sample_and_update_per_s",
             "loop_frames_per_s")
    if PEER in subjects:
        for name in subjects:
            out[name]["relative_to_" + PEER] = {k: out[name][k] / out[PEER][k] for k in rates}
        if "bcddpg" in subjects:
            out["ratio_bcddpg_over_ddpg"] = out["bcddpg"]["relative_to_" + PEER]
    return out


def print_figures(fig: dict, args, out=None) -> None:
    out = out or sys.stdout
    algos = subject_names(args)
    ratio = fig.get("ratio_bcddpg_over_ddpg")
    peer = PEER if PEER in algos else None

    def rel(name, key):
        return f"{fig[name]['relative_to_' + peer][key]:.2f}x" if peer else "-"
    print(f"\n== collection: Collector(exploration policy) on with_neighbour_history(FlockingEnv),"
          f" {args.collect_batches} batches per repeat ==", file=out)
    lines = [[n, str(fig[n]["frames_per_batch"]),
              f"{1e3 * fig[n]['median_s']['collect'] / args.collect_batches:.1f}",
              fmt_rate(fig[n]["collect_frames_per_s"]),
              fmt_rate(fig[n]["collect_agent_frames_per_s"]),
              f"{fig[n]['store_ms_per_batch']:.1f}", f"{fig[n]['spread']['collect']:.0%}",
              rel(n, "collect_frames_per_s")]
             for n in algos]
    print_table(["algo", "frames/batch", "ms/batch", "frames/s", "agent-frames/s",
                 "store ms/batch", "spread", f"vs {peer}"], lines, out, left=1)
    if ratio:
        print(f"BCDDPG/DDPG collection frames/s: {ratio['collect_frames_per_s']:.2f}x", file=out)
    print(f"\n== updates: algorithm.update on replay samples of {args.batch_size} agent "
          f"transitions, {args.updates} per repeat ==", file=out)
    lines = [[n, f"{fig[n]['sample_ms']:.2f}", f"{fig[n]['update_ms']:.2f}",
              fmt_rate(fig[n]["updates_per_s"]), fmt_rate(fig[n]["sample_and_update_per_s"]),
              f"{fig[n]['spread']['update']:.0%}", f"{fig[n]['cpu_over_wall']:.2f}",
              rel(n, "updates_per_s")]
             for n in algos]
    print_table(["algo", "sample ms", "update ms", "updates/s", "(sample+update)/s",
                 "spread", "cpu/wall", f"vs {peer}"], lines, out, left=1)
    if ratio:
        verdict = "meets" if ratio["updates_per_s"] >= TARGET_RATIO else "MISSES"
        print(f"BCDDPG/DDPG updates/s: {ratio['updates_per_s']:.2f}x ({verdict} the >= "
              f"{TARGET_RATIO}x target); with sampling: "
              f"{ratio['sample_and_update_per_s']:.2f}x", file=out)
    upb = fig[algos[0]]["loop_updates_per_batch"]
    print(f"\nestimated training-loop frames/s (collect + store + {upb} x (sample + update) per "
          f"batch, no evaluation): " + ", ".join(
              f"{n} {fmt_rate(fig[n]['loop_frames_per_s'])} ({rel(n, 'loop_frames_per_s')})"
              for n in algos), file=out)


def print_breakdown(name: str, br: dict, out=None) -> None:
    out = out or sys.stdout
    print(f"\n== {name}: one update, median of {br['updates']} ==", file=out)
    if "phases_s" in br:
        total = sum(br["phases_s"].values())
        print_table(["phase", "ms", "share"],
                    [[k, f"{1e3 * v:.2f}", f"{v / total:.0%}"] for k, v in br["phases_s"].items()]
                    + [["sum", f"{1e3 * total:.2f}", ""]], out, left=1)
    mods = br["actor_modules_s"]
    total = sum(mods.values())
    print(f"actor forward by module (autograd on), sum {1e3 * total:.2f} ms:", file=out)
    print_table(["module", "ms", "share"],
                [[k, f"{1e3 * v:.2f}", f"{v / total:.0%}"] for k, v in mods.items()], out, left=1)
    print("top operators by self CPU time (torch.profiler over algorithm.update):", file=out)
    print_table(["op", "ms/update", "share", "calls/update"],
                [[r["op"][:48], f"{r['self_ms_per_update']:.2f}", f"{r['self_share']:.0%}",
                  f"{r['calls_per_update']:.0f}"] for r in br["profile"]], out, left=1)


# ---------------------------------------------------------------------------- entry point
def run_train(args) -> dict:
    torch.set_num_threads(args.threads)
    head = header(args.threads)
    head["git"] = git_state()
    v = head["versions"]
    print(f"flock-bench {args.command} | cpu: {head['cpu']} ({head['logical_cpus']} logical) | "
          f"threads: {torch.get_num_threads()} | torch {v['torch']} torchrl {v['torchrl']} "
          f"tensordict {v['tensordict']} | load avg {format_load(head['loadavg_1_5_15'])} | git "
          f"{(head['git']['commit'] or '?')[:10]}{' (dirty)' if head['git']['dirty'] else ''}")
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="flock-bench-train-") as root:
        subjects = {name: Subject(name, args, Path(root)) for name in args.algos}
        subjects.update({label: Subject(label, args, Path(root), tuple(overrides))
                         for label, *overrides in args.variant})
        try:
            result = _measure(subjects, args, head)
        finally:
            for s in subjects.values():
                s.close()
    result["header"]["loadavg_end"] = loadavg()
    result["total_seconds"] = time.perf_counter() - t_start
    print("spread: (max - min) / median of the repeats; cpu/wall: process CPU time / wall time "
          "over the algorithm's repeats (< 1: waited for a core)")
    print(f"\ntotal {result['total_seconds']:.0f} s, load avg at the end "
          f"{format_load(result['header']['loadavg_end'])}")
    write_json(args.json, result)
    return result


def _measure(subjects: dict[str, Subject], args, head: dict) -> dict:
    first = next(iter(subjects.values())).cfg
    print(f"N={first.env.n_agents} agents, M={first.env.n_obstacles} obstacles, "
          f"B={args.num_envs} envs, history {first.env.history_length}, frames_per_batch "
          f"{first.experiment.frames_per_batch}, batch_size {args.batch_size}; median of "
          f"{args.repeats} interleaved repeats"
          + (f"; overrides {args.override}" if args.override else ""), flush=True)
    for s in subjects.values():  # warm-up: pre-fill the buffer, a few updates
        s.prefill(args.prefill_frames)
        s.sample(args.warmup_updates)
        s.update()
    fns = {}
    for phase in PHASES:
        for name, s in subjects.items():
            fns[f"{phase}/{name}"] = {
                "collect": lambda s=s: s.collect(args.collect_batches),
                "store": s.store,
                "sample": lambda s=s: s.sample(args.updates),
                "update": s.update}[phase]
    times = interleaved(fns, args.repeats)
    fig = figures(subjects, times, args)
    result = {"command": f"flock-bench {args.command} " + " ".join(args.argv), "header": head,
              "config": {name: s.cfg.to_dict() for name, s in subjects.items()},
              "bench": {k: getattr(args, k) for k in
                        ("repeats", "collect_batches", "updates", "prefill_frames",
                         "warmup_updates", "breakdown_updates", "num_envs", "batch_size",
                         "seed", "override", "variant")},
              "buffer_size": {name: len(s.buffer) for name, s in subjects.items()},
              "figures": fig, "repeat_seconds": times}
    print_figures(fig, args)
    if args.breakdown_updates > 0:
        result["breakdown"] = {}
        from flock_torchrl.algorithms.ddpg import DDPG

        for name, s in subjects.items():
            # the breakdown re-enacts DDPG.update step by step, without a behaviour critic
            if (type(s.algorithm).update is not DDPG.update
                    or getattr(s.algorithm, "_behaviour", None) is not None):
                continue
            br = update_breakdown(s, args.breakdown_updates, args.profile_top)
            result["breakdown"][name] = br
            print_breakdown(name, br)
    return result


def subject_names(args) -> list[str]:
    """The algorithms, then the `--variant` labels, in the order they are reported."""
    return list(args.algos) + [label for label, *_ in args.variant]


def _check_variants(args) -> None:
    """A `--variant` needs a label of its own and at least one override (ValueError)."""
    seen = set(args.algos)
    for label, *overrides in args.variant:
        if not overrides or label in seen or not label.replace("_", "").isalnum():
            raise ValueError(
                f"--variant {label!r} {' '.join(overrides)}: needs a label of letters, digits "
                f"and _ that no algorithm or other variant has, then at least one override")
        seen.add(label)


def _algo_list(text: str) -> list[str]:
    from flock_torchrl import CONF_DIR

    algos = [a for a in text.split(",") if a]
    unknown = [a for a in algos if not (Path(CONF_DIR) / "algo" / f"{a}.yaml").exists()]
    if unknown or not algos:
        import argparse

        raise argparse.ArgumentTypeError(f"--algos={text!r}: no conf/algo/<name>.yaml for "
                                         f"{unknown or text!r}")
    return algos


def add_parser(sub) -> None:
    """The `train` and `algos` subcommands of the `flock-bench` parser."""
    train = sub.add_parser("train", help="BCDDPG vs DDPG: collection frames/s and optimizer "
                                         "updates/s, breakdown of one update",
                           description=__doc__.split("\n\n")[0])
    _add_arguments(train, ALGOS, breakdown_updates=10)
    algos = sub.add_parser("algos", help="every algorithm of conf/algo: collection frames/s and "
                                         "optimizer updates/s, relative to DDPG",
                           description="flock-bench train over every algorithm, no breakdown")
    _add_arguments(algos, ALL_ALGOS, breakdown_updates=0)


def _add_arguments(p, algos: tuple[str, ...], breakdown_updates: int) -> None:
    p.add_argument("--algos", type=_algo_list, default=list(algos),
                   help=f"comma-separated conf/algo names (default {','.join(algos)})")
    p.add_argument("--threads", type=int_at_least("--threads"),
                   default=1, help="torch.set_num_threads (default 1)")
    p.add_argument("--repeats", type=int_at_least("--repeats"),
                   default=5, help="timed repeats per figure (median)")
    p.add_argument("--num-envs", type=int_at_least("--num-envs"),
                   default=64, help="env.num_envs B (default 64)")
    p.add_argument("--batch-size", type=int_at_least("--batch-size"), default=500,
                   help="experiment.batch_size: agent transitions per update (default 500)")
    p.add_argument("--updates", type=int_at_least("--updates"),
                   default=40, help="updates per repeat (default 40)")
    p.add_argument("--collect-batches", type=int_at_least("--collect-batches"), default=4,
                   help="collector batches per repeat (default 4)")
    p.add_argument("--frames-per-batch", type=int_at_least("--frames-per-batch", 0), default=0,
                   help="experiment.frames_per_batch (default: conf's 1024, rounded up to a "
                        "multiple of --num-envs)")
    p.add_argument("--prefill-frames", type=int_at_least("--prefill-frames", 0), default=8192,
                   help="frames collected into the buffer before timing (default 8192)")
    p.add_argument("--warmup-updates", type=int_at_least("--warmup-updates", 0),
                   default=3, help="untimed updates first")
    p.add_argument("--breakdown-updates", type=int_at_least("--breakdown-updates", 0),
                   default=breakdown_updates,
                   help="updates in the per-component breakdown (0: no breakdown)")
    p.add_argument("--profile-top", type=int_at_least("--profile-top", 0), default=10,
                   help="operators listed from the profiler (default 10)")
    p.add_argument("--override", action="append", default=[], metavar="KEY=VALUE",
                   help="extra Hydra override for both algorithms, e.g. experiment=paper "
                        "(repeatable)")
    p.add_argument("--variant", action="append", nargs="+", default=[],
                   metavar=("LABEL", "KEY=VALUE"),
                   help="one more subject, reported as LABEL: conf's default algo (bcddpg) "
                        "unless an override names one, with these overrides after --override's, "
                        "e.g. --variant bcddpg_bc algo.behaviour_critic_weight=1.0 (repeatable)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", metavar="PATH", type=json_output, help="write all figures as JSON")
    p.set_defaults(func=run_train, check=_check_variants)
