"""Mean and 95 % interval over seeds of the policies of several flock-eval metrics.json files.

    python launch/merge_seed_reports.py OUT.json METRICS.json [...] [--compare A B]
        [--against A POLICY] [--threshold A METRIC VALUE] [--drop LABEL]
        [--substitute LABEL=REPLACEMENT]

METRICS.json: a flock-eval metrics.json, or an OUT.json of this script.

The files must come from the same protocol (layout seed, episodes, N, obstacle counts, task):
then a seed evaluated in a later run joins the seeds of an earlier one. Labels `<name>_seed<k>`
are grouped as flock-eval groups them (`report.over_seeds`). A label in two files must have the
same metrics in both (a baseline such as apf_tight evaluated again checks that the layouts were
the same); otherwise it is refused. `--compare A B` (repeatable) adds, per M and metric, Welch's
t-test of seed group A against seed group B, each seed's mean one sample; `--against A POLICY`
(repeatable) the one-sample t-test of seed group A's means against the mean of a fixed policy
such as apf_tight; `--threshold A METRIC VALUE` (repeatable) the one-sample t-test of seed
group A's means of METRIC (e.g. F1_arrival_rate) against VALUE, with p of above and of below;
`--drop LABEL` (repeatable) leaves a policy out; `--substitute
LABEL=REPLACEMENT` (repeatable) puts REPLACEMENT's metrics in LABEL's place, in LABEL's seed
group, and leaves REPLACEMENT out (a rule applied afterwards, such as a restarted run standing in
for the run it restarted; recorded under "substituted").
"""

from __future__ import annotations

import argparse
import functools
import math
from pathlib import Path

from flock_torchrl.results import (compare_seed_groups, eval_protocol, over_seeds,
                                   read_json, seed_group_above_policy,
                                   seed_group_against_value, write_json_atomic)


def merge(paths: list[Path], drop: tuple[str, ...] = (),
          substitute: dict[str, str] | None = None) -> dict:
    """The protocol, every policy's per-M metrics and the over-seeds summary of `paths`, without
    the labels in `drop`, and with `substitute`'s replacements' metrics under its labels."""
    payloads = [read_json(path) for path in paths]
    protocol = eval_protocol(payloads[0])
    results: dict = {}
    for path, payload in zip(paths, payloads):
        other = eval_protocol(payload)
        if other != protocol:
            raise SystemExit(f"{path}: protocol {other} differs from {paths[0]}'s {protocol}")
        for label, per_m in payload["metrics"].items():
            if label in results and results[label] != per_m:
                raise SystemExit(f"{path}: policy label {label!r} is in an earlier file with "
                                 f"other metrics")
            results[label] = per_m
    missing = [label for label in drop if label not in results]
    if missing:
        raise SystemExit(f"--drop {missing}: no such policy label; labels: {sorted(results)}")
    results = {label: per_m for label, per_m in results.items() if label not in drop}
    substitute = substitute or {}
    unknown = [name for pair in substitute.items() for name in pair if name not in results]
    if unknown:
        raise SystemExit(f"--substitute {unknown}: no such policy label; labels: "
                         f"{sorted(results)}")
    for label, replacement in substitute.items():
        results[label] = results.pop(replacement)
    merged = {"protocol": protocol, "metrics": results, "over_seeds": over_seeds(results)}
    if substitute:
        merged["substituted"] = dict(substitute)
    return merged


def label_pair(text: str, form: str = "A=B") -> tuple[str, str]:
    """`A=B` as two different policy labels (an argparse type)."""
    a, sep, b = text.partition("=")
    if not sep or not a or not b or a == b:
        raise argparse.ArgumentTypeError(f"{text!r} is not {form} with two labels")
    return a, b


def metrics_parser(doc: str) -> argparse.ArgumentParser:
    """A parser of `OUT.json METRICS.json [...]` described by `doc`'s first line."""
    parser = argparse.ArgumentParser(description=doc.split("\n")[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("metrics", type=Path, nargs="+")
    return parser


def parse_metrics_args(parser: argparse.ArgumentParser) -> argparse.Namespace:
    args = parser.parse_args()
    for path in args.metrics:
        if not path.is_file():
            parser.error(f"{path} is not a file")
    return args


def main() -> None:
    parser = metrics_parser(__doc__)
    parser.add_argument("--compare", nargs=2, action="append", default=[], metavar=("A", "B"),
                        help="Welch's t-test of seed group A against B (names without _seed<k>)")
    parser.add_argument("--against", nargs=2, action="append", default=[],
                        metavar=("A", "POLICY"),
                        help="one-sample t-test of seed group A against the fixed policy POLICY")
    parser.add_argument("--threshold", nargs=3, action="append", default=[],
                        metavar=("A", "METRIC", "VALUE"),
                        help="one-sample t-test of seed group A's METRIC against VALUE")
    parser.add_argument("--drop", action="append", default=[], metavar="LABEL",
                        help="leave this policy label out (e.g. a failed seed reported apart)")
    parser.add_argument("--substitute", type=functools.partial(label_pair,
                                                             form="LABEL=REPLACEMENT"),
                        action="append", default=[],
                        metavar="LABEL=REPLACEMENT",
                        help="REPLACEMENT's metrics stand in for LABEL's (REPLACEMENT left out)")
    args = parse_metrics_args(parser)
    try:
        thresholds = [(a, metric, float(value)) for a, metric, value in args.threshold]
    except ValueError as error:
        parser.error(f"--threshold: {error}")
    for a, metric, value in thresholds:
        if not math.isfinite(value):
            parser.error(f"--threshold {a} {metric} {value}: the value must be finite")
    labels = [label for pair in args.substitute for label in pair]
    if len(set(labels)) != len(labels):
        parser.error(f"--substitute uses a label twice: {args.substitute}")
    merged = merge(args.metrics, tuple(args.drop), dict(args.substitute))
    against_values = {f"{a} {metric} against {value}": (a, metric, value)
                      for a, metric, value in thresholds}
    try:
        merged["comparisons"] = {f"{a} vs {b}": compare_seed_groups(merged["metrics"], a, b)
                                 for a, b in args.compare}
        merged["comparisons"].update({
            f"{a} above {policy}": seed_group_above_policy(merged["metrics"], a, policy)
            for a, policy in args.against})
        merged["comparisons"].update({
            name: seed_group_against_value(merged["metrics"], *test)
            for name, test in against_values.items()})
    except ValueError as error:
        parser.error(str(error))
    merged["command"] = ("python launch/merge_seed_reports.py "
                         + " ".join(str(p) for p in [args.out, *args.metrics])
                         + "".join(f" --compare {a} {b}" for a, b in args.compare)
                         + "".join(f" --against {a} {p}" for a, p in args.against)
                         + "".join(f" --threshold {a} {m} {v}" for a, m, v in args.threshold)
                         + "".join(f" --drop {label}" for label in args.drop)
                         + "".join(f" --substitute {a}={b}" for a, b in args.substitute))
    write_json_atomic(args.out, merged)
    for name, per_m in merged["over_seeds"].items():
        print(name, " ".join(f"M={m}: {v['F1_arrival_rate']['mean']:.3f} ± "
                             f"{v['F1_arrival_rate']['ci95']:.3f}" for m, v in per_m.items()))
    for name, per_m in merged["comparisons"].items():
        if name in against_values:
            metric = against_values[name][1]
            print(f"{metric}, {name}:", " ".join(
                f"M={m}: {v[metric]['difference']:+.4f} (p above {v[metric]['p_greater']:.4f}, "
                f"below {v[metric]['p_less']:.4f})" for m, v in per_m.items() if metric in v))
            continue
        print(f"F1, {name}:", " ".join(
            f"M={m}: {v['F1_arrival_rate']['difference']:+.3f} "
            f"(p of A > B {v['F1_arrival_rate']['p_greater']:.3f})"
            for m, v in per_m.items() if "F1_arrival_rate" in v))


if __name__ == "__main__":
    main()
