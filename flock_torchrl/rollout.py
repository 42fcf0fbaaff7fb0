"""Fly a policy on given layouts and record the true state after every step."""

from __future__ import annotations

from typing import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

from flock_torchrl.envs.flocking import FlockingEnv
from flock_torchrl.envs.layout import Layouts, parked_obstacle_centre, sample_layouts
from flock_torchrl.task import TaskConfig

STATE_KEYS = (("agents", "pos"), ("agents", "vel"), ("agents", "heading"), ("agents", "status"),
              ("agents", "has_collided"), "target_pos", "obstacle_pos", "obstacle_radius")


def reset_td(lay: Layouts) -> TensorDict:
    """`lay` as a reset tensordict `[count]` (`FlockingEnv.reset(td, set_state=True)`)."""
    count, n_agents = lay.agent_pos.shape[:2]
    return TensorDict({"agents": TensorDict({"pos": lay.agent_pos}, batch_size=[count, n_agents]),
                       "target_pos": lay.target_pos, "obstacle_pos": lay.obstacle_pos,
                       "obstacle_radius": lay.obstacle_radius}, batch_size=[count],
                      device=lay.agent_pos.device)


def layouts_td(task: TaskConfig, count: int, seed: int, device="cpu") -> TensorDict:
    """`count` layouts drawn from a generator seeded with `seed`, as a reset tensordict `[count]`."""
    generator = torch.Generator(device=device).manual_seed(seed)
    return reset_td(sample_layouts(task, count, generator, device))


def mixed_layouts_td(task: TaskConfig, obstacle_counts: list[int], count: int, seed: int,
                     device="cpu") -> TensorDict:
    """`count` layouts, an equal share at each M of `obstacle_counts` (in that order, drawn from
    one generator seeded with `seed`), for `task.replace(n_obstacles=max(obstacle_counts))`: a
    layout with fewer obstacles parks its unused slots as `n_obstacles_min` does."""
    if not obstacle_counts or count % len(obstacle_counts):
        raise ValueError(f"count={count} must be a multiple of the {len(obstacle_counts)} "
                         f"obstacle counts {obstacle_counts}")
    generator = torch.Generator(device=device).manual_seed(seed)
    slots, share = max(obstacle_counts), count // len(obstacle_counts)
    parts = []
    for m in obstacle_counts:
        lay = sample_layouts(task.replace(n_obstacles=m), share, generator, device)
        pos = parked_obstacle_centre(task).to(device).expand(share, slots, 2).clone()
        radius = torch.zeros(share, slots, device=device)
        pos[:, :m], radius[:, :m] = lay.obstacle_pos, lay.obstacle_radius
        parts.append(reset_td(Layouts(lay.target_pos, lay.agent_pos, pos, radius)))
    return torch.cat(parts)


@torch.no_grad()
def fly_episodes(env: FlockingEnv, policy: Callable[[TensorDictBase], TensorDictBase],
                 layouts: TensorDictBase) -> TensorDict:
    """Fly `policy` deterministically from `layouts` (batch = env batch) for `max_steps` steps.

    Returns the states `[B, T + 1]` (index 0: after reset) with `STATE_KEYS`. Once no UAV flies
    in any episode the remaining steps repeat the final state, which is what stepping would give.
    """
    steps = env.task.max_steps
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.reset(layouts.clone(), set_state=True)
        states = [td.select(*STATE_KEYS)]
        for _ in range(steps):
            td = step_mdp(env.step(policy(td)), keep_other=True)
            states.append(td.select(*STATE_KEYS))
            if not (td["agents", "status"] == 0).any():
                break
    states.extend([states[-1]] * (steps + 1 - len(states)))
    return torch.stack(states, dim=1)
