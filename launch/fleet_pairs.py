"""Two variants of sim-to-real reports on the same fleet flights, layout by layout.

    python launch/fleet_pairs.py OUT.json REPORT_DIR [...] --pair A=B [--pair ...]

Every REPORT_DIR holds a `twin.report` run's report.json; variants are found by name across
them, and a variant in several reports on other layouts is pooled over them (the same layout
twice is refused). A pair is compared at each link setting both flew on the same layouts (the
reports' `layout_seed` and `layouts`, links seeded by the layout): per layout the fleet's F1 of
A minus B, the wins, losses and ties of A, the mean difference, and Wilcoxon's signed-rank p that
A arrives more (one-sided; ties dropped).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from scipy.stats import wilcoxon

from flock_torchrl.results import read_json, write_json_atomic


def variants_of(report_dirs: list[str]) -> dict[str, dict]:
    """name -> {reports, cells: {(latency, loss): {layout seed: fleet F1}}}."""
    found = {}
    for folder in report_dirs:
        report = read_json(Path(folder) / "report.json")
        seeds = range(report["config"]["layout_seed"],
                      report["config"]["layout_seed"] + report["config"]["layouts"])
        for name, entry in report["variants"].items():
            variant = found.setdefault(name, {"reports": [], "cells": {}})
            variant["reports"].append(folder)
            for flight in entry["fleet"]:
                cell = variant["cells"].setdefault((flight["latency_s"], flight["loss"]), {})
                twice = sorted(set(cell) & set(seeds))
                if twice:
                    raise SystemExit(f"variant {name!r} flew layouts {twice[0]}..{twice[-1]} at "
                                     f"{flight['latency_s']} s, {flight['loss']} loss in more "
                                     f"than one report ({folder})")
                cell.update(zip(seeds, flight["per_layout_F1"]))
    return found


def compare(a: dict, b: dict) -> list[dict]:
    rows = []
    for cell in sorted(set(a["cells"]) & set(b["cells"])):
        if set(a["cells"][cell]) != set(b["cells"][cell]):
            raise SystemExit(f"the pair flew different layouts at {cell[0]} s, {cell[1]} loss: "
                             f"{_ranges(a['cells'][cell])} and {_ranges(b['cells'][cell])}")
        layouts = sorted(a["cells"][cell])
        diffs = [a["cells"][cell][k] - b["cells"][cell][k] for k in layouts]
        nonzero = [d for d in diffs if d != 0]
        rows.append({"latency_s": cell[0], "loss": cell[1], "layouts": len(diffs),
                     "layout_seeds": _ranges(layouts),
                     "mean_A": sum(a["cells"][cell].values()) / len(diffs),
                     "mean_B": sum(b["cells"][cell].values()) / len(diffs),
                     "mean_difference": sum(diffs) / len(diffs),
                     "wins": sum(d > 0 for d in diffs), "losses": sum(d < 0 for d in diffs),
                     "ties": len(diffs) - len(nonzero),
                     "p_greater": (float(wilcoxon(nonzero, alternative="greater").pvalue)
                                   if nonzero else None)})
    return rows


def _ranges(seeds) -> str:
    """Layout seeds as runs of consecutive seeds: '700000-700015, 700032-700047'."""
    runs, ordered = [], sorted(seeds)
    for seed in ordered:
        if runs and seed == runs[-1][1] + 1:
            runs[-1][1] = seed
        else:
            runs.append([seed, seed])
    return ", ".join(f"{lo}-{hi}" if hi > lo else f"{lo}" for lo, hi in runs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out")
    parser.add_argument("reports", nargs="+")
    parser.add_argument("--pair", action="append", required=True, help="A=B")
    args = parser.parse_args()
    variants = variants_of(args.reports)
    result = {"command": "python launch/fleet_pairs.py " + " ".join(
        [args.out, *args.reports, *(f"--pair {p}" for p in args.pair)]), "pairs": {}}
    for pair in args.pair:
        a, _, b = pair.partition("=")
        if not a or not b:
            raise SystemExit(f"--pair {pair!r} is not A=B")
        missing = [n for n in (a, b) if n not in variants]
        if missing:
            raise SystemExit(f"--pair {pair}: {missing} not in the reports; variants: "
                             f"{sorted(variants)}")
        result["pairs"][pair] = compare(variants[a], variants[b])
        for row in result["pairs"][pair]:
            p = "-" if row["p_greater"] is None else f"{row['p_greater']:.3f}"
            print(f"{pair} at {row['latency_s'] * 1e3:.0f} ms, {row['loss']:.0%}: "
                  f"{row['mean_A']:.3f} - {row['mean_B']:.3f} = {row['mean_difference']:+.3f} "
                  f"over {row['layouts']} layouts, "
                  f"{row['wins']}-{row['losses']}-{row['ties']}, p {p}")
    write_json_atomic(args.out, result)


if __name__ == "__main__":
    main()
