"""The algorithms table of docs/algorithms.md from `flock-eval` outputs: F1 at each M (mean over
seeds, +- the 95 % t interval over seeds where there are several), F3 and F7 at M = 6, for every
over-seed row and every single policy (`--policies` to choose), as markdown.

    python launch/algos_table.py EVAL_DIR [EVAL_DIR ...] [--policies apf_tight apf_spread]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def rows(eval_dirs: list[str], singles: list[str]) -> list[tuple[str, dict]]:
    out = []
    for folder in eval_dirs:
        saved = json.loads((Path(folder) / "metrics.json").read_text())
        out += list(saved.get("over_seeds", {}).items())
        out += [(name, saved["metrics"][name]) for name in singles if name in saved["metrics"]]
    seen, unique = set(), []
    for name, by_m in out:  # the first folder naming a row gives it
        if name not in seen:
            seen.add(name)
            unique.append((name, by_m))
    return unique


def cell(metric: dict, ci: bool) -> str:
    return f"{metric['mean']:.3f}" + (f" ± {metric['ci95']:.3f}" if ci else "")


def table(eval_dirs: list[str], singles: list[str]) -> str:
    found = rows(eval_dirs, singles)
    ms = sorted({int(m) for _, by_m in found for m in by_m})
    lines = ["| policy | " + " | ".join(f"F1 M={m}" for m in ms) + " | F3 M=6 | F7 M=6 |",
             "|---|" + "---|" * (len(ms) + 2)]
    for name, by_m in found:
        over_seeds = "seeds" in name
        f1 = [cell(by_m[str(m)]["F1_arrival_rate"], over_seeds and m in (6, 10))
              if str(m) in by_m else "-" for m in ms]
        at6 = by_m.get("6")
        extra = [cell(at6[k], False) if at6 else "-"
                 for k in ("F3_collision_rate", "F7_neighbour_distance")]
        lines.append(f"| {name} | " + " | ".join(f1 + extra) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("eval_dirs", nargs="+")
    parser.add_argument("--policies", nargs="*", default=["apf_tight", "apf_spread"])
    args = parser.parse_args()
    print(table(args.eval_dirs, args.policies))


if __name__ == "__main__":
    main()
