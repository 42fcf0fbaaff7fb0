"""`flock-bench collect`: single-process against multi-process collection, as `flock-train`
builds them (`experiment.collector_workers`).

For each total batch size B, the BCDDPG exploration policy collects with torchrl's `Collector`
(one process, B episodes) and with `MultiSyncCollector` (`--workers` processes, B / workers
episodes each); frames per batch = B x `--steps`. The subjects are timed interleaved
`--repeats` times after a warm-up batch; figures are medians, and the multi-process figure is
also given as a ratio of the single-process one measured in the same run.

Example:
    flock-bench collect --threads 1 --batch-sizes 64,256,1024 --workers 2
"""

from __future__ import annotations

import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

from flock_torchrl.bench.common import (clock, fmt_rate, format_load, git_state, header,
                                        interleaved, json_output, loadavg, int_at_least,
                                        positive_int_list, print_table, since, spread,
                                        write_json)


def _experiment(root: Path, b_total: int, workers: int, args):
    from hydra import compose, initialize_config_dir

    from flock_torchrl import CONF_DIR
    from flock_torchrl.config import train_config_from_hydra
    from flock_torchrl.experiment import Experiment

    overrides = [f"algo={args.algo}", f"threads={args.threads}", f"seed={args.seed}",
                 f"env.num_envs={b_total // workers}",
                 f"experiment.frames_per_batch={b_total * args.steps}",
                 f"experiment.collector_workers={workers}", "experiment.final_eval=false"]
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = train_config_from_hydra(compose("config", overrides=overrides))
    return Experiment(cfg, root / f"b{b_total}_w{workers}")


def run_collect(args) -> dict:
    torch.set_num_threads(args.threads)
    head = header(args.threads)
    head["git"] = git_state()
    print(f"flock-bench collect | cpu: {head['cpu']} ({head['logical_cpus']} logical) | "
          f"threads: {torch.get_num_threads()} | load avg {format_load(head['loadavg_1_5_15'])} "
          f"| algo {args.algo} exploration policy | {args.steps} steps per batch | workers "
          f"{args.workers} | median of {args.repeats} interleaved repeats", flush=True)
    t_start = time.perf_counter()
    figures, rows = {}, []
    with tempfile.TemporaryDirectory(prefix="flock-bench-collect-") as root:
        for b in args.batch_sizes:
            if b % args.workers:
                raise SystemExit(f"--batch-sizes: B={b} is not a multiple of --workers="
                                 f"{args.workers}")
            subjects = {w: _experiment(Path(root), b, w, args) for w in (1, args.workers)}
            iters = {w: iter(e.collector) for w, e in subjects.items()}
            for it in iters.values():
                next(it)  # warm-up: workers started, first episodes reset

            def timer(w):
                def collect():
                    t0 = clock()
                    batch = next(iters[w])
                    assert batch.numel() == b * args.steps, batch.shape
                    return since(t0)
                return collect

            times = interleaved({f"w{w}": timer(w) for w in subjects}, args.repeats)
            for e in subjects.values():
                e.collector.shutdown()
            med = {w: statistics.median(times[f"w{w}"]["wall_s"]) for w in subjects}
            fps = {w: b * args.steps / med[w] for w in subjects}
            figures[str(b)] = {"frames_per_s": {str(w): fps[w] for w in subjects},
                               "ratio_multi_over_single": fps[args.workers] / fps[1],
                               "spread": {str(w): spread(times[f"w{w}"]["wall_s"])
                                          for w in subjects},
                               "repeat_seconds": times}
            rows.append([str(b), fmt_rate(fps[1]), fmt_rate(fps[args.workers]),
                         f"{fps[args.workers] / fps[1]:.2f}x",
                         f"{spread(times['w1']['wall_s']):.0%}",
                         f"{spread(times[f'w{args.workers}']['wall_s']):.0%}"])
            print(f"B={b}: 1 process {fmt_rate(fps[1])} frames/s, {args.workers} processes "
                  f"{fmt_rate(fps[args.workers])} frames/s", flush=True)
    print()
    print_table(["B (total)", "1 process frames/s", f"{args.workers} processes frames/s",
                 "ratio", "spread 1", f"spread {args.workers}"], rows, sys.stdout, left=0)
    total = time.perf_counter() - t_start
    head["loadavg_end"] = loadavg()
    print(f"\ntotal {total:.0f} s, load avg at the end {format_load(head['loadavg_end'])}")
    result = {"command": "flock-bench collect " + " ".join(args.argv), "header": head,
              "figures": figures, "total_seconds": total}
    write_json(args.json, result)
    return result


def add_parser(sub) -> None:
    p = sub.add_parser("collect", help="Collector (1 process) vs MultiSyncCollector frames/s",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("--threads", type=int_at_least("--threads"),
                   default=1, help="torch.set_num_threads (default 1)")
    p.add_argument("--batch-sizes", type=positive_int_list("--batch-sizes"),
                   default=[64, 256, 1024],
                   help="total episodes B, comma-separated (default 64,256,1024)")
    p.add_argument("--workers", type=int_at_least("--workers"),
                   default=2, help="collector processes (default 2)")
    p.add_argument("--steps", type=int_at_least("--steps"),
                   default=16, help="steps per batch (default 16)")
    p.add_argument("--repeats", type=int_at_least("--repeats"),
                   default=5, help="timed batches per subject")
    p.add_argument("--algo", default="bcddpg", help="conf/algo of the exploration policy")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", metavar="PATH", type=json_output, help="write all figures as JSON")
    p.set_defaults(func=run_collect)
