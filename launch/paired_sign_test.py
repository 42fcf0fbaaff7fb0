"""The exact one-sided sign test of paired policies: does A beat its partner B more often than
a coin would?

    python launch/paired_sign_test.py OUT.json METRICS.json [...] --pair A=B [--pair ...]
        [--metric F1_arrival_rate]

METRICS.json: flock-eval metrics.json files or `launch/merge_seed_reports.py` outputs of one
protocol (merged as that script merges them). `--pair A=B` pairs policy label A with label B,
for example a restarted run with the same run trained on. Per M: each pair's values, the wins
(A > B; a tie counts against A), the mean difference A - B, and `p_greater`, the binomial
probability of at least that many wins out of the pairs at one half
(`scipy.stats.binomtest`).
"""

from __future__ import annotations

from merge_seed_reports import label_pair, merge, metrics_parser, parse_metrics_args
from scipy.stats import binomtest

from flock_torchrl.results import write_json_atomic


def sign_test(metrics: dict, pairs: list[tuple[str, str]], metric: str) -> dict:
    unknown = sorted({label for pair in pairs for label in pair} - set(metrics))
    if unknown:
        raise SystemExit(f"--pair labels {unknown} are not in METRICS.json; labels: "
                         f"{sorted(metrics)}")
    per_m = {}
    for m in metrics[pairs[0][0]]:
        values = [(metrics[a][m][metric]["mean"], metrics[b][m][metric]["mean"])
                  for a, b in pairs]
        wins = sum(a > b for a, b in values)
        per_m[m] = {"pairs": {f"{a}={b}": {"a": va, "b": vb}
                              for (a, b), (va, vb) in zip(pairs, values)},
                    "wins": wins, "n": len(pairs),
                    "mean_difference": sum(a - b for a, b in values) / len(values),
                    "p_greater": binomtest(wins, len(pairs), 0.5, alternative="greater").pvalue}
    return per_m


def main() -> None:
    parser = metrics_parser(__doc__)
    parser.add_argument("--pair", type=label_pair, action="append", required=True, metavar="A=B")
    parser.add_argument("--metric", default="F1_arrival_rate")
    args = parse_metrics_args(parser)
    merged = merge(args.metrics)
    metrics = merged["metrics"]
    first = next(iter(metrics.values()))
    if args.metric not in next(iter(first.values())):
        parser.error(f"--metric {args.metric!r} is not a metric of METRICS.json")
    result = {"protocol": merged["protocol"], "metric": args.metric,
              "per_m": sign_test(metrics, args.pair, args.metric),
              "command": ("python launch/paired_sign_test.py "
                          + " ".join(str(p) for p in [args.out, *args.metrics])
                          + "".join(f" --pair {a}={b}" for a, b in args.pair)
                          + f" --metric {args.metric}")}
    write_json_atomic(args.out, result)
    for m, row in result["per_m"].items():
        print(f"M={m}: {row['wins']} of {row['n']} pairs A > B, mean A - B "
              f"{row['mean_difference']:+.3f}, p {row['p_greater']:.4f}")


if __name__ == "__main__":
    main()
