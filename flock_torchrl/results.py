"""flock-eval results as plain data: the metric names, policies grouped by seed and their
statistics over seeds, and JSON files written atomically. Imports no torch."""

from __future__ import annotations

import json
import math
import os
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

from flock_torchrl.stats import one_sample_t_test, summarize_values, welch_test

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

SEED_LABEL = re.compile(r"^(?P<name>.+)_seed(?P<seed>\d+)$")


def over_seeds(results: dict[str, dict[str, dict]]) -> dict[str, dict[str, dict]]:
    """Policies evaluated under several seeds (labels `<name>_seed<k>`, at least two): per M and
    metric, the mean over seeds of the per-seed means and its 95 % Student-t interval."""
    out = {}
    for name, labels in seed_groups(results).items():
        if len(labels) < 2:
            continue
        out[f"{name} ({len(labels)} seeds)"] = {
            m: {metric: summarize_values([_mean_or_nan(results[label][m].get(metric))
                                          for label in labels])
                for metric in METRIC_NAMES}
            for m in results[labels[0]]}
    return out


def seed_groups(results: dict[str, dict[str, dict]]) -> dict[str, list[str]]:
    """The labels `<name>_seed<k>` of `results`, grouped by name."""
    groups: dict[str, list[str]] = {}
    for label in results:
        match = SEED_LABEL.match(label)
        if match:
            groups.setdefault(match["name"], []).append(label)
    return groups


PROTOCOL_KEYS = ("seed", "episodes", "n_agents", "n_obstacles", "task")


def eval_protocol(payload: dict) -> dict:
    """The protocol of a flock-eval metrics.json (its config's layout seed, episodes, N, obstacle
    counts and task) or of a file merged from such runs (its "protocol")."""
    if "protocol" in payload:
        return payload["protocol"]
    return {k: payload["config"].get(k) for k in PROTOCOL_KEYS}


def compare_seed_groups(results: dict[str, dict[str, dict]], name_a: str, name_b: str,
                        metrics: tuple[str, ...] = METRIC_NAMES) -> dict[str, dict[str, dict]]:
    """Per M and metric, Welch's t-test of the per-seed means of policy `name_a` against
    `name_b` (labels `<name>_seed<k>`): the seed is the unit, each seed's mean one sample."""
    groups = seed_groups(results)
    for name in (name_a, name_b):
        if len(groups.get(name, [])) < 2:
            raise ValueError(f"compare_seed_groups: {name!r} needs at least two seeds, has "
                             f"{groups.get(name, [])}; seed groups: {sorted(groups)}")
    out: dict[str, dict[str, dict]] = {}
    for m in results[groups[name_a][0]]:
        out[m] = {}
        for metric in metrics:
            a = [_mean_or_nan(results[label][m].get(metric)) for label in groups[name_a]]
            b = [_mean_or_nan(results[label][m].get(metric)) for label in groups[name_b]]
            if any(math.isnan(v) for v in a + b) or (len(set(a)) == 1 and len(set(b)) == 1):
                continue  # undefined, or both groups constant: no test
            out[m][metric] = welch_test(a, b)
    return out


def seed_group_above_policy(results: dict[str, dict[str, dict]], name: str, policy: str,
                            metrics: tuple[str, ...] = METRIC_NAMES) -> dict[str, dict[str, dict]]:
    """Per M and metric, the one-sample t-test of the per-seed means of policy `name` (labels
    `<name>_seed<k>`) against the mean of the fixed policy `policy` (a controller evaluated once,
    such as apf_tight), with that mean as `reference`."""
    if policy not in results:
        raise ValueError(f"seed_group_above_policy: no policy {policy!r}; labels: "
                         f"{sorted(results)}")
    return _one_sample_tests(results, name, metrics, lambda m, metric: _mean_or_nan(
        results[policy].get(m, {}).get(metric)))


def seed_group_against_value(results: dict[str, dict[str, dict]], name: str, metric: str,
                             value: float) -> dict[str, dict[str, dict]]:
    """Per M, the one-sample t-test of the per-seed means of `metric` of policy `name` against
    the fixed `value` (a target such as F1 0.95), with `p_less` beside `p_greater`."""
    if metric not in METRIC_NAMES:
        raise ValueError(f"seed_group_against_value: no metric {metric!r}; metrics: "
                         f"{list(METRIC_NAMES)}")
    out = _one_sample_tests(results, name, (metric,), lambda _m, _metric: value)
    for per_metric in out.values():
        for test in per_metric.values():
            test["p_less"] = 1.0 - test["p_greater"]
    return out


def _one_sample_tests(results: dict[str, dict[str, dict]], name: str, metrics: tuple[str, ...],
                      reference_of) -> dict[str, dict[str, dict]]:
    labels = seed_groups(results).get(name, [])
    if len(labels) < 2:
        raise ValueError(f"{name!r} needs at least two seeds, has {labels}; seed groups: "
                         f"{sorted(seed_groups(results))}")
    out: dict[str, dict[str, dict]] = {}
    for m in results[labels[0]]:
        out[m] = {}
        for metric in metrics:
            values = [_mean_or_nan(results[label][m].get(metric)) for label in labels]
            reference = reference_of(m, metric)
            if any(math.isnan(v) for v in [*values, reference]) or len(set(values)) == 1:
                continue  # undefined, or the seeds constant: no test
            out[m][metric] = {**one_sample_t_test(values, reference), "reference": reference}
    return out


def _mean_or_nan(entry: dict | None) -> float:
    value = None if entry is None else entry.get("mean")
    return math.nan if value is None else float(value)


def read_json(path: Path | str) -> Any:
    """The JSON in `path`; a missing or malformed file is an error that names it."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError as error:
        raise FileNotFoundError(f"{path} does not exist") from error
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ValueError(f"{path} is not a JSON file: {error}") from error


def write_json_atomic(path: Path | str, payload: dict, indent: int = 2,
                      default: Callable[[Any], Any] | None = None) -> None:
    """Write strict JSON (NaN and infinities as null) through a temporary file, so a crash never
    leaves half a file. `default` converts what json cannot (e.g. `str`); None: raise TypeError."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(json_ready(payload), indent=indent, allow_nan=False, default=default)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def json_ready(value: Any) -> Any:
    """A copy of nested dicts and lists with every non-finite float (NaN, +-inf) as None: strict
    JSON has no such number."""
    if isinstance(value, dict):
        return {k: json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_ready(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
