"""Seed groups tested in stages: each stage's one-sided p, combined by the inverse-normal rule.

    python launch/two_stage_test.py OUT.json --stage S1.json --stage S2.json [...]
        --sizes N1 N2 [...] [--compare A B] [--against A POLICY] [--metric F1_arrival_rate]
        [--alpha 0.05]

S_k.json: a flock-eval metrics.json or a launch/merge_seed_reports.py output holding stage k's
seeds (labels `<name>_seed<k>`); all stages must share the protocol, and no seed label may be in
two stages. `--sizes`: the seeds per stage planned before the stage's data (the weights
sqrt(n_k / sum n) come from them, not from the seeds found). Per M: `--compare A B` is Welch's
one-sided test of group A's seed means above group B's; `--against A POLICY` is the one-sample
test of group A's seed means above the fixed policy's mean (a controller such as apf_tight, which
must have the same value in every stage). A comparison "holds at every M" when the combined p is
below `--alpha` at each M (an intersection-union test).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from flock_torchrl.results import (compare_seed_groups, eval_protocol, read_json,
                                   seed_group_above_policy, seed_groups, write_json_atomic)
from flock_torchrl.stats import inverse_normal_combination


def stage_p_values(results: dict, kind: str, a: str, b: str, metric: str,
                   where: str) -> dict[str, dict]:
    """Per M, the stage's one-sided test of group `a` above `b` (a group for kind "compare",
    a fixed policy label for kind "against")."""
    try:
        per_m = (compare_seed_groups(results, a, b, metrics=(metric,)) if kind == "compare"
                 else seed_group_above_policy(results, a, b, metrics=(metric,)))
    except ValueError as error:
        raise SystemExit(f"{where}: {error}") from error
    untested = [m for m, tests in per_m.items() if metric not in tests]
    if untested:
        raise SystemExit(f"{where}: {metric} of {a!r} against {b!r} has no test at M = "
                         f"{untested} (a missing value, or constant seeds)")
    return {m: tests[metric] for m, tests in per_m.items()}


def two_stage(stages: list[dict], sizes: list[float], tests: list[tuple[str, str, str]],
              metric: str, alpha: float, names: list[str]) -> dict:
    """Every test of `tests` ((kind, A, B)) per stage and combined; see the module docstring."""
    protocol = eval_protocol(stages[0])
    for name, payload in zip(names, stages):
        if eval_protocol(payload) != protocol:
            raise SystemExit(f"{name}: protocol {eval_protocol(payload)} differs from "
                             f"{names[0]}'s {protocol}")
    out = {}
    for kind, a, b in tests:
        groups = [a, b] if kind == "compare" else [a]
        seen: dict[str, str] = {}
        for name, payload in zip(names, stages):
            for group in groups:
                for label in seed_groups(payload["metrics"]).get(group, []):
                    if label in seen:
                        raise SystemExit(f"{label} is in stage {seen[label]} and in {name}: the "
                                         f"stages must hold different seeds")
                    seen[label] = name
        per_stage = [stage_p_values(payload["metrics"], kind, a, b, metric, name)
                     for name, payload in zip(names, stages)]
        if kind == "against":
            references = {m: {s[m]["reference"] for s in per_stage} for m in per_stage[0]}
            differing = {m: sorted(r) for m, r in references.items() if len(r) > 1}
            if differing:
                raise SystemExit(f"{b}'s {metric} differs between the stages {differing}: not "
                                 f"the same protocol layouts")
        per_m = {}
        for m in per_stage[0]:
            combined = inverse_normal_combination([s[m]["p_greater"] for s in per_stage], sizes)
            per_m[m] = {"stages": [s[m] for s in per_stage], "z": combined["z"],
                        "p": combined["p"], "weights": combined["weights"]}
        out[f"{a} {'vs' if kind == 'compare' else 'above'} {b}"] = {
            "kind": kind, "per_m": per_m,
            "holds_at_every_m": all(v["p"] < alpha for v in per_m.values())}
    return {"protocol": protocol, "metric": metric, "alpha": alpha, "planned_sizes": sizes,
            "stages": names, "tests": out}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("--stage", type=Path, action="append", required=True)
    parser.add_argument("--sizes", type=float, nargs="+", required=True)
    parser.add_argument("--compare", nargs=2, action="append", default=[], metavar=("A", "B"))
    parser.add_argument("--against", nargs=2, action="append", default=[], metavar=("A", "POLICY"))
    parser.add_argument("--metric", default="F1_arrival_rate")
    parser.add_argument("--alpha", type=float, default=0.05)
    args = parser.parse_args()
    if len(args.stage) < 2:
        parser.error(f"--stage: give two or more stages, got {len(args.stage)}")
    if len(args.sizes) != len(args.stage):
        parser.error(f"--sizes {args.sizes}: one planned size per --stage ({len(args.stage)})")
    if not 0.0 < args.alpha < 1.0:
        parser.error(f"--alpha {args.alpha} must be in (0, 1)")
    if not args.compare and not args.against:
        parser.error("give at least one --compare A B or --against A POLICY")
    for path in args.stage:
        if not path.is_file():
            parser.error(f"--stage {path} is not a file")
    stages = [read_json(path) for path in args.stage]
    tests = ([("compare", a, b) for a, b in args.compare]
             + [("against", a, b) for a, b in args.against])
    try:
        result = two_stage(stages, args.sizes, tests, args.metric, args.alpha,
                           [str(p) for p in args.stage])
    except ValueError as error:
        parser.error(str(error))
    result["command"] = ("python launch/two_stage_test.py " + str(args.out)
                         + "".join(f" --stage {p}" for p in args.stage)
                         + " --sizes " + " ".join(f"{n:g}" for n in args.sizes)
                         + "".join(f" --compare {a} {b}" for a, b in args.compare)
                         + "".join(f" --against {a} {b}" for a, b in args.against)
                         + f" --metric {args.metric} --alpha {args.alpha:g}")
    write_json_atomic(args.out, result)
    for name, test in result["tests"].items():
        per_m = []
        for m, v in test["per_m"].items():
            stage_p = "/".join(f"{s['p_greater']:.3f}" for s in v["stages"])
            per_m.append(f"M={m}: stage p {stage_p} -> {v['p']:.3f}")
        print(f"{args.metric}, {name}:", " ".join(per_m),
              f"| holds at every M: {test['holds_at_every_m']}")


if __name__ == "__main__":
    main()
