"""Statistics on plain Python numbers: 95% intervals, Student's t, and the tests the launch
scripts run over seeds. Imports no torch, so scripts that only read results start at once."""

from __future__ import annotations

import math
import statistics
from typing import Any

CONFIDENCE = 0.95


def interval(mean: float, std: float, n: int) -> dict[str, float | int]:
    """Mean, 95% Student-t half-width t_{0.975, n-1} std / sqrt(n), its bounds and the count n;
    the half-width is NaN for n < 2."""
    half_width = math.nan
    if n >= 2:
        half_width = student_t_quantile(0.5 + CONFIDENCE / 2, n - 1) * std / math.sqrt(n)
    return {"mean": mean, "ci95": half_width, "low": mean - half_width,
            "high": mean + half_width, "n": n}


def summarize_values(values: list[float]) -> dict[str, float | int]:
    """`interval` of the non-NaN entries of `values` (mean NaN when none is left)."""
    kept = [float(v) for v in values if not math.isnan(v)]
    mean = statistics.fmean(kept) if kept else math.nan
    return interval(mean, statistics.stdev(kept) if len(kept) >= 2 else math.nan, len(kept))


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
    va, vb = statistics.variance(a) / len(a), statistics.variance(b) / len(b)
    diff = statistics.fmean(a) - statistics.fmean(b)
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
    spread = statistics.variance(values) / len(values)
    if spread == 0.0:
        raise ValueError(f"one_sample_t_test: the values are constant ({values}); t is undefined")
    diff = statistics.fmean(values) - float(reference)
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
