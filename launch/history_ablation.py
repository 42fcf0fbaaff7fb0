"""Does a trained BCDDPG actor use the past of its neighbour window? F1 and F3 on the
protocol's layouts of each M with the window as the environment builds it, and with the
window's past (steps t-3..t-1) replaced:
- `past_zeroed`: zeros, the window of an episode's first step, which the actor saw in training;
- `present_repeated`: the present step's s_c in every slot, neighbours seen unchanged over the
  window.
s_c already holds the neighbours' velocities, so the past adds their change only. An actor
whose F1 does not move when its past is replaced does not use it.

    python launch/history_ablation.py [--out OUT.json] [--obstacles 6 10] [--episodes 500] POLICY ...
    python launch/history_ablation.py --summarize OUT.json [--group NAME=SUBSTRING ...]

The report's `change` is each replacement's F1 and F3 minus the window's, its mean over the
policies and the 95 % t interval (policies as the unit), for all policies or for each
`--group NAME=SUBSTRING` (the policies whose path holds SUBSTRING); `--summarize` recomputes it
from a report's rows, flying nothing.

POLICY: a policy.pt, run folder or checkpoint of an actor with a neighbour window (BCDDPG).
With 500 episodes the layouts are the protocol's, so `window` reproduces flock-eval's F1 and
F3. One torch thread.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

from flock_torchrl.checkpoint import load_trained_policy
from flock_torchrl.envs import FlockingEnv, with_neighbour_history
from flock_torchrl.envs.history import NEIGHBOUR_HISTORY
from flock_torchrl.evaluate import EvalConfig, layout_seed
from flock_torchrl.metrics import evaluate_metrics, summarize
from flock_torchrl.results import read_json, write_json_atomic
from flock_torchrl.rollout import fly_episodes, layouts_td

VARIANTS = ("window", "past_zeroed", "present_repeated")


def replaced_past(window: torch.Tensor, variant: str) -> torch.Tensor:
    """`window` `[..., L, F]` (oldest first) with steps 0..L-2 replaced as `variant` says."""
    if variant == "window":
        return window
    present = window[..., -1:, :]
    if variant == "past_zeroed":
        return torch.cat([torch.zeros_like(window[..., :-1, :]), present], dim=-2)
    if variant == "present_repeated":
        return present.expand_as(window).clone()
    raise ValueError(f"variant {variant!r} is not one of {VARIANTS}")


class ReplacedPast(torch.nn.Module):
    """`actor` reading its neighbour window with the past replaced; the environment's window in
    the tensordict is put back after the call."""

    def __init__(self, actor, variant: str):
        super().__init__()
        if variant not in VARIANTS:
            raise ValueError(f"variant {variant!r} is not one of {VARIANTS}")
        self.actor, self.variant = actor, variant

    def forward(self, td):
        window = td.get(NEIGHBOUR_HISTORY)
        td.set(NEIGHBOUR_HISTORY, replaced_past(window, self.variant))
        td = self.actor(td)
        td.set(NEIGHBOUR_HISTORY, window)
        return td


@torch.no_grad()
def ablation(trained, n_obstacles: int, episodes: int) -> dict:
    task = trained.config.env.task_config().protocol_task(n_obstacles)
    env = with_neighbour_history(FlockingEnv(num_envs=episodes, task=task),
                                 trained.history_length, trained.neighbour_history)
    layouts = layouts_td(task, episodes, layout_seed(EvalConfig(), n_obstacles))
    out = {}
    for variant in VARIANTS:
        metrics = evaluate_metrics(fly_episodes(env, ReplacedPast(trained.module, variant),
                                                layouts), task)
        out[variant] = {key: round(float(metrics[name]["mean"]), 4)
                        for key, name in (("F1", "F1_arrival_rate"),
                                          ("F3", "F3_collision_rate"))}
    return out


def changes(report: dict, groups: dict[str, str]) -> dict:
    """Per group of policies (those whose path holds the group's substring), M and replaced
    variant: F1 and F3 minus the window's."""
    out = {}
    for name, part in groups.items():
        rows = [row for path, row in report["policies"].items() if part in path]
        if not rows:
            raise SystemExit(f"group {name}={part!r}: no policy path holds {part!r}")
        out[name] = {}
        for m in rows[0]:
            out[name][m] = {}
            for variant in VARIANTS[1:]:
                out[name][m][variant] = {}
                for metric in ("F1", "F3"):
                    deltas = torch.tensor([row[m][variant][metric] - row[m]["window"][metric]
                                           for row in rows])
                    summary = summarize(deltas)
                    out[name][m][variant][metric] = {
                        "mean": round(summary["mean"], 4), "n": summary["n"],
                        "ci95": None if summary["n"] < 2 else round(summary["ci95"], 4),
                        "range": [round(float(deltas.min()), 4), round(float(deltas.max()), 4)]}
    return out


def print_changes(change: dict) -> None:
    for name, per_m in change.items():
        for m, variants in per_m.items():
            cells = "  ".join(f"{variant}: " + ", ".join(
                f"{metric} {c[metric]['mean']:+.4f}"
                + ("" if c[metric]["ci95"] is None else f" ± {c[metric]['ci95']:.4f}")
                for metric in ("F1", "F3")) for variant, c in variants.items())
            print(f"{name} ({next(iter(variants.values()))['F1']['n']} policies), change "
                  f"against the window at M={m}: {cells}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("policies", nargs="*")
    parser.add_argument("--summarize", default=None, metavar="REPORT")
    parser.add_argument("--group", action="append", default=[], metavar="NAME=SUBSTRING",
                        help="summarize the policies whose path holds SUBSTRING apart "
                             "(repeatable; default: all policies as one group)")
    parser.add_argument("--out", default=None)
    parser.add_argument("--obstacles", type=int, nargs="+", default=[6, 10])
    parser.add_argument("--episodes", type=int, default=500)
    args = parser.parse_args()
    if args.episodes < 1 or any(m < 0 for m in args.obstacles):
        parser.error(f"--episodes {args.episodes} must be >= 1 and --obstacles {args.obstacles} "
                     f">= 0")
    groups = dict(group.partition("=")[::2] for group in args.group)
    if any(not name or not part for name, part in groups.items()):
        parser.error(f"--group {args.group} must each be NAME=SUBSTRING")
    groups = groups or {"all": ""}
    if args.summarize:
        path = Path(args.summarize)
        if args.policies or not path.is_file():
            parser.error(f"--summarize {args.summarize!r} takes an existing report and no "
                         f"policies (got {args.policies})")
        report = read_json(path)
        report["change"] = changes(report, groups)
        report["change_command"] = "python launch/history_ablation.py " + " ".join(sys.argv[1:])
        print_changes(report["change"])
        write_json_atomic(path, report)
        return
    if not args.policies:
        parser.error("give at least one POLICY (or --summarize REPORT)")
    torch.set_num_threads(1)
    report = {"command": "python launch/history_ablation.py " + " ".join(sys.argv[1:]),
              "episodes": args.episodes, "threads": 1, "policies": {}}
    print(f"F1 (F3) with the window's past replaced, {args.episodes} episodes, 1 thread")
    actors = {path: load_trained_policy(path) for path in args.policies}
    for path, trained in actors.items():
        if NEIGHBOUR_HISTORY not in trained.module.in_keys:
            parser.error(f"{path}: the actor reads no neighbour window")
    for path, trained in actors.items():
        start = time.perf_counter()
        report["policies"][path] = {}
        for m in args.obstacles:
            result = ablation(trained, m, args.episodes)
            report["policies"][path][str(m)] = result
            cells = "  ".join(f"{v} {result[v]['F1']:.3f} ({result[v]['F3']:.3f})"
                              for v in VARIANTS)
            print(f"{path} M={m}: {cells}", flush=True)
        print(f"  {time.perf_counter() - start:.0f} s", flush=True)
        if args.out:
            write_json_atomic(Path(args.out), report)
    report["change"] = changes(report, groups)
    print_changes(report["change"])
    if args.out:
        write_json_atomic(Path(args.out), report)


if __name__ == "__main__":
    main()
