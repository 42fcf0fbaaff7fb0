"""What the crashes of F3 hit: another UAV or an obstacle, per policy and M, as JSON.

    python launch/collision_causes.py OUT.json POLICY [POLICY ...] [--episodes 500] [--obstacles 6 10]

POLICY: a registered controller name or a trained run / policy.pt / checkpoint (flock-eval's
forms). Layouts: the evaluation protocol's seed for each M (`evaluate.layout_seed`), so F3 here
equals F3 of flock-eval's report. Causes: `metrics.collision_causes`. One torch thread.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from flock_torchrl.evaluate import EvalConfig, evaluation_env, layout_seed, load_policy
from flock_torchrl.metrics import (
    collision_causes,
    per_episode_metrics,
    summarize,
)
from flock_torchrl.results import write_json_atomic
from flock_torchrl.rollout import fly_episodes, layouts_td
from flock_torchrl.task import TaskConfig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("out")
    parser.add_argument("policies", nargs="+")
    parser.add_argument("--episodes", type=int, default=500)
    parser.add_argument("--obstacles", type=int, nargs="+", default=[6, 10])
    args = parser.parse_args()
    if args.episodes < 1:
        parser.error(f"--episodes={args.episodes} must be >= 1")
    torch.set_num_threads(1)
    out = {"episodes": args.episodes, "threads": 1, "command": "python launch/collision_causes.py "
           + " ".join([args.out, *args.policies, "--episodes", str(args.episodes), "--obstacles",
                       *map(str, args.obstacles)]), "policies": {}}
    tasks = {m: TaskConfig(n_obstacles=m, crash_on_collision=True) for m in args.obstacles}
    loaded = {spec: load_policy(spec, tasks[args.obstacles[0]]) for spec in args.policies}
    for spec, policy in loaded.items():
        rows = out["policies"][spec] = {}
        for m, task in tasks.items():
            env = evaluation_env(args.episodes, task, policy, "cpu")
            traj = fly_episodes(env, policy.module,
                                layouts_td(task, args.episodes, layout_seed(EvalConfig(), m)))
            values = {"F3_collision_rate": per_episode_metrics(traj, task)["F3_collision_rate"],
                      **collision_causes(traj, task)}
            rows[str(m)] = {name: summarize(v) for name, v in values.items()}
            print(f"{spec} M={m}: F3 {rows[str(m)]['F3_collision_rate']['mean']:.3f} = UAV "
                  f"{rows[str(m)]['F3_with_uav']['mean']:.3f} + obstacle "
                  f"{rows[str(m)]['F3_with_obstacle']['mean']:.3f}", flush=True)
    write_json_atomic(Path(args.out), out)


if __name__ == "__main__":
    main()
