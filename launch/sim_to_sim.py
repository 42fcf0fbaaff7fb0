"""The sim-to-sim gap: policies flown in FlockingEnv and in the task's VMAS scenario
(`flock_torchrl/envs/vmas_scenario.py`) on the same layouts; F1-F9 side by side, as JSON.

    python launch/sim_to_sim.py OUT.json POLICY [POLICY ...] [--episodes 500] [--obstacles 6]

POLICY: a registered controller name or a trained run / policy.pt / checkpoint (flock-eval's
forms). Layouts: the evaluation protocol's seed for that M (`evaluate.layout_seed`).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from flock_torchrl.envs import FlockingEnv, with_neighbour_history
from flock_torchrl.envs.vmas_scenario import fly_in_vmas
from flock_torchrl.evaluate import EvalConfig, layout_seed, load_policy
from flock_torchrl.metrics import evaluate_metrics
from flock_torchrl.results import write_json_atomic
from flock_torchrl.rollout import fly_episodes, layouts_td
from flock_torchrl.task import TaskConfig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("out")
    parser.add_argument("policies", nargs="+")
    parser.add_argument("--episodes", type=int, default=500)
    parser.add_argument("--obstacles", type=int, default=6)
    args = parser.parse_args()
    torch.set_num_threads(1)
    task = TaskConfig(n_obstacles=args.obstacles, crash_on_collision=True)
    layouts = layouts_td(task, args.episodes, layout_seed(EvalConfig(), args.obstacles))
    out = {"episodes": args.episodes, "n_obstacles": args.obstacles, "threads": 1,
           "command": "python launch/sim_to_sim.py " + " ".join(
               [args.out, *args.policies, "--episodes", str(args.episodes), "--obstacles",
                str(args.obstacles)]), "policies": {}}
    for spec in args.policies:
        loaded = load_policy(spec, task)
        name, policy, history = loaded.label, loaded.module, loaded.history_length
        native_env = with_neighbour_history(FlockingEnv(num_envs=args.episodes, task=task),
                                            history, loaded.neighbour_history)
        native = evaluate_metrics(fly_episodes(native_env, policy, layouts), task)
        in_vmas = evaluate_metrics(fly_in_vmas(policy, task, layouts, history,
                                               neighbour_history=loaded.neighbour_history), task)
        out["policies"][name] = {"flockingenv": native, "vmas": in_vmas}
        print(f"{name}: F1 FlockingEnv {native['F1_arrival_rate']['mean']:.3f}, VMAS "
              f"{in_vmas['F1_arrival_rate']['mean']:.3f}; F3 {native['F3_collision_rate']['mean']:.3f}"
              f" / {in_vmas['F3_collision_rate']['mean']:.3f}; F7 "
              f"{native['F7_neighbour_distance']['mean']:.3f} / "
              f"{in_vmas['F7_neighbour_distance']['mean']:.3f}", flush=True)
    write_json_atomic(Path(args.out), out)


if __name__ == "__main__":
    main()
