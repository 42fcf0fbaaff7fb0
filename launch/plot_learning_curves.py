"""Plot a periodic-evaluation metric of training runs against frames and training time.

    python launch/plot_learning_curves.py OUT.png [--metric=eval/F8_normalized_velocity] LABEL=RUN_DIR[@SCALAR] [...]

The metric is a scalar the run logged (default: eval/F1_arrival_rate); RUN_DIR@SCALAR plots
another scalar of that run (eval_online/F1_arrival_rate: the online actor beside an average).
"""

import sys
from pathlib import Path

from flock_torchrl.report import plot_learning_curves, read_scalar

if __name__ == "__main__":
    args = sys.argv[2:]
    metric = "eval/F1_arrival_rate"
    if args and args[0].startswith("--metric="):
        metric = args.pop(0).split("=", 1)[1]
    if not args or any("=" not in arg for arg in args):
        sys.exit(__doc__)
    runs = {}
    for label, run in (arg.split("=", 1) for arg in args):
        folder, _, scalar = run.partition("@")
        if not read_scalar(Path(folder), scalar or metric):
            sys.exit(f"{label}={run}: {folder} has no logged {scalar or metric}")
        runs[label] = (Path(folder), scalar) if scalar else Path(folder)
    plot_learning_curves(runs, Path(sys.argv[1]), metric)
