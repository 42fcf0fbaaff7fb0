"""Mean and 95 % interval over seeds of the policies of several flock-eval metrics.json files.

    python launch/merge_seed_reports.py OUT.json METRICS.json [METRICS.json ...]

The files must come from the same protocol (layout seed, episodes, N, obstacle counts, task):
then a seed evaluated in a later run joins the seeds of an earlier one. Labels `<name>_seed<k>`
are grouped as flock-eval groups them (`report.over_seeds`). A label in two files must have the
same metrics in both (a baseline such as apf_tight evaluated again checks that the layouts were
the same); otherwise it is refused.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from flock_torchrl.evaluate import write_json_atomic
from flock_torchrl.report import over_seeds

PROTOCOL_KEYS = ("seed", "episodes", "n_agents", "n_obstacles", "task")


def merge(paths: list[Path]) -> dict:
    """The protocol, every policy's per-M metrics and the over-seeds summary of `paths`."""
    payloads = [json.loads(path.read_text()) for path in paths]
    protocol = {k: payloads[0]["config"].get(k) for k in PROTOCOL_KEYS}
    results: dict = {}
    for path, payload in zip(paths, payloads):
        other = {k: payload["config"].get(k) for k in PROTOCOL_KEYS}
        if other != protocol:
            raise SystemExit(f"{path}: protocol {other} differs from {paths[0]}'s {protocol}")
        for label, per_m in payload["metrics"].items():
            if label in results and results[label] != per_m:
                raise SystemExit(f"{path}: policy label {label!r} is in an earlier file with "
                                 f"other metrics")
            results[label] = per_m
    return {"protocol": protocol, "metrics": results, "over_seeds": over_seeds(results)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("metrics", type=Path, nargs="+")
    args = parser.parse_args()
    for path in args.metrics:
        if not path.is_file():
            parser.error(f"{path} is not a file")
    merged = merge(args.metrics)
    merged["command"] = ("python launch/merge_seed_reports.py "
                         + " ".join(str(p) for p in [args.out, *args.metrics]))
    write_json_atomic(args.out, merged)
    for name, per_m in merged["over_seeds"].items():
        print(name, " ".join(f"M={m}: {v['F1_arrival_rate']['mean']:.3f} ± "
                             f"{v['F1_arrival_rate']['ci95']:.3f}" for m, v in per_m.items()))


if __name__ == "__main__":
    main()
