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
import statistics
from typing import Any

import torch
from tensordict import TensorDictBase

from flock_torchrl import dynamics as dyn
from flock_torchrl.task import TaskConfig

METRIC_NAMES: tuple[str, ...] = (
    "F1_arrival_rate", "F2_velocity_consistency", "F3_collision_rate", "F4_stray_rate",
    "F5_travel_distance", "F6_arrival_time", "F7_neighbour_distance", "F8_normalized_velocity",
    "F9_connectivity",
)

METRIC_LABELS: dict[str, str] = {
    "F1_arrival_rate": "arrival rate (fraction of UAVs)",
    "F2_velocity_consistency": "velocity consistency (0-1)",
    "F3_collision_rate": "collision rate (fraction of UAVs)",
    "F4_stray_rate": "stray rate (fraction of UAVs)",
    "F5_travel_distance": "travel distance (task units)",
    "F6_arrival_time": "arrival time (steps)",
    "F7_neighbour_distance": "neighbour distance (task units)",
    "F8_normalized_velocity": "normalized speed (fraction of v_max)",
    "F9_connectivity": "connectivity (fraction of steps)",
}

# F7: a tighter flock is better as long as it stays clear of the collision distance d1.
HIGHER_IS_BETTER: dict[str, bool] = {
    "F1_arrival_rate": True,
    "F2_velocity_consistency": True,
    "F3_collision_rate": False,
    "F4_stray_rate": False,
    "F5_travel_distance": False,
    "F6_arrival_time": False,
    "F7_neighbour_distance": False,
    "F8_normalized_velocity": True,
    "F9_connectivity": True,
}

CONFIDENCE = 0.95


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
    mean = float(kept.mean()) if n else math.nan
    half_width = math.nan
    if n >= 2:
        half_width = student_t_quantile(0.5 + CONFIDENCE / 2, n - 1) * float(kept.std()) / math.sqrt(n)
    return {"mean": mean, "ci95": half_width, "low": mean - half_width,
            "high": mean + half_width, "n": n}


def evaluate_metrics(traj: TensorDictBase, task: TaskConfig) -> dict[str, Any]:
    """`aggregate(per_episode_metrics(traj, task))`, JSON-ready: every NaN becomes None."""
    return json_ready(aggregate(per_episode_metrics(traj, task)))


def json_ready(summary: Any) -> Any:
    """A copy of a nested dict of numbers with NaN replaced by None (strict JSON has no NaN)."""
    if isinstance(summary, dict):
        return {key: json_ready(value) for key, value in summary.items()}
    if isinstance(summary, float) and math.isnan(summary):
        return None
    return summary


# ---------------------------------------------------------------- Student t distribution
def student_t_cdf(t: float, df: float) -> float:
    """P(T <= t) for Student's t with `df` degrees of freedom, via the incomplete beta function."""
    tail = 0.5 * regularized_incomplete_beta(df / 2, 0.5, df / (df + t * t))
    return 1.0 - tail if t > 0 else tail


def welch_test(a: list[float], b: list[float]) -> dict[str, float | int]:
    """Welch's t-test of mean(a) - mean(b) (unequal variances, Welch-Satterthwaite df): the
    difference, t, df, the two-sided p and the one-sided p of mean(a) > mean(b)."""
    if len(a) < 2 or len(b) < 2:
        raise ValueError(f"welch_test needs at least two values per group, got {len(a)} and {len(b)}")
    xa, xb = torch.tensor(a, dtype=torch.float64), torch.tensor(b, dtype=torch.float64)
    va, vb = float(xa.var()) / len(a), float(xb.var()) / len(b)
    diff = float(xa.mean() - xb.mean())
    if va + vb == 0.0:
        raise ValueError(f"welch_test: both groups are constant ({a}, {b}); t is undefined")
    t = diff / math.sqrt(va + vb)
    df = (va + vb) ** 2 / (va ** 2 / (len(a) - 1) + vb ** 2 / (len(b) - 1))
    greater = 1.0 - student_t_cdf(t, df)
    return {"difference": diff, "t": t, "df": df, "p_two_sided": 2.0 * min(greater, 1.0 - greater),
            "p_greater": greater, "n_a": len(a), "n_b": len(b)}


def one_sample_t_test(values: list[float], reference: float) -> dict[str, float | int]:
    """Student's t-test of mean(values) against a fixed `reference`: the difference, t, df, the
    two-sided p and the one-sided p of mean(values) > reference."""
    if len(values) < 2:
        raise ValueError(f"one_sample_t_test needs at least two values, got {len(values)}")
    x = torch.tensor(values, dtype=torch.float64)
    spread = float(x.var()) / len(values)
    if spread == 0.0:
        raise ValueError(f"one_sample_t_test: the values are constant ({values}); t is undefined")
    diff = float(x.mean()) - float(reference)
    t = diff / math.sqrt(spread)
    df = len(values) - 1
    greater = 1.0 - student_t_cdf(t, df)
    return {"difference": diff, "t": t, "df": df, "p_two_sided": 2.0 * min(greater, 1.0 - greater),
            "p_greater": greater, "n": len(values)}


def inverse_normal_combination(p_values: list[float], sizes: list[float]) -> dict[str, Any]:
    """The inverse-normal combination of one-sided p-values of independent stages: Z = sum
    w_k Phi^-1(1 - p_k) with w_k = sqrt(n_k / sum n), n_k each stage's planned size fixed
    before its data, and the combined p = 1 - Phi(Z). A p of 0 or 1 is clipped to 1e-15 from it."""
    if len(p_values) != len(sizes) or not p_values:
        raise ValueError(f"inverse_normal_combination: {len(p_values)} p-values for "
                         f"{len(sizes)} stage sizes")
    bad = [p for p in p_values if not 0.0 <= p <= 1.0]
    if bad:
        raise ValueError(f"inverse_normal_combination: p-values {bad} are outside [0, 1]")
    if any(not n > 0 for n in sizes):
        raise ValueError(f"inverse_normal_combination: stage sizes {sizes} must be positive")
    normal = statistics.NormalDist()
    weights = [math.sqrt(n / sum(sizes)) for n in sizes]
    z = [normal.inv_cdf(1.0 - min(max(p, 1e-15), 1.0 - 1e-15)) for p in p_values]
    combined = sum(w * zk for w, zk in zip(weights, z))
    return {"z": combined, "p": 1.0 - normal.cdf(combined), "weights": weights, "stage_z": z}


def rank_sum_test(a: list[float], b: list[float]) -> dict[str, float | int]:
    """Wilcoxon-Mann-Whitney test of a against b: U of a (pairs a > b, ties a half), the
    two-sided p (twice the smaller one-sided p) and the one-sided p of a tending to be
    smaller (`p_less`) and larger (`p_greater`), by the exact permutation distribution of the
    rank sum (midranks, so ties and infinities count right), counted by dynamic programming
    over the doubled midranks, which are integers: exact for groups of any size."""
    if not a or not b:
        raise ValueError(f"rank_sum_test needs values in both groups, got {len(a)} and {len(b)}")
    values = [float(v) for v in (*a, *b)]
    if any(math.isnan(v) for v in values):
        raise ValueError(f"rank_sum_test: NaN among {values}")
    order = sorted(range(len(values)), key=values.__getitem__)
    doubled_ranks = [0] * len(values)
    start = 0
    while start < len(order):
        end = start
        while end + 1 < len(order) and values[order[end + 1]] == values[order[start]]:
            end += 1
        for k in range(start, end + 1):
            doubled_ranks[order[k]] = start + end + 2
        start = end + 1
    observed = sum(doubled_ranks[: len(a)])
    # ways[k][s]: subsets of k of the ranks seen so far whose doubled rank sum is s
    ways = [[0] * (sum(doubled_ranks) + 1) for _ in range(len(a) + 1)]
    ways[0][0] = 1
    for rank in doubled_ranks:
        for k in range(len(a), 0, -1):
            row, below = ways[k], ways[k - 1]
            for total in range(len(row) - 1, rank - 1, -1):
                row[total] += below[total - rank]
    splits = math.comb(len(values), len(a))
    p_less = sum(ways[len(a)][: observed + 1]) / splits
    p_greater = sum(ways[len(a)][observed:]) / splits
    u = observed / 2 - len(a) * (len(a) + 1) / 2
    return {"u": u, "p_two_sided": min(1.0, 2.0 * min(p_less, p_greater)), "p_less": p_less,
            "p_greater": p_greater, "n_a": len(a), "n_b": len(b)}


def fisher_exact_test(events_a: int, n_a: int, events_b: int, n_b: int) -> dict[str, float | int]:
    """Fisher's exact test of two proportions, events_a of n_a against events_b of n_b, from the
    hypergeometric distribution of group a's events given the total: the one-sided p of a's
    proportion being smaller (`p_less`) and larger (`p_greater`), and the two-sided p (the
    tables no more probable than the observed one, as scipy's `fisher_exact`)."""
    for name, events, size in (("a", events_a, n_a), ("b", events_b, n_b)):
        if not (isinstance(events, int) and isinstance(size, int) and 0 <= events <= size
                and size > 0):
            raise ValueError(f"fisher_exact_test: group {name} has {events!r} events of "
                             f"{size!r}; need integers 0 <= events <= size, size > 0")
    total = events_a + events_b
    low, high = max(0, total - n_b), min(n_a, total)
    weight = {k: math.comb(n_a, k) * math.comb(n_b, total - k) for k in range(low, high + 1)}
    norm = math.comb(n_a + n_b, total)
    observed = weight[events_a]
    return {"p_less": sum(w for k, w in weight.items() if k <= events_a) / norm,
            "p_greater": sum(w for k, w in weight.items() if k >= events_a) / norm,
            "p_two_sided": sum(w for w in weight.values() if w <= observed) / norm,
            "events_a": events_a, "n_a": n_a, "events_b": events_b, "n_b": n_b}


def student_t_quantile(p: float, df: float) -> float:
    """The t with P(T <= t) = p, for p in (0, 1), by bisection on `student_t_cdf`."""
    if not 0.0 < p < 1.0 or df <= 0:
        raise ValueError(f"student_t_quantile needs 0 < p < 1 and df > 0, got p={p}, df={df}")
    if p < 0.5:
        return -student_t_quantile(1.0 - p, df)
    low, high = 0.0, 1.0
    while student_t_cdf(high, df) < p:
        low, high = high, 2.0 * high
    for _ in range(200):
        middle = 0.5 * (low + high)
        if student_t_cdf(middle, df) < p:
            low = middle
        else:
            high = middle
        if high - low <= 1e-13 * high:
            break
    return 0.5 * (low + high)


def regularized_incomplete_beta(a: float, b: float, x: float) -> float:
    """I_x(a, b) by its continued fraction (Numerical Recipes `betai`), for a, b > 0, x in [0, 1]."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    log_front = (math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b)
                 + a * math.log(x) + b * math.log1p(-x))
    if x < (a + 1.0) / (a + b + 2.0):
        return math.exp(log_front) * _beta_continued_fraction(a, b, x) / a
    return 1.0 - math.exp(log_front) * _beta_continued_fraction(b, a, 1.0 - x) / b


def _beta_continued_fraction(a: float, b: float, x: float, max_terms: int = 500,
                             eps: float = 1e-15) -> float:
    """Modified Lentz evaluation of the continued fraction of I_x(a, b)."""
    tiny = 1e-300
    c, d = 1.0, 1.0 - (a + b) * x / (a + 1.0)
    d = 1.0 / (d if abs(d) > tiny else tiny)
    fraction = d
    for m in range(1, max_terms + 1):
        for numerator in (m * (b - m) * x / ((a + 2 * m - 1) * (a + 2 * m)),
                          -(a + m) * (a + b + m) * x / ((a + 2 * m) * (a + 2 * m + 1))):
            d = 1.0 + numerator * d
            d = 1.0 / (d if abs(d) > tiny else tiny)
            c = 1.0 + numerator / c
            c = c if abs(c) > tiny else tiny
            fraction *= c * d
        if abs(c * d - 1.0) < eps:
            break
    return fraction
