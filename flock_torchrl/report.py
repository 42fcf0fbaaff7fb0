"""The evaluation report: markdown tables and figures from metrics and trajectories."""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.patches import Circle  # noqa: E402
from tensordict import TensorDictBase  # noqa: E402

from flock_torchrl.results import METRIC_LABELS, METRIC_NAMES  # noqa: E402

STATUS_MARKERS = {0: ("o", "tab:orange"), 1: ("*", "tab:green"), 2: ("x", "tab:red")}


def _fmt(entry: dict | None, digits: int = 3) -> str:
    if not entry or entry.get("mean") is None or _isnan(entry["mean"]):
        return "n/a"
    ci = entry.get("ci95")
    ci_text = "" if ci is None or _isnan(ci) else f" ± {ci:.{digits}f}"
    return f"{entry['mean']:.{digits}f}{ci_text}"


def _isnan(value) -> bool:
    return isinstance(value, float) and math.isnan(value)


def metrics_table(results: dict[str, dict[str, dict]], n_obstacles: str) -> str:
    """A markdown table: one row per policy, one column per metric, at obstacle count M."""
    header = "| policy | " + " | ".join(METRIC_LABELS[m] for m in METRIC_NAMES) + " |"
    rule = "|---" * (len(METRIC_NAMES) + 1) + "|"
    rows = [header, rule]
    for policy, per_m in results.items():
        metrics = per_m.get(n_obstacles, {})
        rows.append(f"| {policy} | " + " | ".join(_fmt(metrics.get(m)) for m in METRIC_NAMES)
                    + " |")
    return "\n".join(rows)


def write_report(payload: dict, path: Path) -> None:
    """report.md: the settings, then one table per obstacle count (mean ± 95 % CI over episodes)."""
    cfg, results = payload["config"], payload["metrics"]
    lines = ["# flock-eval report", "",
             f"{cfg['episodes']} episodes per policy and M, N = {cfg['n_agents']}, layout seed "
             f"base {cfg['seed']}, crashes on. Each cell: mean ± half-width of the 95 % "
             f"confidence interval over episodes (F5, F6 over episodes with an arrival).", "",
             "Figures: `metrics_vs_obstacles.png` (every metric against M), "
             "`scene_trajectories.png` (one fixed scene, every policy).", ""]
    seeds = payload.get("over_seeds") or {}
    if seeds:
        lines += ["Rows marked `(k seeds)`: mean over the seeds of each seed's mean, ± the 95 % "
                  "interval over seeds.", ""]
    for m in cfg["n_obstacles"]:
        lines += [f"## M = {m} obstacles", "", metrics_table({**seeds, **results}, str(m)), ""]
        missing = {p: r[str(m)].get("episodes_without_arrival") for p, r in results.items()
                   if str(m) in r}
        lines += ["Episodes without arrival (left out of F5, F6): "
                  + ", ".join(f"{p} {n}" for p, n in missing.items()), ""]
    path.write_text("\n".join(lines))


def plot_metrics_vs_obstacles(results: dict[str, dict[str, dict]], path: Path) -> None:
    """One panel per metric against M, one line per policy, 95 % CI as error bars."""
    cols = 3
    rows = math.ceil(len(METRIC_NAMES) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.2 * rows), squeeze=False)
    for ax, metric in zip(axes.flat, METRIC_NAMES):
        for index, (policy, per_m) in enumerate(results.items()):
            ms = sorted(per_m, key=int)
            points = [(int(m), per_m[m][metric]) for m in ms
                      if per_m[m][metric].get("mean") is not None
                      and not _isnan(per_m[m][metric]["mean"])]
            if not points:
                continue
            xs = [m for m, _ in points]
            ys = [e["mean"] for _, e in points]
            err = [0.0 if e.get("ci95") is None or _isnan(e["ci95"]) else e["ci95"]
                   for _, e in points]
            ax.errorbar(xs, ys, yerr=err, marker="o", capsize=3, label=policy, color=f"C{index}")
        ax.set_title(METRIC_LABELS[metric], fontsize=10)
        ax.set_xlabel("obstacles M")
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(METRIC_NAMES):]:
        ax.axis("off")
    handles, labels = axes.flat[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 6))
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_scene_trajectories(trajectories: dict[str, TensorDictBase], path: Path) -> None:
    """The paths of every UAV of one scene (`[1, T + 1]` trajectories), one panel per policy."""
    cols = min(3, len(trajectories))
    rows = math.ceil(len(trajectories) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.5 * cols, 4.5 * rows), squeeze=False)
    for ax, (policy, traj) in zip(axes.flat, trajectories.items()):
        traj = traj[0]
        for centre, radius in zip(traj["obstacle_pos"][0].tolist(),
                                  traj["obstacle_radius"][0].tolist()):
            ax.add_patch(Circle(centre, radius, color="0.6"))
        ax.add_patch(Circle(traj["target_pos"][0].tolist(), 0.15, color="tab:green", alpha=0.25))
        pos = traj["agents", "pos"]
        final_status = traj["agents", "status"][-1]
        for i in range(pos.shape[1]):
            ax.plot(pos[:, i, 0], pos[:, i, 1], lw=1)
            marker, colour = STATUS_MARKERS[int(final_status[i])]
            ax.plot(pos[-1, i, 0], pos[-1, i, 1], marker=marker, color=colour, ms=8)
        arrived = int((final_status == 1).sum())
        ax.set_title(f"{policy}: {arrived}/{pos.shape[1]} arrived", fontsize=10)
        ax.set_xlim(-1, 1)
        ax.set_ylim(-1, 1)
        ax.set_aspect("equal")
    for ax in list(axes.flat)[len(trajectories):]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def read_scalar(run_dir: Path, name: str) -> list[tuple[int, float]]:
    """(frames, value) rows of a CSV-logged scalar of a training run."""
    path = Path(run_dir) / "logs" / "train" / "scalars" / f"{name}.csv"
    if not path.exists():
        return []
    rows = [line.split(",") for line in path.read_text().splitlines() if line.strip()]
    return [(int(float(step)), float(value)) for step, value in rows]


def plot_learning_curves(runs: dict[str, Path | tuple[Path, str]], path: Path,
                         metric: str = "eval/F1_arrival_rate") -> None:
    """The periodic evaluation's `metric` of each run against frames and against training time;
    a run given as (folder, scalar) plots that scalar instead (e.g. `eval_online/...`)."""
    fig, (by_frames, by_time) = plt.subplots(1, 2, figsize=(11, 3.8))
    for index, (label, run) in enumerate(runs.items()):
        run_dir, scalar = run if isinstance(run, tuple) else (run, metric)
        curve = read_scalar(run_dir, scalar)
        if not curve:
            continue
        seconds = dict(read_scalar(run_dir, "train_seconds"))
        frames, values = zip(*curve)
        style = {"color": f"C{index % 10}", "linestyle": ("-", "--", ":")[index // 10 % 3]}
        by_frames.plot(frames, values, marker=".", label=label, **style)
        timed = [(seconds[f] / 60, v) for f, v in curve if f in seconds]
        if timed:
            by_time.plot(*zip(*timed), marker=".", label=label, **style)
    by_frames.set_xlabel("frames")
    by_time.set_xlabel("training time (min)")
    for ax in (by_frames, by_time):
        ax.set_ylabel(metric.split("/")[-1])
        ax.grid(alpha=0.3)
    by_frames.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
