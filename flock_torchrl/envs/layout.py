"""Episode layouts: start formation, target and obstacles, drawn in batches from a seeded generator."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from flock_torchrl.task import TaskConfig


class LayoutError(RuntimeError):
    """No valid layout could be drawn for the task's parameters."""


@dataclass
class Layouts:
    """`count` episode layouts. Shapes: `[C, 2]`, `[C, N, 2]`, `[C, M, 2]`, `[C, M]`."""

    target_pos: torch.Tensor
    agent_pos: torch.Tensor
    obstacle_pos: torch.Tensor
    obstacle_radius: torch.Tensor


def formation_offsets(n_agents: int, spacing: float) -> torch.Tensor:
    """The `n_agents` points of a triangular lattice nearest to its centre, centred, `[N, 2]`."""
    rings = int(math.ceil(math.sqrt(n_agents))) + 1
    i, j = torch.meshgrid(torch.arange(-rings, rings + 1), torch.arange(-rings, rings + 1),
                          indexing="ij")
    points = torch.stack((i + 0.5 * j, j * (math.sqrt(3) / 2)), dim=-1).reshape(-1, 2).double()
    radius = points.norm(dim=-1)
    angle = torch.remainder(torch.atan2(points[:, 1], points[:, 0]), 2 * math.pi)
    order = sorted(range(len(points)), key=lambda q: (round(radius[q].item(), 6), angle[q].item()))
    chosen = points[order[:n_agents]]
    return ((chosen - chosen.mean(0)) * spacing).float()


def rotate(points: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rotate `[..., P, 2]` points by `angle` `[...]` radians."""
    c, s = torch.cos(angle)[..., None], torch.sin(angle)[..., None]
    x, y = points[..., 0], points[..., 1]
    return torch.stack((c * x - s * y, s * x + c * y), dim=-1)


def _uniform(shape, low, high, generator, device) -> torch.Tensor:
    return low + (high - low) * torch.rand(shape, generator=generator, device=device)


def _first_valid(valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per row of `valid` `[P, T]`: (any valid, index of the first valid candidate)."""
    return valid.any(-1), valid.to(torch.uint8).argmax(-1)


def _pick(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """`values[p, index[p]]` for `values` `[P, T, ...]`."""
    return values[torch.arange(values.shape[0], device=values.device), index]


def _draw_starts(task: TaskConfig, count: int, offsets: torch.Tensor, generator,
                 device) -> tuple[torch.Tensor, ...]:
    """Start formations and targets for `count` episodes; `ok` is False where none was found."""
    tries = task.layout_tries_per_obstacle
    h = task.arena_half_size
    phi = _uniform((count, tries), -math.pi, math.pi, generator, device)
    length = _uniform((count, tries), task.start_target_distance_min,
                      task.start_target_distance_max, generator, device)
    centre = _uniform((count, tries, 2), -task.start_center_jitter, task.start_center_jitter,
                      generator, device)
    direction = torch.stack((torch.cos(phi), torch.sin(phi)), dim=-1)
    start = centre - 0.5 * length[..., None] * direction
    target = centre + 0.5 * length[..., None] * direction
    agents = start.unsqueeze(-2) + rotate(offsets.to(device).expand(count, tries, -1, -1), phi)
    edge = h - task.rewards.boundary_margin
    valid = (agents.abs() <= edge).all(-1).all(-1) & (target.abs() <= h - task.target_radius).all(-1)
    ok, idx = _first_valid(valid)
    return ok, _pick(target, idx), _pick(agents, idx), _pick(start, idx)


def _draw_obstacles(task: TaskConfig, start: torch.Tensor, target: torch.Tensor,
                    agents: torch.Tensor, present: torch.Tensor, generator,
                    device) -> tuple[torch.Tensor, ...]:
    """The first `present` `[C]` obstacles placed one by one in the S->G corridor, the rest parked;
    `ok` is False where one could not be placed."""
    count, m, tries = start.shape[0], task.n_obstacles, task.layout_tries_per_obstacle
    h = task.arena_half_size
    ok = torch.ones(count, dtype=torch.bool, device=device)
    centres = torch.zeros(count, m, 2, device=device)
    radii = torch.zeros(count, m, device=device)
    axis = target - start
    normal = torch.stack((-axis[:, 1], axis[:, 0]), dim=-1) / axis.norm(dim=-1, keepdim=True)
    for k in range(m):
        frac = _uniform((count, tries, 1), task.obstacle_fraction_min, task.obstacle_fraction_max,
                        generator, device)
        lateral = _uniform((count, tries, 1), -task.obstacle_lateral_offset,
                           task.obstacle_lateral_offset, generator, device)
        radius = _uniform((count, tries), task.obstacle_radius_min, task.obstacle_radius_max,
                          generator, device)
        centre = start[:, None] + frac * axis[:, None] + lateral * normal[:, None]
        valid = (centre.abs() + radius[..., None] <= h).all(-1)
        to_target = (centre - target[:, None]).norm(dim=-1) - radius - task.target_radius
        valid &= to_target >= task.obstacle_clearance
        to_agents = (centre.unsqueeze(-2) - agents.unsqueeze(1)).norm(dim=-1) - radius[..., None]
        valid &= (to_agents >= task.obstacle_clearance).all(-1)
        if k:
            gaps = ((centre.unsqueeze(-2) - centres[:, None, :k]).norm(dim=-1)
                    - radius[..., None] - radii[:, None, :k])
            valid &= (gaps >= task.obstacle_gap).all(-1)
        found, idx = _first_valid(valid)
        centres[:, k] = _pick(centre, idx)
        radii[:, k] = _pick(radius, idx)
        parked = k >= present
        found |= parked
        centres[parked, k] = parked_obstacle_centre(task).to(device)
        radii[parked, k] = 0.0
        ok &= found
    return ok, centres, radii


def parked_obstacle_centre(task: TaskConfig) -> torch.Tensor:
    """Where a layout with fewer than `n_obstacles` obstacles keeps the unused slots (radius 0):
    farther from the arena than any UAV can sense or touch."""
    h = task.arena_half_size
    return torch.tensor([3 * h + task.obstacle_sensing_range + task.d3, 0.0])


def present_obstacles(obstacle_radius: torch.Tensor) -> torch.Tensor:
    """Obstacles per layout, `[C]`: the slots not parked."""
    return (obstacle_radius > 0).sum(-1)


def sample_layouts(task: TaskConfig, count: int, generator: torch.Generator,
                   device: torch.device | str = "cpu") -> Layouts:
    """Draw `count` layouts (TASK_SPEC "Layout"). Raises `LayoutError` after too many redraws."""
    offsets = formation_offsets(task.n_agents, task.formation_spacing)
    out = Layouts(torch.zeros(count, 2, device=device),
                  torch.zeros(count, task.n_agents, 2, device=device),
                  torch.zeros(count, task.n_obstacles, 2, device=device),
                  torch.zeros(count, task.n_obstacles, device=device))
    pending = torch.arange(count, device=device)
    # drawn once per layout, so that redraws do not favour the counts that place more easily
    present = (torch.full((count,), task.n_obstacles, device=device)
               if task.n_obstacles_min is None else
               torch.randint(task.n_obstacles_min, task.n_obstacles + 1, (count,),
                             generator=generator, device=device))
    for _ in range(task.layout_max_redraws):
        if pending.numel() == 0:
            return out
        ok, target, agents, start = _draw_starts(task, pending.numel(), offsets, generator,
                                                      device)
        ok_obs, centres, radii = _draw_obstacles(task, start, target, agents, present[pending],
                                                 generator, device)
        ok &= ok_obs
        done = pending[ok]
        out.target_pos[done], out.agent_pos[done] = target[ok], agents[ok]
        out.obstacle_pos[done], out.obstacle_radius[done] = centres[ok], radii[ok]
        pending = pending[~ok]
    if pending.numel() == 0:
        return out
    raise LayoutError(
        f"could not place n_obstacles={task.n_obstacles} (radius in [{task.obstacle_radius_min}, "
        f"{task.obstacle_radius_max}], gap {task.obstacle_gap}, clearance "
        f"{task.obstacle_clearance}, lateral offset {task.obstacle_lateral_offset}) for "
        f"{pending.numel()} of {count} episodes after layout_max_redraws="
        f"{task.layout_max_redraws} redraws of layout_tries_per_obstacle="
        f"{task.layout_tries_per_obstacle} tries each")
