"""How many obstacles a trained actor's UAVs see: the share of UAV-steps with 0..k_o obstacle
slots filled, flying the actor (deterministic) on the evaluation layouts of each M.

    python launch/obstacle_occupancy.py POLICY [--obstacles 6 10] [--episodes 64]

POLICY: a policy.pt, run folder or checkpoint. A UAV-step counts while the UAV flies (what the
actor acts on). One torch thread.
"""

from __future__ import annotations

import argparse

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

from flock_torchrl.checkpoint import load_trained_policy
from flock_torchrl.dynamics import FLYING, OBSTACLE_FLAG, OBSTACLE_SLOT_SIZE
from flock_torchrl.envs import FlockingEnv, with_neighbour_history
from flock_torchrl.evaluate import EvalConfig, layout_seed
from flock_torchrl.rollout import layouts_td


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("policy")
    parser.add_argument("--obstacles", type=int, nargs="+", default=[6, 10])
    parser.add_argument("--episodes", type=int, default=64)
    args = parser.parse_args()
    torch.set_num_threads(1)
    trained = load_trained_policy(args.policy)
    print(f"{args.policy}: share of UAV-steps seeing 0..k obstacles, {args.episodes} episodes")
    for m in args.obstacles:
        task = trained.config.env.task_config().protocol_task(m)
        env = with_neighbour_history(FlockingEnv(num_envs=args.episodes, task=task),
                                     trained.history_length, trained.neighbour_history)
        counts = torch.zeros(task.n_observed_obstacles + 1)
        layouts = layouts_td(task, args.episodes, layout_seed(EvalConfig(), m))
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            td = env.reset(layouts, set_state=True)
            for _ in range(task.max_steps):
                flying = td.get(("agents", "status")) == FLYING
                slots = td.get(("agents", "obs_obstacles")).unflatten(-1, (-1, OBSTACLE_SLOT_SIZE))
                seen = slots[..., OBSTACLE_FLAG].sum(-1).round().long()[flying]
                counts += torch.bincount(seen, minlength=counts.numel()).float()
                td = step_mdp(env.step(trained.module(td)), keep_other=True)
        share = counts / counts.sum()
        print(f"M = {m}: " + " / ".join(f"{s:.2f}" for s in share.tolist()))


if __name__ == "__main__":
    main()
