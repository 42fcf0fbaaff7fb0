"""The algorithms table of docs/algorithms.md from `flock-eval` outputs of the same protocol: F1
at each M (mean over seeds, +- the 95 % t interval over seeds at M = 6 and 10), F3 and F7 at
M = 6, for every algorithm with several seeds (policies labelled `<name>_seed<k>`, in any of the
folders) and the single policies of `--policies`, as markdown.

    python launch/algos_table.py EVAL_DIR [EVAL_DIR ...] [--policies apf_tight apf_spread]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from flock_torchrl.results import over_seeds, read_json


def rows(eval_dirs: list[str], singles: list[str]) -> list[tuple[str, dict, bool]]:
    """Over-seed rows of every `<name>_seed<k>` policy across the folders (report.over_seeds:
    the mean of the seed means and its t interval), then the single policies asked for."""
    results, protocol = {}, None
    for folder in eval_dirs:
        saved = read_json(Path(folder) / "metrics.json")
        cfg = {k: saved["config"][k] for k in ("episodes", "seed", "n_agents", "task")}
        if protocol not in (None, cfg):
            raise SystemExit(f"{folder}: evaluated with {cfg}, the others with {protocol}")
        protocol = cfg
        for label, by_m in saved["metrics"].items():
            results.setdefault(label, by_m)  # the first folder naming a policy gives it
    return ([(name, by_m, True) for name, by_m in over_seeds(results).items()]
            + [(name, results[name], False) for name in singles if name in results])


def cell(metric: dict, ci: bool) -> str:
    return f"{metric['mean']:.3f}" + (f" ± {metric['ci95']:.3f}" if ci else "")


def table(eval_dirs: list[str], singles: list[str]) -> str:
    found = rows(eval_dirs, singles)
    ms = sorted({int(m) for _, by_m, _ in found for m in by_m})
    lines = ["| policy | " + " | ".join(f"F1 M={m}" for m in ms) + " | F3 M=6 | F7 M=6 |",
             "|---|" + "---|" * (len(ms) + 2)]
    for name, by_m, several_seeds in found:
        f1 = [cell(by_m[str(m)]["F1_arrival_rate"], several_seeds and m in (6, 10))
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
