"""Two seed groups compared across several merged reports (one per planned test), on all seeds
and on the seeds that learned.

    python launch/compare_tests.py OUT.json NAME=MERGED.json[:A,B] [...] [--learned-f1 0.5]
        [--learned-at 6] [--obstacles 6 10]

MERGED.json: an OUT.json of `merge_seed_reports.py`. A and B are its seed groups (names without
_seed<k>); without them, the groups of its one `--compare` comparison. A seed has learned when
its F1 at M = `--learned-at` is at least `--learned-f1`. Per test and M of `--obstacles`: each
group's mean F1 over all its seeds and over those that learned, the count of each, and the
merged report's Welch p of A above B. Printed as a markdown table and written to OUT.json.
"""

from __future__ import annotations

import argparse
import shlex
import statistics
import sys
from pathlib import Path

from flock_torchrl.results import read_json, seed_groups, write_json_atomic

F1 = "F1_arrival_rate"


def groups_of(payload: dict, spec: str | None, source: str) -> tuple[str, str]:
    if spec is not None:
        a, _, b = spec.partition(",")
        return a, b
    pairs = [key.split(" vs ") for key in payload.get("comparisons", {}) if " vs " in key]
    if len(pairs) != 1:
        raise SystemExit(f"compare_tests: {source} has {len(pairs)} comparisons "
                         f"({sorted(payload.get('comparisons', {}))}); name the groups as "
                         f"{source}:A,B")
    return pairs[0][0], pairs[0][1]


def summarize(payload: dict, a: str, b: str, obstacles: list[str], learned_f1: float,
              learned_at: str) -> dict:
    metrics, groups = payload["metrics"], seed_groups(payload["metrics"])
    comparison = payload.get("comparisons", {}).get(f"{a} vs {b}", {})
    out = {"groups": [a, b], "by_m": {}}
    for name in (a, b):
        if name not in groups:
            raise SystemExit(f"compare_tests: no seed group {name!r}; groups: {sorted(groups)}")
    reported_m = sorted(metrics[groups[a][0]])
    for m in (learned_at, *obstacles):
        if m not in reported_m:
            raise SystemExit(f"compare_tests: no M = {m!r} in the report; it has {reported_m}")

    def mean_f1(labels: list[str], m: str) -> float | None:
        return statistics.mean(metrics[label][m][F1]["mean"] for label in labels) \
            if labels else None

    learned = {name: [label for label in groups[name]
                      if metrics[label][learned_at][F1]["mean"] >= learned_f1]
               for name in (a, b)}
    out["seeds"] = {name: len(groups[name]) for name in (a, b)}
    out["learned"] = {name: len(learned[name]) for name in (a, b)}
    for m in obstacles:
        row = {}
        for name in (a, b):
            row[name] = {"mean_all": mean_f1(groups[name], m),
                         "mean_learned": mean_f1(learned[name], m)}
        row["p_a_above_b"] = comparison.get(m, {}).get(F1, {}).get("p_greater")
        out["by_m"][m] = row
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("tests", nargs="+", help="NAME=MERGED.json[:A,B]")
    parser.add_argument("--learned-f1", type=float, default=0.5)
    parser.add_argument("--learned-at", default="6")
    parser.add_argument("--obstacles", nargs="+", default=["6", "10"])
    args = parser.parse_args()
    result = {"learned_f1": args.learned_f1, "learned_at": args.learned_at, "tests": {}}
    for spec in args.tests:
        name, sep, rest = spec.partition("=")
        if not sep:
            raise SystemExit(f"compare_tests: {spec!r} is not NAME=MERGED.json[:A,B]")
        path, _, groups = rest.partition(":")
        payload = read_json(Path(path))
        a, b = groups_of(payload, groups or None, path)
        result["tests"][name] = {"source": path, **summarize(
            payload, a, b, args.obstacles, args.learned_f1, args.learned_at)}
    result["command"] = "python launch/compare_tests.py " + shlex.join(sys.argv[1:])
    write_json_atomic(args.out, result)
    header = "| test | seeds learned (A, B) |" + "".join(
        f" M={m}: A / B, all | learned | p (A > B) |" for m in args.obstacles)
    print(header)
    print("|---|---|" + "---|---|---|" * len(args.obstacles))
    for name, test in result["tests"].items():
        a, b = test["groups"]
        cells = [", ".join(f"{test['learned'][g]}/{test['seeds'][g]}" for g in (a, b))]
        for m in args.obstacles:
            row = test["by_m"][m]
            p = row["p_a_above_b"]
            cells += [f"{row[a]['mean_all']:.3f} / {row[b]['mean_all']:.3f}",
                      " / ".join("none" if row[g]["mean_learned"] is None
                                 else f"{row[g]['mean_learned']:.3f}" for g in (a, b)),
                      "" if p is None else f"{p:.2f}"]
        print(f"| {name} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
