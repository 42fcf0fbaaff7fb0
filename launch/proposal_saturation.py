"""Are a trained BCDDPG actor's sub-actors alive? For each sub-actor (target, neighbours,
obstacles) and action component (speed, steer): the share of flying UAV-steps whose squashed
proposal sits on tanh's tail (|a| > 0.99) and the proposal's spread (std over those UAV-steps),
flying the actor (deterministic) on the evaluation layouts of each M. A proposal that is
saturated on every UAV-step is a constant: the coupler gets nothing from that sub-actor.
With `--ablate`, also F1 on those layouts with each sub-actor's proposal held at its mean: how
much the coupler's action depends on that sub-actor.

    python launch/proposal_saturation.py [--out OUT.json] [--obstacles 6 10] [--episodes 64] [--ablate] POLICY ...

POLICY: a policy.pt, run folder or checkpoint of a BCDDPG actor. One torch thread.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

from flock_torchrl.checkpoint import load_trained_policy
from flock_torchrl.dynamics import FLYING
from flock_torchrl.envs import FlockingEnv, with_neighbour_history
from flock_torchrl.evaluate import EvalConfig, layout_seed
from flock_torchrl.metrics import evaluate_metrics
from flock_torchrl.results import write_json_atomic
from flock_torchrl.rollout import fly_episodes, layouts_td

SUB_ACTORS = ("a_target", "a_neighbours", "a_obstacles")
COMPONENTS = ("speed", "steer")


class HeldProposal(torch.nn.Module):
    """`actor` (a BCDDPG `TensorDictSequential`) with sub-actor proposal `key` set to `value`."""

    def __init__(self, actor, key: str, value: torch.Tensor):
        super().__init__()
        self.actor, self.key, self.value = actor, ("agents", key), value

    def forward(self, td):
        for module in self.actor.module:
            td = module(td)
            if self.key in module.out_keys:
                td.set(self.key, self.value.expand_as(td.get(self.key)))
        return td


@torch.no_grad()
def saturation(path: str, n_obstacles: int, episodes: int, ablate: bool = False) -> dict:
    trained = load_trained_policy(path)
    if trained.config.algo.get("actor") != "bcddpg":
        raise SystemExit(f"{path}: actor {trained.config.algo.get('actor')!r} has no sub-actors")
    task = trained.config.env.task_config().protocol_task(n_obstacles)
    env = with_neighbour_history(FlockingEnv(num_envs=episodes, task=task),
                                 trained.history_length, trained.neighbour_history)
    layouts = layouts_td(task, episodes, layout_seed(EvalConfig(), n_obstacles))
    seen: dict[str, list[torch.Tensor]] = {key: [] for key in SUB_ACTORS}
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.reset(layouts.clone(), set_state=True)
        for _ in range(task.max_steps):
            flying = td.get(("agents", "status")) == FLYING
            if not flying.any():
                break
            td = trained.module(td)
            for key in SUB_ACTORS:
                seen[key].append(td.get(("agents", key))[flying])
            td = step_mdp(env.step(td), keep_other=True)
    out = {}
    for key, chunks in seen.items():
        proposals = torch.cat(chunks)
        out[key] = {name: {"saturated": round(float((proposals[:, c].abs() > 0.99)
                                                    .float().mean()), 3),
                           "std": round(float(proposals[:, c].std()), 3)}
                    for c, name in enumerate(COMPONENTS)}
    if ablate:
        def f1(policy) -> float:
            return round(float(evaluate_metrics(fly_episodes(env, policy, layouts), task)
                               ["F1_arrival_rate"]["mean"]), 3)

        out["F1"] = f1(trained.module)
        for key, chunks in seen.items():
            held = HeldProposal(trained.module, key, torch.cat(chunks).mean(0))
            out[key]["F1_held_at_mean"] = f1(held)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("policies", nargs="+")
    parser.add_argument("--out", default=None)
    parser.add_argument("--obstacles", type=int, nargs="+", default=[6, 10])
    parser.add_argument("--episodes", type=int, default=64)
    parser.add_argument("--ablate", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(1)
    report = {"command": "python launch/proposal_saturation.py " + " ".join(sys.argv[1:]),
              "episodes": args.episodes, "threads": 1, "policies": {}}
    print(f"share of flying UAV-steps with |proposal| > 0.99 (std), {args.episodes} episodes, "
          f"1 thread")
    for path in args.policies:
        report["policies"][path] = {}
        for m in args.obstacles:
            result = saturation(path, m, args.episodes, args.ablate)
            report["policies"][path][str(m)] = result
            cells = "  ".join(f"{key[2:]}: " + " ".join(
                f"{c} {result[key][c]['saturated']:.2f} ({result[key][c]['std']:.2f})"
                for c in COMPONENTS)
                + (f", F1 held {result[key]['F1_held_at_mean']:.3f}" if args.ablate else "")
                for key in SUB_ACTORS)
            whole = f" F1 {result['F1']:.3f}" if args.ablate else ""
            print(f"{path} M={m}:{whole}  {cells}")
    if args.out:
        write_json_atomic(Path(args.out), report)


if __name__ == "__main__":
    main()
