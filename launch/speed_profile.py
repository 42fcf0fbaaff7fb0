"""How fast trained policies fly: mean commanded speed (fraction of v_max) of flying UAVs and the
end state, on 200 layouts without obstacles and with M = 6 and 10 (crashes on, deterministic
policy). Collisions are split by what was hit: an obstacle or another UAV (both: obstacle).

    python launch/speed_profile.py results/train_seeds01/bcddpg_seed0_best.pt [more policies]
"""

from __future__ import annotations

import sys

import torch

from flock_torchrl.checkpoint import load_trained_policy
from flock_torchrl.dynamics import obstacle_surface_distance
from flock_torchrl.envs import FlockingEnv, with_neighbour_history
from flock_torchrl.models.bcddpg import ACTION_PREACTIVATION
from flock_torchrl.rollout import layouts_td
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp


@torch.no_grad()
def profile(path: str, n_obstacles: int, episodes: int = 200, seed: int = 5) -> dict:
    trained = load_trained_policy(path)
    task = trained.config.env.task_config().protocol_task(n_obstacles)
    env = with_neighbour_history(FlockingEnv(num_envs=episodes, task=task),
                                 trained.history_length, trained.neighbour_history)
    speeds, preactivations = [], []
    hit_obstacle = torch.zeros(episodes, task.n_agents, dtype=torch.bool)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.reset(layouts_td(task, episodes, seed), set_state=True)
        for _ in range(task.max_steps):
            td = trained.module(td)
            flying = td["agents", "status"] == 0
            speeds.append((td["agents", "action"][..., 0][flying] + 1) / 2)
            if ACTION_PREACTIVATION in td.keys(include_nested=True):
                preactivations.append(td[ACTION_PREACTIVATION][..., 0][flying])
            td = step_mdp(env.step(td), keep_other=True)
            collided_now = flying & (td["agents", "status"] == 2)
            surface = obstacle_surface_distance(td["agents", "pos"], td["obstacle_pos"],
                                                td["obstacle_radius"])
            hit_obstacle |= collided_now & (surface < task.d3).any(-1)
    status = td["agents", "status"]
    pre = (torch.quantile(torch.cat(preactivations), torch.tensor([0.05, 0.5, 0.95])).tolist()
           if preactivations else [float("nan")] * 3)
    return {"speed": float(torch.cat(speeds).mean()), "pre_tanh_speed": pre,
            "penalty_free": trained.config.algo.get("action_penalty_free"),
            "arrived": float((status == 1).float().mean()),
            "collided": float((status == 2).float().mean()),
            "obstacle": float(hit_obstacle.float().mean()),
            "stray": float((status == 0).float().mean())}


def main(paths: list[str]) -> None:
    torch.set_num_threads(1)
    print("threads: 1; speed = mean commanded speed / v_max of flying UAVs (v_min = 0)")
    print(f"{'policy':60s} {'M':>2s} {'speed':>6s} {'pre-tanh speed 5/50/95 %':>24s} "
          f"{'free':>5s} {'arrived':>8s} {'collided':>9s} {'obstacle':>9s} {'UAV':>6s} "
          f"{'stray':>6s}")
    for path in paths:
        for m in (0, 6, 10):
            r = profile(path, m)
            pre = "/".join(f"{q:.2f}" for q in r["pre_tanh_speed"])
            print(f"{path:60s} {m:2d} {r['speed']:6.3f} {pre:>24s} {r['penalty_free']!s:>5s} "
                  f"{r['arrived']:8.3f} {r['collided']:9.3f} {r['obstacle']:9.3f} "
                  f"{r['collided'] - r['obstacle']:6.3f} {r['stray']:6.3f}")


if __name__ == "__main__":
    main(sys.argv[1:])
