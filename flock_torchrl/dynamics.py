"""The rules of the flocking task as pure tensor functions (docs/task.md).

Shapes: B episodes, N UAVs, M obstacles, K neighbour slots. Positions and velocities are
`[B, N, 2]`, headings `[B, N]` in radians, statuses `[B, N]` with FLYING, ARRIVED, COLLIDED.
Nothing here keeps state; `FlockingEnv` strings these functions together.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from flock_torchrl.task import RewardWeights, TaskConfig

FLYING, ARRIVED, COLLIDED = 0, 1, 2
TARGET_BLOCK_SIZE = 10  # G - u (2), v (2), (cos psi, sin psi) (2), four wall distances (4)
NEIGHBOUR_SLOT_SIZE = 5  # u_j - u_i (2), v_j (2), presence flag (1)
OBSTACLE_SLOT_SIZE = 4  # o_m - u_i (2), rho_m (1), presence flag (1)
OBSTACLE_FLAG = 3  # the presence flag's position in an obstacle slot


def heading_mode_velocity(action: torch.Tensor, heading: torch.Tensor, v_min: float,
                          v_max: float, theta_max: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Velocity `[B, N, 2]` and heading `[B, N]` after an (a_speed, a_steer) action in [-1, 1]^2."""
    action = action.clamp(-1.0, 1.0)
    speed = v_min + (action[..., 0] + 1.0) * (0.5 * (v_max - v_min))
    new_heading = torch.remainder(heading + action[..., 1] * theta_max + torch.pi,
                                  2 * torch.pi) - torch.pi
    vel = torch.stack((torch.cos(new_heading), torch.sin(new_heading)), dim=-1) * speed[..., None]
    return vel, new_heading


def force_mode_velocity(action: torch.Tensor, vel: torch.Tensor, heading: torch.Tensor,
                        max_accel: float, v_min: float, v_max: float,
                        dt: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Paper eq. (1): v' = clip(|v + F/m dt|, v_min, v_max) unit(v + F/m dt), F/m = a * max_accel.

    Where v + F/m dt is zero the direction falls back to the current heading.
    """
    raw = vel + action.clamp(-1.0, 1.0) * (max_accel * dt)
    norm = raw.norm(dim=-1)
    moving = norm > 1e-9
    new_heading = torch.where(moving, torch.atan2(raw[..., 1], raw[..., 0]), heading)
    direction = torch.stack((torch.cos(new_heading), torch.sin(new_heading)), dim=-1)
    speed = norm.clamp(v_min, v_max)
    return direction * speed[..., None], new_heading


def second_order_exp(omega: float, zeta: float, dt: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact maps over `dt` of dv/dt = w, dw/dt = omega^2 (c - v) - 2 zeta omega w under a
    constant set-point c, with x = v - c: (x, w) after dt is Phi (x, w), and the mean of x over
    dt is the first row of Mean (x, w) (`[2, 2]` float64 each, from the exponential of the
    augmented system)."""
    a = torch.tensor([[0.0, 1.0], [-omega ** 2, -2 * zeta * omega]], dtype=torch.float64)
    augmented = torch.zeros(4, 4, dtype=torch.float64)
    augmented[:2, :2], augmented[:2, 2:] = a * dt, torch.eye(2, dtype=torch.float64) * dt
    exp = torch.linalg.matrix_exp(augmented)
    return exp[:2, :2], exp[:2, 2:] / dt


def second_order_maps(omega: float, zeta: float, dt: float,
                      device: torch.device | str = "cpu") -> tuple[torch.Tensor, torch.Tensor]:
    """`second_order_exp` of one task step as float32 on `device`."""
    phi, mean = second_order_exp(omega, zeta, dt)
    return phi.float().to(device), mean.float().to(device)


def second_order_response(command: torch.Tensor, vel: torch.Tensor, accel: torch.Tensor,
                          maps: tuple[torch.Tensor, torch.Tensor]
                          ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One step of the second-order response from (`vel`, `accel`) towards `command`: the
    velocity at the step's end, its mean over the step (what the position moves by) and dv/dt
    at the end."""
    phi, mean = maps
    x = vel - command
    x_end = phi[0, 0] * x + phi[0, 1] * accel
    accel_end = phi[1, 0] * x + phi[1, 1] * accel
    mean_x = mean[0, 0] * x + mean[0, 1] * accel
    return command + x_end, command + mean_x, accel_end


def advance_positions(pos: torch.Tensor, vel: torch.Tensor, dt: float,
                      arena_half_size: float) -> torch.Tensor:
    """u' = u + v' dt, clipped into the area `[-h, h]^2`."""
    return (pos + vel * dt).clamp(-arena_half_size, arena_half_size)


def pairwise_distance(pos: torch.Tensor) -> torch.Tensor:
    """`||u_i - u_j||`, `[B, N, N]` (exactly zero on the diagonal)."""
    return torch.cdist(pos, pos)


def obstacle_surface_distance(pos: torch.Tensor, obstacle_pos: torch.Tensor,
                              obstacle_radius: torch.Tensor) -> torch.Tensor:
    """Distance of each UAV centre to each obstacle surface, `||u_i - o_m|| - rho_m`, `[B, N, M]`."""
    if obstacle_pos.shape[-2] == 0:
        return pos.new_zeros((*pos.shape[:-1], 0))
    return torch.cdist(pos, obstacle_pos) - obstacle_radius.unsqueeze(-2)


class Collisions(NamedTuple):
    with_uav: torch.Tensor  # [B, N] bool: closer than d1 to another active UAV
    with_obstacle: torch.Tensor  # [B, N] bool: within d3 of an obstacle surface

    @property
    def any(self) -> torch.Tensor:
        return self.with_uav | self.with_obstacle


def detect_collisions(uav_distance: torch.Tensor, surface_distance: torch.Tensor,
                      active: torch.Tensor, d1: float, d3: float) -> Collisions:
    """Collisions of active UAVs. `uav_distance` `[B, N, N]`, `surface_distance` `[B, N, M]`."""
    n = uav_distance.shape[-1]
    eye = torch.eye(n, dtype=torch.bool, device=uav_distance.device)
    pair_active = active.unsqueeze(-1) & active.unsqueeze(-2) & ~eye
    with_uav = ((uav_distance < d1) & pair_active).any(-1)
    if surface_distance.shape[-1]:
        with_obstacle = (surface_distance < d3).any(-1) & active
    else:
        with_obstacle = torch.zeros_like(active)
    return Collisions(with_uav, with_obstacle)


def update_status(status: torch.Tensor, pos: torch.Tensor, target_pos: torch.Tensor,
                  target_radius: float, collisions: Collisions,
                  crash_on_collision: bool) -> torch.Tensor:
    """New statuses from the post-move positions. A same-step arrival and collision is a collision.

    With `crash_on_collision=False` a colliding UAV stays FLYING (and cannot arrive that step).
    """
    flying = status == FLYING
    collided = collisions.any
    at_target = (pos - target_pos.unsqueeze(-2)).norm(dim=-1) <= target_radius
    arrived = flying & at_target & ~collided
    new_status = torch.where(arrived, ARRIVED, status)
    if crash_on_collision:
        new_status = torch.where(flying & collided, COLLIDED, new_status)
    return new_status


class Neighbours(NamedTuple):
    index: torch.Tensor  # [B, N, K] long: index j of the k-th nearest flying UAV of i
    present: torch.Tensor  # [B, N, K] bool: slot holds a UAV
    distance: torch.Tensor  # [B, N, K]: its distance (inf where absent)


def nearest_flying(uav_distance: torch.Tensor, flying: torch.Tensor, k: int) -> Neighbours:
    """The k nearest flying UAVs other than i, nearest first; fewer flying others leave slots empty."""
    n = uav_distance.shape[-1]
    k = min(k, n - 1)
    if k <= 0:
        shape = (*uav_distance.shape[:-1], 0)
        empty = torch.empty(shape, device=uav_distance.device)
        return Neighbours(empty.long(), empty.bool(), empty)
    eye = torch.eye(n, dtype=torch.bool, device=uav_distance.device)
    masked = uav_distance.masked_fill(eye | ~flying.unsqueeze(-2), float("inf"))
    distance, index = masked.topk(k, dim=-1, largest=False, sorted=True)
    return Neighbours(index, torch.isfinite(distance), distance)


def gather_agents(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """`values[b, index[b, i, k]]` for per-agent scalars `values` `[B, N]`; returns `[B, N, K]`."""
    n = index.shape[-2]
    return values.unsqueeze(-2).expand(*values.shape[:-1], n, values.shape[-1]).gather(-1, index)


def _components(v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    return v[..., 0].contiguous(), v[..., 1].contiguous()


def _write_target_block(out: torch.Tensor, pos: torch.Tensor, vel: torch.Tensor,
                        heading: torch.Tensor, target_pos: torch.Tensor,
                        arena_half_size: float) -> None:
    """s_f into `out` `[B, N, 10]`: G - u, v, (cos psi, sin psi), wall distances x-, x+, y-, y+."""
    x, y = _components(pos)
    h = arena_half_size
    columns = (target_pos[..., 0:1] - x, target_pos[..., 1:2] - y, vel[..., 0], vel[..., 1],
               torch.cos(heading), torch.sin(heading), x + h, h - x, y + h, h - y)
    out.copy_(torch.stack(columns).permute(1, 2, 0))


def _write_neighbour_block(out: torch.Tensor, pos: torch.Tensor, vel: torch.Tensor,
                           observed: Neighbours) -> None:
    """s_c into `out` `[B, N, 5 K]`: per slot u_j - u_i, v_j, presence flag; absent slots zero."""
    k = observed.index.shape[-1]
    if k == 0:
        return
    idx = observed.index
    flag = observed.present.to(pos.dtype)
    x, y = _components(pos)
    vx, vy = _components(vel)
    features = torch.stack(((gather_agents(x, idx) - x.unsqueeze(-1)) * flag,
                            (gather_agents(y, idx) - y.unsqueeze(-1)) * flag,
                            gather_agents(vx, idx) * flag, gather_agents(vy, idx) * flag, flag))
    out.unflatten(-1, (k, NEIGHBOUR_SLOT_SIZE)).copy_(features.permute(1, 2, 3, 0))


def neighbour_block(pos: torch.Tensor, vel: torch.Tensor, observed: Neighbours) -> torch.Tensor:
    """s_c `[B, N, 5 K]` of the UAVs in `observed` at positions `pos` and velocities `vel`."""
    out = pos.new_zeros((*pos.shape[:-1], NEIGHBOUR_SLOT_SIZE * observed.index.shape[-1]))
    _write_neighbour_block(out, pos, vel, observed)
    return out


def _write_obstacle_block(out: torch.Tensor, pos: torch.Tensor, obstacle_pos: torch.Tensor,
                          obstacle_radius: torch.Tensor, surface_distance: torch.Tensor,
                          sensing_range: float) -> None:
    """s_o into `out` `[B, N, 4 k]`: k nearest obstacles with surface in range: o_m - u_i, rho_m, flag."""
    k = out.shape[-1] // OBSTACLE_SLOT_SIZE
    m = surface_distance.shape[-1]
    kk = min(k, m)
    if kk < k:
        out.zero_()
    if kk == 0:
        return
    masked = surface_distance.masked_fill(surface_distance > sensing_range, float("inf"))
    distance, idx = masked.topk(kk, dim=-1, largest=False, sorted=True)
    flag = torch.isfinite(distance).to(pos.dtype)
    x, y = _components(pos)
    ox, oy = _components(obstacle_pos)
    features = torch.stack(((gather_agents(ox, idx) - x.unsqueeze(-1)) * flag,
                            (gather_agents(oy, idx) - y.unsqueeze(-1)) * flag,
                            gather_agents(obstacle_radius, idx) * flag, flag))
    out.unflatten(-1, (k, OBSTACLE_SLOT_SIZE))[..., :kk, :].copy_(features.permute(1, 2, 3, 0))


def connectivity_satisfied(neighbours: Neighbours, d1: float, d2: float) -> torch.Tensor:
    """`[B, N]` bool: N_i is non-empty and every UAV in it is at a distance in [d1, d2]."""
    in_band = (neighbours.distance >= d1) & (neighbours.distance <= d2)
    return neighbours.present.any(-1) & (in_band | ~neighbours.present).all(-1)


def boundary_intrusion(pos: torch.Tensor, arena_half_size: float,
                       margin: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(min(d_hor - margin, 0), min(d_ver - margin, 0)) `[B, N]`: d_hor to the nearest vertical wall."""
    wall = arena_half_size - pos.abs()
    return (wall[..., 0] - margin).clamp(max=0.0), (wall[..., 1] - margin).clamp(max=0.0)


def reward_terms(prev_pos: torch.Tensor, pos: torch.Tensor, target_pos: torch.Tensor,
                 collisions: Collisions, connected: torch.Tensor, active: torch.Tensor,
                 weights: RewardWeights, arena_half_size: float) -> dict[str, torch.Tensor]:
    """r1-r5 of every UAV `[B, N]`; zero for UAVs that were not flying at the start of the step."""
    target = target_pos.unsqueeze(-2)
    progress = (prev_pos - target).norm(dim=-1) - (pos - target).norm(dim=-1)
    hor, ver = boundary_intrusion(pos, arena_half_size, weights.boundary_margin)
    mask = active.to(pos.dtype)
    return {
        "approach": weights.approach * progress * mask,
        "collision": -(weights.obstacle_collision * collisions.with_obstacle.to(pos.dtype)
                       + weights.neighbour_collision * collisions.with_uav.to(pos.dtype)) * mask,
        "connectivity": weights.connectivity * connected.to(pos.dtype) * mask,
        "step": -weights.step * mask,
        "boundary": (weights.horizontal_boundary * hor + weights.vertical_boundary * ver) * mask,
    }


BEHAVIOURS = ("target", "neighbours", "obstacles")


def behaviour_rewards(terms: dict[str, torch.Tensor], collisions: Collisions,
                      weights: RewardWeights, active: torch.Tensor) -> torch.Tensor:
    """The reward `[B, N, 3]` split by the behaviour it judges, in `BEHAVIOURS` order: the target
    (r1 approach, r4 step, r5 boundary: s_f holds the wall distances), the neighbours (r3 and the
    UAV-collision part of r2) and the obstacles (the obstacle part of r2); the three sum to r."""
    hit_obstacle = -weights.obstacle_collision * (collisions.with_obstacle & active).to(
        terms["collision"].dtype)
    return torch.stack((terms["approach"] + terms["step"] + terms["boundary"],
                        terms["connectivity"] + terms["collision"] - hit_obstacle,
                        hit_obstacle), dim=-1)


def select_neighbours(task: TaskConfig, uav_distance: torch.Tensor,
                      flying: torch.Tensor) -> Neighbours:
    """The nearest flying UAVs, enough slots for both N_i (K) and the observation (K_obs)."""
    return nearest_flying(uav_distance, flying, max(task.k_neighbours,
                                                    task.k_observed_neighbours))


def step_reward_terms(task: TaskConfig, prev_pos: torch.Tensor, pos: torch.Tensor,
                      target_pos: torch.Tensor, collisions: Collisions, selected: Neighbours,
                      active: torch.Tensor) -> dict[str, torch.Tensor]:
    """r1-r5 `[B, N]` of a step, connectivity judged on N_i among `selected` (the neighbours
    after the step, `select_neighbours`); `active`: flying at the start of the step."""
    connected = connectivity_satisfied(first_neighbours(selected, task.k_neighbours),
                                       task.d1, task.d2)
    return reward_terms(prev_pos, pos, target_pos, collisions, connected, active, task.rewards,
                        task.arena_half_size)


def observation_blocks(task: TaskConfig, pos: torch.Tensor, vel: torch.Tensor,
                       heading: torch.Tensor, target_pos: torch.Tensor, obstacle_pos: torch.Tensor,
                       obstacle_radius: torch.Tensor, observed: Neighbours,
                       surface_distance: torch.Tensor) -> dict[str, torch.Tensor]:
    """The observation of every UAV and its three blocks s_f, s_c, s_o (views into it).

    `observed` holds the K_obs nearest flying UAVs of each UAV (`nearest_flying`).
    """
    sizes = observation_sizes(task)
    obs = pos.new_empty((*pos.shape[:-1], sizes["observation"]))
    s_f, s_c, s_o = obs.split([sizes["obs_target"], sizes["obs_neighbours"],
                               sizes["obs_obstacles"]], dim=-1)
    _write_target_block(s_f, pos, vel, heading, target_pos, task.arena_half_size)
    _write_neighbour_block(s_c, pos, vel, observed)
    _write_obstacle_block(s_o, pos, obstacle_pos, obstacle_radius, surface_distance,
                          task.obstacle_sensing_range)
    return {"obs_target": s_f, "obs_neighbours": s_c, "obs_obstacles": s_o, "observation": obs}


def first_neighbours(observed: Neighbours, k: int) -> Neighbours:
    """The first k slots of a nearest-first neighbour selection."""
    return Neighbours(observed.index[..., :k], observed.present[..., :k],
                      observed.distance[..., :k])


def observation_sizes(task: TaskConfig) -> dict[str, int]:
    """Feature sizes of the observation blocks for `task`."""
    sizes = {"obs_target": TARGET_BLOCK_SIZE,
             "obs_neighbours": NEIGHBOUR_SLOT_SIZE * task.k_observed_neighbours,
             "obs_obstacles": OBSTACLE_SLOT_SIZE * task.n_observed_obstacles}
    sizes["observation"] = sum(sizes.values())
    return sizes
