"""The final evaluation of training runs that started learning late, against the other runs.

    python launch/late_vs_final.py OUT.json ONSETS.json METRICS.json --pair ONSETS_GROUP=POLICY
        [--pair ...] [--obstacles 6] [--metric F1_arrival_rate]

ONSETS.json: a `launch/learning_onset.py` output made with `--late-by`, which says which runs
were late. METRICS.json: a flock-eval metrics.json or a `launch/merge_seed_reports.py` output.
`--pair A=B` matches the run `A_seed<k>` of ONSETS.json with the policy `B_seed<k>` of
METRICS.json; runs whose policy is missing are listed as not evaluated. For each pair, and pooled
over the pairs: the metric at M = `--obstacles` of the late runs and of the others, and the exact
rank-sum test of the two (`p_less`: the late runs lower).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from learning_onset import is_late

from flock_torchrl.results import SEED_LABEL, read_json, write_json_atomic
from flock_torchrl.stats import rank_sum_test


def split(late: dict[str, float], on_time: dict[str, float]) -> dict:
    """Both groups' values and their rank-sum test (None when a group is empty)."""
    test = rank_sum_test(list(late.values()), list(on_time.values())) if late and on_time else None
    return {"late": late, "on_time": on_time, "test": test}


def late_vs_final(onsets: dict, metrics: dict, pairs: list[tuple[str, str]], obstacles: str,
                  metric: str) -> dict:
    if onsets.get("late_by") is None:
        raise SystemExit("ONSETS.json was made without --late-by: it does not say which runs "
                         "were late")
    groups, pooled_late, pooled_on_time = {}, {}, {}
    for onset_group, policy in pairs:
        if onset_group not in onsets["groups"]:
            raise SystemExit(f"--pair {onset_group}={policy}: no runs {onset_group}_seed<k> in "
                             f"ONSETS.json; groups: {sorted(onsets['groups'])}")
        late, on_time, missing = {}, {}, []
        for label in onsets["groups"][onset_group]["labels"]:
            run, match = onsets["runs"][label], SEED_LABEL.match(label)
            if match is None:
                raise SystemExit(f"--pair {onset_group}={policy}: run {label!r} has no _seed<k> "
                                 f"to match a policy by")
            evaluated = f"{policy}_seed{match['seed']}"
            if evaluated not in metrics:
                missing.append(label)
                continue
            if obstacles not in metrics[evaluated]:
                raise SystemExit(f"{evaluated} has no M = {obstacles}; it has "
                                 f"{sorted(metrics[evaluated], key=int)}")
            value = float(metrics[evaluated][obstacles][metric]["mean"])
            (late if is_late(run, onsets["late_by"]) else on_time)[label] = value
        groups[onset_group] = {"policy": policy, **split(late, on_time),
                               "not_evaluated": sorted(missing)}
        pooled_late.update(late)
        pooled_on_time.update(on_time)
    return {"late_by": onsets["late_by"], "obstacles": int(obstacles), "metric": metric,
            "groups": groups, "pooled": split(pooled_late, pooled_on_time)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("onsets", type=Path)
    parser.add_argument("metrics", type=Path)
    parser.add_argument("--pair", action="append", required=True, metavar="ONSETS_GROUP=POLICY")
    parser.add_argument("--obstacles", type=int, default=6)
    parser.add_argument("--metric", default="F1_arrival_rate")
    args = parser.parse_args()
    pairs = []
    for path in (args.onsets, args.metrics):
        if not path.is_file():
            parser.error(f"{path} is not a file")
    for pair in args.pair:
        onset_group, sep, policy = pair.partition("=")
        if not (sep and onset_group and policy):
            raise SystemExit(f"--pair {pair!r}: expected ONSETS_GROUP=POLICY")
        pairs.append((onset_group, policy))
    result = late_vs_final(read_json(args.onsets),
                           read_json(args.metrics)["metrics"], pairs,
                           str(args.obstacles), args.metric)
    result["command"] = (f"python launch/late_vs_final.py {args.out} {args.onsets} {args.metrics}"
                         + "".join(f" --pair {pair}" for pair in args.pair)
                         + f" --obstacles {args.obstacles} --metric {args.metric}")
    write_json_atomic(args.out, result)
    for name, entry in [*result["groups"].items(), ("pooled", result["pooled"])]:
        late, on_time, test = entry["late"], entry["on_time"], entry["test"]
        line = (f"{name}: {args.metric} at M = {args.obstacles}, late {sorted(late.values())}, "
                f"on time {sorted(on_time.values())}")
        if test is not None:
            line += f", rank-sum p(late lower) {test['p_less']:.4f}"
        print(line)
        if entry.get("not_evaluated"):
            print(f"  not evaluated: {', '.join(entry['not_evaluated'])}")


if __name__ == "__main__":
    main()
