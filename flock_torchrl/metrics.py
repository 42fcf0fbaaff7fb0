"""The evaluation metrics F1-F9 of the flocking task (TASK_SPEC "Metrics"), with 95% intervals.

A trajectory is a tensordict with batch size `[E, T + 1]`: E episodes, index 0 the state right
after reset, index t the state after step t. It holds the state keys `("agents", "pos")`
`[E, T + 1, N, 2]`, `("agents", "vel")` `[E, T + 1, N, 2]`, `("agents", "status")` `[E, T + 1, N]`
and `("agents", "has_collided")` `[E, T + 1, N]`. Episodes that end early stay frozen.

Conventions shared by all metrics:
- Metrics are taken on the post-step states t = 1..T; state 0 only starts the path of F5.
- "Flying" at step t means status FLYING in state t (with `crash_on_collision=False` this
  includes UAVs that have collided but keep flying).
- N_i is the K = `task.k_neighbours` nearest flying UAVs other than i (fewer if fewer fly).
- Per-step quantities (F2, F7, F8) are averaged over all counted (UAV, step) pairs of an episode,
  not per step first; F9 over the counted steps.
- An episode where a metric is undefined gets NaN for it and is left out of that metric's
  aggregate (e.g. F5/F6 without an arrival).
"""

from __future__ import annotations

import math
from typing import Any

import torch
from tensordict import TensorDictBase

from flock_torchrl import dynamics as dyn
from flock_torchrl.results import json_ready
from flock_torchrl.stats import interval
from flock_torchrl.task import TaskConfig


# ---------------------------------------------------------------- per-episode metrics
def per_episode_metrics(traj: TensorDictBase, task: TaskConfig) -> dict[str, torch.Tensor]:
    """F1-F9 of every episode of `traj` (batch `[E, T + 1]`), each an `[E]` float tensor.

    - F1 arrival rate: UAVs with status ARRIVED in the last state / N.
    - F2 velocity consistency: ||v_i + sum_{j in N_i} v_j|| / (||v_i|| + ||sum_{j in N_i} v_j||)
      over (flying i, step t) with non-empty N_i and a non-zero denominator. A UAV without a
      flying neighbour is skipped: consistency with nobody is undefined (it would read 1).
      The ratio is at most 1 (triangle inequality); it is clamped there against rounding.
    - F3 collision rate: UAVs with `has_collided` in the last state / N (so with
      `crash_on_collision=False` a collided UAV that keeps flying counts here and in F4).
    - F4 stray rate: UAVs still FLYING in the last state / N.
    - F5 travel distance: mean over arrived UAVs of the path length (sum of step displacements)
      from state 0 to the arrival state. NaN without an arrival.
    - F6 arrival time: mean over arrived UAVs of the arrival step (first t with status ARRIVED).
      NaN without an arrival.
    - F7 neighbour distance: mean over (flying i, t) with non-empty N_i of the mean distance to
      the UAVs in N_i. NaN when no such pair exists.
    - F8 normalized velocity: mean ||v_i|| / v_max over (flying i, t). NaN if nobody flew.
    - F9 connectivity: fraction of the steps with at least two UAVs flying at which the graph of
      flying UAVs, edges of length <= d2, is connected. NaN when no step has two flying.

    With `crash_on_collision=True` F1 + F3 + F4 = 1 in every episode.
    """
    pos = traj.get(("agents", "pos"))
    vel = traj.get(("agents", "vel"))
    status = traj.get(("agents", "status"))
    has_collided = traj.get(("agents", "has_collided"))
    dtype = pos.dtype if pos.is_floating_point() else torch.get_default_dtype()
    pos, vel = pos.to(dtype), vel.to(dtype)
    final_status, n = status[:, -1], status.shape[-1]

    step_pos, step_vel = pos[:, 1:], vel[:, 1:]
    flying = status[:, 1:] == dyn.FLYING
    uav_distance = dyn.pairwise_distance(step_pos)
    neighbours = dyn.nearest_flying(uav_distance, flying, task.k_neighbours)
    arrived = final_status == dyn.ARRIVED
    arrival_step = first_arrival_step(status)
    return {
        "F1_arrival_rate": arrived.sum(-1).to(dtype) / n,
        "F2_velocity_consistency": velocity_consistency(step_vel, flying, neighbours),
        "F3_collision_rate": has_collided[:, -1].sum(-1).to(dtype) / n,
        "F4_stray_rate": (final_status == dyn.FLYING).sum(-1).to(dtype) / n,
        "F5_travel_distance": _masked_mean(path_length(pos, arrival_step), arrived),
        "F6_arrival_time": _masked_mean(arrival_step.to(dtype), arrived),
        "F7_neighbour_distance": neighbour_distance(flying, neighbours),
        "F8_normalized_velocity": _masked_mean(step_vel.norm(dim=-1) / task.v_max, flying),
        "F9_connectivity": connectivity(uav_distance, flying, task.d2),
    }


def collision_causes(traj: TensorDictBase, task: TaskConfig) -> dict[str, torch.Tensor]:
    """What each crash of F3 hit, per episode of `traj` (batch `[E, T + 1]`), `[E]` each.

    - F3_with_uav: UAVs whose first collision was within d1 of another flying UAV, / N.
    - F3_with_obstacle: UAVs whose first collision was within d3 of an obstacle surface, / N.
    The collision is recomputed from the positions at the step the UAV's `has_collided` turned
    on, with the environment's rule (`dynamics.detect_collisions`). A UAV that hit both at once
    counts in both, so their sum is at least F3.
    """
    pos = traj.get(("agents", "pos"))
    status = traj.get(("agents", "status"))
    has_collided = traj.get(("agents", "has_collided"))
    step_pos = pos[:, 1:].to(torch.get_default_dtype())
    surface = dyn.obstacle_surface_distance(step_pos, traj.get("obstacle_pos")[:, 1:].to(step_pos),
                                            traj.get("obstacle_radius")[:, 1:].to(step_pos))
    hit = dyn.detect_collisions(dyn.pairwise_distance(step_pos), surface,
                                status[:, :-1] == dyn.FLYING, task.d1, task.d3)
    first = has_collided[:, 1:] & ~has_collided[:, :-1]
    n = status.shape[-1]
    return {"F3_with_uav": (hit.with_uav & first).any(1).sum(-1).to(step_pos) / n,
            "F3_with_obstacle": (hit.with_obstacle & first).any(1).sum(-1).to(step_pos) / n}


def first_arrival_step(status: torch.Tensor) -> torch.Tensor:
    """`[E, N]` long: first state index t with status ARRIVED (0 for UAVs that never arrive).

    `status` is `[E, T + 1, N]`.
    """
    return (status == dyn.ARRIVED).to(torch.uint8).argmax(dim=1)


def path_length(pos: torch.Tensor, until_step: torch.Tensor) -> torch.Tensor:
    """`[E, N]`: sum of ||u_t - u_{t-1}|| over t = 1..until_step. `pos` `[E, T + 1, N, 2]`."""
    step_length = (pos[:, 1:] - pos[:, :-1]).norm(dim=-1)
    steps = torch.arange(1, pos.shape[1], device=pos.device).view(1, -1, 1)
    return torch.where(steps <= until_step.unsqueeze(1), step_length, 0.0).sum(1)


def velocity_consistency(vel: torch.Tensor, flying: torch.Tensor,
                         neighbours: dyn.Neighbours) -> torch.Tensor:
    """`[E]` F2 from post-step velocities `[E, T, N, 2]`, flying `[E, T, N]` and N_i `[E, T, N, K]`."""
    selection = neighbour_matrix(neighbours, vel.shape[-2]).to(vel.dtype)
    neighbour_sum = selection @ vel
    numerator = (vel + neighbour_sum).norm(dim=-1)
    denominator = vel.norm(dim=-1) + neighbour_sum.norm(dim=-1)
    counted = flying & neighbours.present.any(-1) & (denominator > 0)
    ratio = (numerator / torch.where(counted, denominator, 1.0)).clamp(max=1.0)
    return _masked_mean(ratio, counted)


def neighbour_distance(flying: torch.Tensor, neighbours: dyn.Neighbours) -> torch.Tensor:
    """`[E]` F7: mean over (flying i, t) with non-empty N_i of its mean distance to N_i."""
    present = neighbours.present
    count = present.sum(-1)
    total = torch.where(present, neighbours.distance, 0.0).sum(-1)
    counted = flying & (count > 0)
    return _masked_mean(total / count.clamp(min=1), counted)


def neighbour_matrix(neighbours: dyn.Neighbours, n: int) -> torch.Tensor:
    """`[..., N, N]` bool: entry (i, j) is True when j is in N_i."""
    index, present = neighbours.index, neighbours.present
    selection = torch.zeros((*index.shape[:-1], n), dtype=torch.bool, device=index.device)
    return selection.scatter(-1, index, present) if index.shape[-1] else selection


def connectivity(uav_distance: torch.Tensor, flying: torch.Tensor, d2: float) -> torch.Tensor:
    """`[E]` F9 from distances `[E, T, N, N]` and flying `[E, T, N]`."""
    counted = flying.sum(-1) >= 2
    return _masked_mean(flock_connected(uav_distance, flying, d2).to(uav_distance.dtype), counted)


def flock_connected(uav_distance: torch.Tensor, flying: torch.Tensor, d2: float) -> torch.Tensor:
    """`[...]` bool: the flying UAVs form one component of the graph with edges of length <= d2.

    `uav_distance` `[..., N, N]`, `flying` `[..., N]`. Reachability by repeated squaring of the
    adjacency with self-loops: after s squarings it covers paths of up to 2^s edges.
    """
    n = flying.shape[-1]
    both_flying = flying.unsqueeze(-1) & flying.unsqueeze(-2)
    reach = ((uav_distance <= d2) & both_flying).to(uav_distance.dtype)
    for _ in range(max(0, math.ceil(math.log2(max(n - 1, 1))))):
        reach = ((reach @ reach) > 0).to(reach.dtype)
    return ((reach > 0) | ~both_flying).all(-1).all(-1)


def _masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """`[E]`: mean of `values` where `mask`, over every dim but the first; NaN where none."""
    total = torch.where(mask, values, 0.0).flatten(1).sum(-1)
    return total / mask.flatten(1).sum(-1).to(total.dtype)


# ---------------------------------------------------------------- aggregation over episodes
def aggregate(per_episode: dict[str, torch.Tensor]) -> dict[str, Any]:
    """Mean and 95% Student-t interval over episodes of every metric in `per_episode` (`[E]` each).

    Returns `{name: {"mean", "ci95", "low", "high", "n"}}` with Python floats (NaN where undefined)
    and `n` the number of non-NaN episodes, plus `"episodes"` (E) and `"episodes_without_arrival"`
    (episodes with F1 = 0, those left out of F5 and F6). `ci95` is the half-width
    t_{0.975, n-1} s / sqrt(n), s the sample standard deviation; n = 1 gives ci95 = NaN,
    n = 0 also mean = NaN.
    """
    result: dict[str, Any] = {name: summarize(values) for name, values in per_episode.items()}
    arrival = per_episode["F1_arrival_rate"]
    result["episodes"] = int(arrival.numel())
    result["episodes_without_arrival"] = int((arrival == 0).sum())
    return result


def summarize(values: torch.Tensor) -> dict[str, float | int]:
    """Mean, 95% half-width, interval bounds and count of the non-NaN entries of `values` `[E]`."""
    kept = values[~torch.isnan(values)].double()
    n = int(kept.numel())
    return interval(float(kept.mean()) if n else math.nan,
                    float(kept.std()) if n >= 2 else math.nan, n)


def evaluate_metrics(traj: TensorDictBase, task: TaskConfig) -> dict[str, Any]:
    """`aggregate(per_episode_metrics(traj, task))`, JSON-ready: every NaN becomes None."""
    return json_ready(aggregate(per_episode_metrics(traj, task)))

