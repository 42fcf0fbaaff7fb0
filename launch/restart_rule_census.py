"""Which finished training runs `experiment.restart_without_onset_frames` would have restarted,
and how they ended without it, from their periodic evaluations.

    python launch/restart_rule_census.py OUT.json LABEL=RUN_DIR [...] --at FRAME
        [--threshold 0.1] [--total 2000000]

A run is restarted when no periodic evaluation at or before frame `--at` (the batch at which the
rule looks: 610304 for `restart_without_onset_frames=610000` with 1024-frame batches), of the
deployed or the online actor, reached F1 `--threshold`. Per run: that check, and the best F1 of
the deployed actor's evaluations (what `policy_best.pt` keeps) over the whole run and over its
first `--total - --at` frames. Labels `<name>_seed<k>` form a group per name; per group: the
restarted runs' best F1 over the whole run, and the mean over all its runs of the best F1 within
the first `--total - --at` frames, the length of a new attempt (a rough stand-in for what an
attempt reaches: its noise and learning-rate schedules are shorter). Validation F1 (the run's own
evaluation layouts), not the protocol.
"""

from __future__ import annotations

import argparse
import statistics
from pathlib import Path

from learning_onset import _scalar, group_name

from flock_torchrl.results import write_json_atomic


def census(run: Path, at: int, threshold: float, attempt_frames: int) -> dict:
    deployed = _scalar(run, "eval/F1_arrival_rate")
    online = _scalar(run, "eval_online/F1_arrival_rate")
    if not deployed:
        raise SystemExit(f"{run}: no logs/train/scalars/eval/F1_arrival_rate.csv")
    if deployed[-1][0] < at:
        raise SystemExit(f"{run}: its evaluations end at frame {deployed[-1][0]}, before "
                         f"--at {at}")
    by_at = max(value for frame, value in deployed + online if frame <= at)
    return {"run": str(run), "best_f1_by_at": by_at, "restarted": by_at < threshold,
            "best_f1": max(value for _, value in deployed),
            "best_f1_within_attempt_frames": max(value for frame, value in deployed
                                                 if frame <= attempt_frames),
            "last_frame": deployed[-1][0]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("runs", nargs="+", metavar="LABEL=RUN_DIR")
    parser.add_argument("--at", type=int, required=True)
    parser.add_argument("--threshold", type=float, default=0.1)
    parser.add_argument("--total", type=int, default=2_000_000)
    args = parser.parse_args()
    if not 0 < args.at < args.total:
        parser.error(f"--at {args.at} must be in (0, --total {args.total})")
    runs = {}
    for item in args.runs:
        label, sep, folder = item.partition("=")
        if not sep or not label or not Path(folder).is_dir():
            parser.error(f"{item!r} is not LABEL=RUN_DIR with an existing folder")
        runs[label] = census(Path(folder), args.at, args.threshold, args.total - args.at)
    groups: dict[str, dict] = {}
    for label in runs:
        groups.setdefault(group_name(label), {"runs": []})["runs"].append(label)
    for name, group in groups.items():
        rows = [runs[label] for label in group["runs"]]
        group["restarted"] = {label: runs[label]["best_f1"] for label in group["runs"]
                              if runs[label]["restarted"]}
        group["mean_best_f1_within_attempt_frames"] = statistics.mean(
            row["best_f1_within_attempt_frames"] for row in rows)
    restarted = [row for row in runs.values() if row["restarted"]]
    result = {"at": args.at, "threshold": args.threshold, "attempt_frames": args.total - args.at,
              "runs": runs, "groups": groups,
              "restarted": len(restarted), "of": len(runs),
              "restarted_best_f1_at_least_0.8": sum(row["best_f1"] >= 0.8 for row in restarted),
              "command": "python launch/restart_rule_census.py " + " ".join(
                  [str(args.out), *args.runs, f"--at {args.at}",
                   f"--threshold {args.threshold}", f"--total {args.total}"])}
    write_json_atomic(args.out, result)
    for name, group in groups.items():
        ended = ", ".join(f"{value:.3f}" for value in group["restarted"].values()) or "-"
        print(f"{name}: {len(group['runs'])} runs, restarted {sorted(group['restarted'])} (best "
              f"F1 without the rule: {ended}); mean best F1 within {args.total - args.at} "
              f"frames {group['mean_best_f1_within_attempt_frames']:.3f}")
    print(f"restarted {len(restarted)} of {len(runs)}; "
          f"{result['restarted_best_f1_at_least_0.8']} of them reached F1 >= 0.8 without it")


if __name__ == "__main__":
    main()
