"""When training runs start to arrive, and the slow phase before it, from their periodic evaluations.

    python launch/learning_onset.py OUT.json LABEL=RUN_DIR [...] [--threshold 0.1] [--slow 0.1]
        [--horizon FRAMES] [--late-by FRAMES] [--compare A B]

For each run: its onset, the first periodic evaluation of the online actor (`eval_online/`,
else `eval/`) whose F1 reaches `--threshold`; the evaluations before it whose F8 (speed over
v_max) is below `--slow`, the slow phase; the lowest F8 before the onset; the first training
episode with an arrival when the run logged `train_arrival_rate`. A run that never reaches the
threshold is censored at its last evaluation. `--horizon` reads every run up to that frame only,
so that runs stopped there compare with longer ones. Labels `<name>_seed<k>` form a group per name.
`--compare A B` (repeatable) adds the exact Wilcoxon-Mann-Whitney test of group A's onsets
against B's, a censored run counting as later than any onset: `p_less` is the one-sided p of A
starting earlier. A censored run whose last evaluation comes before an onset of the other group
cannot be ordered, and is refused. `--late-by F` counts a run *late* when it has no onset at or
before frame F (a run that never arrived is refused when it stopped before an evaluation due by
F), gives each group's late count, and adds to each comparison Fisher's exact test of the late
counts: `late.p_less` is the one-sided p of A having fewer late runs.
"""

from __future__ import annotations

import argparse
import csv
import math
import statistics
from pathlib import Path

from flock_torchrl.results import SEED_LABEL, write_json_atomic
from flock_torchrl.stats import fisher_exact_test, rank_sum_test


def _scalar(run: Path, name: str) -> list[tuple[int, float]]:
    path = run / "logs" / "train" / "scalars" / f"{name}.csv"
    if not path.is_file():
        return []
    with path.open() as file:
        return [(int(float(frame)), float(value)) for frame, value in csv.reader(file) if frame]


def onset(run: Path, threshold: float, slow: float, horizon: int | None = None) -> dict:
    """The onset, the slow phase before it and the first training arrival of one run, reading
    its logs up to `horizon` frames (None: all)."""
    def scalar(name):
        return [(f, v) for f, v in _scalar(run, name) if horizon is None or f <= horizon]

    part = "eval_online" if scalar("eval_online/F1_arrival_rate") else "eval"
    arrival = scalar(f"{part}/F1_arrival_rate")
    if not arrival:
        raise SystemExit(f"{run}: no logs/train/scalars/eval*/F1_arrival_rate.csv"
                         + ("" if horizon is None else f" up to {horizon} frames"))
    speed = dict(scalar(f"{part}/F8_normalized_velocity"))
    start = next((frame for frame, value in arrival if value >= threshold), None)
    before = [frame for frame, _ in arrival if start is None or frame < start]
    slow_frames = [frame for frame in before if frame in speed and speed[frame] < slow]
    seconds = dict(scalar("train_seconds"))
    first_arrival = next((frame for frame, value in scalar("train_arrival_rate")
                          if value > 0), None)
    return {"run": str(run), "scalars": part, "onset_frame": start,
            "onset_minutes": _minutes_at(seconds, start), "last_frame": arrival[-1][0],
            "evaluation_every": min((b - a for (a, _), (b, _) in zip(arrival, arrival[1:])),
                                    default=None),
            "slow_evaluations": len(slow_frames) if speed else None,  # None: no F8 logged
            "slow_until_frame": max(slow_frames) if slow_frames else None,
            "lowest_speed_before_onset": min((speed[f] for f in before if f in speed),
                                             default=None),
            "first_train_arrival_frame": first_arrival}


def _minutes_at(seconds: dict[int, float], frame: int | None) -> float | None:
    if frame is None or not seconds:
        return None
    nearest = min(seconds, key=lambda logged: abs(logged - frame))
    return seconds[nearest] / 60.0


def group_name(label: str) -> str:
    match = SEED_LABEL.match(label)
    return match["name"] if match else label


def is_late(run: dict, late_by: int) -> bool:
    """No onset at or before `late_by`. A run that never arrived counts only if it evaluated
    up to there: its last evaluation plus its evaluation spacing is past `late_by`."""
    every = run["evaluation_every"]  # None: a single evaluation, nothing known after it
    if run["onset_frame"] is None and (run["last_frame"] < late_by if every is None
                                       else run["last_frame"] + every <= late_by):
        due = "" if every is None else f", before its evaluation due at {run['last_frame'] + every}"
        raise SystemExit(f"--late-by {late_by}: {run['label']} never arrived but stopped at "
                         f"{run['last_frame']} frames{due}")
    return run["onset_frame"] is None or run["onset_frame"] > late_by


def compare(runs: dict[str, dict], name_a: str, name_b: str, late_by: int | None = None) -> dict:
    groups = {name: {label: run for label, run in runs.items() if group_name(label) == name}
              for name in (name_a, name_b)}
    for name, members in groups.items():
        if not members:
            raise SystemExit(f"--compare: no run of group {name!r}; groups: "
                             f"{sorted({group_name(label) for label in runs})}")
    compared = {**groups[name_a], **groups[name_b]}
    onsets = [run["onset_frame"] for run in compared.values() if run["onset_frame"] is not None]
    for label, run in compared.items():
        if run["onset_frame"] is None and any(frame > run["last_frame"] for frame in onsets):
            raise SystemExit(f"--compare {name_a} {name_b}: {label} never arrived but stopped at "
                             f"{run['last_frame']} frames, before an onset of the comparison")

    def values(members):
        return [math.inf if run["onset_frame"] is None else run["onset_frame"]
                for run in members.values()]

    result = {"a": name_a, "b": name_b, **rank_sum_test(values(groups[name_a]),
                                                        values(groups[name_b]))}
    if late_by is not None:
        late = [sum(is_late(run, late_by) for run in groups[name].values())
                for name in (name_a, name_b)]
        result["late"] = fisher_exact_test(late[0], len(groups[name_a]),
                                           late[1], len(groups[name_b]))
    return result


def summary(runs: dict[str, dict], late_by: int | None = None) -> dict[str, dict]:
    out: dict[str, dict] = {}
    for label, run in runs.items():
        out.setdefault(group_name(label), {"labels": []})["labels"].append(label)
    for group in out.values():
        members = [runs[label] for label in group["labels"]]
        started = sorted(run["onset_frame"] for run in members if run["onset_frame"] is not None)
        median = float(statistics.median(started + [math.inf] * (len(members) - len(started))))
        group.update(runs=len(members), arrived=len(started),
                     onset_median_frame=None if math.isinf(median) else median,
                     onset_frames=started,
                     with_slow_phase=sum((run["slow_evaluations"] or 0) > 0 for run in members),
                     without_speed_logs=sum(run["slow_evaluations"] is None for run in members))
        if late_by is not None:
            group["late"] = sum(is_late(run, late_by) for run in members)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("runs", nargs="+", metavar="LABEL=RUN_DIR")
    parser.add_argument("--threshold", type=float, default=0.1)
    parser.add_argument("--slow", type=float, default=0.1)
    parser.add_argument("--horizon", type=int, default=None)
    parser.add_argument("--late-by", type=int, default=None)
    parser.add_argument("--compare", nargs=2, action="append", default=[], metavar=("A", "B"))
    args = parser.parse_args()
    if not 0.0 < args.threshold <= 1.0:
        raise SystemExit(f"--threshold {args.threshold} must be in (0, 1]")
    if not 0.0 < args.slow <= 1.0:
        raise SystemExit(f"--slow {args.slow} must be in (0, 1]")
    if args.horizon is not None and args.horizon <= 0:
        raise SystemExit(f"--horizon {args.horizon} must be a positive frame count")
    if args.late_by is not None and args.late_by <= 0:
        raise SystemExit(f"--late-by {args.late_by} must be a positive frame count")
    if None not in (args.late_by, args.horizon) and args.late_by > args.horizon:
        raise SystemExit(f"--late-by {args.late_by} is past --horizon {args.horizon}")
    pairs = [arg.partition("=") for arg in args.runs]
    bad = [arg for arg, (label, sep, run) in zip(args.runs, pairs) if not (label and sep and run)]
    if bad:
        raise SystemExit(f"{bad}: each run is LABEL=RUN_DIR")
    labels = [label for label, _, _ in pairs]
    if len(set(labels)) != len(labels):
        raise SystemExit(f"repeated labels among {labels}")
    missing = [run for _, _, run in pairs if not Path(run).is_dir()]
    if missing:
        raise SystemExit(f"{missing}: not a folder")
    runs = {label: {"label": label, **onset(Path(run), args.threshold, args.slow, args.horizon)}
            for label, _, run in pairs}
    payload = {"threshold": args.threshold, "slow": args.slow, "horizon": args.horizon,
               "late_by": args.late_by, "runs": runs,
               "groups": summary(runs, args.late_by),
               "comparisons": [compare(runs, a, b, args.late_by) for a, b in args.compare]}
    write_json_atomic(args.out, payload)
    for label, run in runs.items():
        start = "never" if run["onset_frame"] is None else f"{run['onset_frame'] / 1e6:.2f}M"
        lowest = run["lowest_speed_before_onset"]
        print(f"{label:28s} onset {start:>6s} (last {run['last_frame'] / 1e6:.2f}M)  slow "
              f"evaluations {'-' if run['slow_evaluations'] is None else run['slow_evaluations']}"
              f", lowest F8 before onset "
              f"{'-' if lowest is None else f'{lowest:.3f}'}")
    for result in payload["comparisons"]:
        print(f"{result['a']} against {result['b']}: U {result['u']:.1f}, p two-sided "
              f"{result['p_two_sided']:.3f}, p({result['a']} earlier) {result['p_less']:.3f}")
        if "late" in result:
            late = result["late"]
            print(f"  late after {args.late_by} frames: {late['events_a']} of {late['n_a']} "
                  f"against {late['events_b']} of {late['n_b']}, Fisher's p({result['a']} fewer)"
                  f" {late['p_less']:.4f}")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
