import json
import math
import statistics
import subprocess
import sys

import pytest
import torch
from tensordict import TensorDict

from flock_torchrl.dynamics import ARRIVED, COLLIDED, FLYING
from flock_torchrl.envs import FlockingEnv
from flock_torchrl.metrics import (aggregate, collision_causes, evaluate_metrics,
                                   per_episode_metrics, summarize)
from flock_torchrl.results import METRIC_NAMES, read_json, write_json_atomic
from flock_torchrl.stats import (fisher_exact_test, inverse_normal_combination, one_sample_t_test,
                                 rank_sum_test, student_t_quantile, summarize_values, welch_test)
from flock_torchrl.task import TaskConfig

STATE_KEYS = (("agents", "pos"), ("agents", "vel"), ("agents", "status"),
              ("agents", "has_collided"), "target_pos", "obstacle_pos", "obstacle_radius")
F, A, C = FLYING, ARRIVED, COLLIDED

# Two hand-built episodes of 3 UAVs and 3 steps (index 0 = state after reset).
# Episode 0: UAV 0 moves 0.05 twice and arrives at step 2, UAV 1 collides at step 1 (next to
# UAV 0, so it must not count as a neighbour), UAV 2 flies on, 0.05 from UAV 0 at step 1 (out of
# range d2) and alone from step 2 on (steps that do not count for F9).
# Episode 1: a line of 3 flying UAVs, 0.03 and 0.06 apart (steps 1, 2: disconnected), then
# 0.03 and 0.03 (step 3: connected only through UAV 1); UAV 2 collides without crashing.
EPISODES = [
    {
        "pos": [[(0.0, 0.0), (0.03, 0.0), (0.0, 0.04)],
                [(0.03, 0.04), (0.03, 0.03), (0.03, 0.09)],
                [(0.06, 0.08), (0.03, 0.03), (0.03, 0.20)],
                [(0.06, 0.08), (0.03, 0.03), (0.03, 0.20)]],
        "vel": [[(0.15, 0.0), (0.15, 0.0), (0.15, 0.0)],
                [(0.3, 0.0), (0.0, 0.0), (0.0, 0.3)],
                [(0.0, 0.0), (0.0, 0.0), (0.0, 0.15)],
                [(0.0, 0.0), (0.0, 0.0), (0.0, 0.0)]],
        "status": [[F, F, F], [F, C, F], [A, C, F], [A, C, F]],
        "has_collided": [[0, 0, 0], [0, 1, 0], [0, 1, 0], [0, 1, 0]],
    },
    {
        "pos": [[(0.0, 0.0), (0.03, 0.0), (0.09, 0.0)],
                [(0.0, 0.01), (0.03, 0.01), (0.09, 0.01)],
                [(0.0, 0.02), (0.03, 0.02), (0.09, 0.02)],
                [(0.0, 0.03), (0.03, 0.03), (0.06, 0.03)]],
        "vel": [[(0.15, 0.0), (0.15, 0.0), (0.15, 0.0)],
                [(0.3, 0.0), (0.3, 0.0), (-0.3, 0.0)],
                [(0.3, 0.0), (0.3, 0.0), (-0.3, 0.0)],
                [(0.0, 0.0), (0.0, 0.0), (0.0, 0.0)]],
        "status": [[F, F, F], [F, F, F], [F, F, F], [F, F, F]],
        "has_collided": [[0, 0, 0], [0, 0, 0], [0, 0, 1], [0, 0, 1]],
    },
]

# Hand-computed (episode 0, episode 1).
EXPECTED = {
    "F1_arrival_rate": (1 / 3, 0.0),
    # ep 0: ||(0.3, 0.3)|| / 0.6 for UAVs 0 and 2 at step 1; ep 1: (1 + 1 + 1/3) / 3 at steps 1, 2,
    # step 3 has only zero denominators.
    "F2_velocity_consistency": (math.sqrt(2) / 2, 7 / 9),
    "F3_collision_rate": (1 / 3, 1 / 3),
    "F4_stray_rate": (1 / 3, 1.0),
    "F5_travel_distance": (0.1, math.nan),
    "F6_arrival_time": (2.0, math.nan),
    # ep 1: per UAV mean distance to both others (0.06, 0.045, 0.075) at steps 1, 2,
    # (0.045, 0.03, 0.045) at step 3.
    "F7_neighbour_distance": (0.05, (6 * 0.06 + 3 * 0.04) / 9),
    # ep 0: speeds 0.3, 0.3 (step 1), 0.15 and 0 (UAV 2 at steps 2, 3).
    "F8_normalized_velocity": ((1 + 1 + 0.5 + 0) / 4, 6 / 9),
    "F9_connectivity": (0.0, 1 / 3),
}


def hand_built_trajectory() -> TensorDict:
    def field(name, dtype):
        return torch.tensor([episode[name] for episode in EPISODES], dtype=dtype)

    pos = field("pos", torch.float32)
    e, t1, n = pos.shape[:3]
    agents = TensorDict({"pos": pos, "vel": field("vel", torch.float32),
                         "status": field("status", torch.long),
                         "has_collided": field("has_collided", torch.bool)},
                        batch_size=(e, t1, n))
    return TensorDict({"agents": agents, "target_pos": torch.zeros(e, t1, 2),
                       "obstacle_pos": torch.zeros(e, t1, 0, 2),
                       "obstacle_radius": torch.zeros(e, t1, 0)}, batch_size=(e, t1))


def rollout(env: FlockingEnv, td: TensorDict, steps: int, action) -> TensorDict:
    """The states from `td` on over `steps` steps of a constant action, batch [E, steps + 1]."""
    states = [td.select(*STATE_KEYS)]
    for _ in range(steps):
        td["agents", "action"] = torch.as_tensor(action, dtype=torch.float32).expand(
            env.num_envs, env.n_agents, 2).clone()
        td = env.step(td)["next"]
        states.append(td.select(*STATE_KEYS))
    return torch.stack(states, dim=1)


@pytest.fixture(scope="module")
def straight_flight():
    """Every UAV at full speed, never steering, crash on, 150 steps of 8 random layouts."""
    env = FlockingEnv(num_envs=8, seed=0)
    return env.task, per_episode_metrics(rollout(env, env.reset(), env.task.max_steps, [1.0, 0.0]),
                                         env.task)


# ---------------------------------------------------------------- hand-built trajectory
@pytest.mark.parametrize("name", METRIC_NAMES)
def test_hand_built_trajectory_metric(name):
    values = per_episode_metrics(hand_built_trajectory(), TaskConfig(n_agents=3))[name]
    torch.testing.assert_close(values, torch.tensor(EXPECTED[name]), equal_nan=True,
                               atol=1e-6, rtol=1e-5)


def test_neighbour_distance_uses_only_k_nearest():
    values = per_episode_metrics(hand_built_trajectory(), TaskConfig(n_agents=3, n_neighbours=1))
    # ep 1 nearest neighbours: 0.03, 0.03, 0.06 at steps 1, 2; 0.03 each at step 3
    assert values["F7_neighbour_distance"][1].item() == pytest.approx((6 * 0.04 + 3 * 0.03) / 9)


def test_travel_distance_stops_at_the_arrival_state():
    traj = hand_built_trajectory()
    traj["agents", "pos"][0, 3, 0] = torch.tensor([0.5, 0.5])
    values = per_episode_metrics(traj, TaskConfig(n_agents=3))
    assert values["F5_travel_distance"][0].item() == pytest.approx(0.1)


def test_connectivity_is_undefined_without_two_flying_uavs():
    traj = hand_built_trajectory()
    traj["agents", "status"][0, 1:, 2] = COLLIDED
    values = per_episode_metrics(traj, TaskConfig(n_agents=3))
    assert math.isnan(values["F9_connectivity"][0].item())


def test_metrics_ignore_the_reset_state():
    traj = hand_built_trajectory()
    traj["agents", "vel"][:, 0] = 10.0
    values = per_episode_metrics(traj, TaskConfig(n_agents=3))
    torch.testing.assert_close(values["F8_normalized_velocity"],
                               torch.tensor(EXPECTED["F8_normalized_velocity"]))


def test_every_metric_is_one_value_per_episode():
    values = per_episode_metrics(hand_built_trajectory(), TaskConfig(n_agents=3))
    assert tuple(values) == METRIC_NAMES
    assert all(v.shape == (2,) and v.is_floating_point() for v in values.values())


# ---------------------------------------------------------------- aggregation
def test_episodes_without_arrival_are_left_out_of_travel_and_arrival_time():
    summary = aggregate(per_episode_metrics(hand_built_trajectory(), TaskConfig(n_agents=3)))
    assert summary["episodes"] == 2
    assert summary["episodes_without_arrival"] == 1
    assert summary["F5_travel_distance"]["n"] == 1
    assert summary["F5_travel_distance"]["mean"] == pytest.approx(0.1)
    assert summary["F6_arrival_time"]["mean"] == pytest.approx(2.0)


# the episodes' summary (tensors) and the seeds' summary (plain numbers) give the same figures
SUMMARIES = pytest.mark.parametrize("summary_of", [
    lambda values: summarize(torch.tensor(values)), summarize_values], ids=["tensor", "list"])


@SUMMARIES
def test_single_episode_has_no_interval(summary_of):
    summary = summary_of([0.4, math.nan])
    assert summary["n"] == 1 and summary["mean"] == pytest.approx(0.4)
    assert math.isnan(summary["ci95"]) and math.isnan(summary["low"])


@SUMMARIES
def test_no_episode_has_no_mean(summary_of):
    summary = summary_of([math.nan, math.nan])
    assert summary["n"] == 0 and math.isnan(summary["mean"])


@SUMMARIES
def test_interval_is_student_t_over_episodes(summary_of):
    summary = summary_of([1.0, 2.0, 3.0, 4.0, math.nan])
    half_width = 3.182446 * math.sqrt(5 / 3) / math.sqrt(4)  # t_{0.975, 3} s / sqrt(n)
    assert summary["n"] == 4 and summary["mean"] == pytest.approx(2.5)
    assert summary["ci95"] == pytest.approx(half_width, rel=1e-5)
    assert summary["low"] == pytest.approx(2.5 - half_width, rel=1e-5)
    assert summary["high"] == pytest.approx(2.5 + half_width, rel=1e-5)


def test_results_json_is_strict_and_a_failed_write_keeps_the_file(tmp_path):
    path = tmp_path / "out.json"
    write_json_atomic(path, {"a": [1.0, math.nan, {"b": -math.inf}], "c": (math.inf,)})
    assert json.loads(path.read_text()) == {"a": [1.0, None, {"b": None}], "c": [None]}
    with pytest.raises(TypeError):
        write_json_atomic(path, {"a": object()})
    assert json.loads(path.read_text())["a"][0] == 1.0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.json"]
    assert read_json(path)["a"][0] == 1.0
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ValueError, match="bad.json is not a JSON file"):
        read_json(tmp_path / "bad.json")
    with pytest.raises(FileNotFoundError, match="missing.json does not exist"):
        read_json(tmp_path / "missing.json")


def test_results_and_statistics_import_no_torch():
    """The launch scripts that only read results (merging seeds, tests over seeds) start without
    torch, torchrl or matplotlib."""
    code = ("import sys; import flock_torchrl.results, flock_torchrl.stats; "
            "heavy = sorted({'torch', 'torchrl', 'tensordict', 'matplotlib'} & set(sys.modules)); "
            "assert not heavy, heavy")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 0, result.stderr


def test_evaluate_metrics_is_strict_json_with_none_for_nan():
    summary = evaluate_metrics(hand_built_trajectory(), TaskConfig(n_agents=3))
    text = json.dumps(summary, allow_nan=False)
    assert json.loads(text)["F5_travel_distance"]["ci95"] is None


# ---------------------------------------------------------------- Student t quantile
@pytest.mark.parametrize("df, expected", [(1, 12.706), (5, 2.571), (10, 2.228), (30, 2.042),
                                          (100, 1.984)])
def test_t_quantile_table_values(df, expected):
    assert student_t_quantile(0.975, df) == pytest.approx(expected, abs=5e-4)


@pytest.mark.parametrize("p", [0.6, 0.9, 0.975, 0.999])
def test_t_quantile_matches_closed_forms_for_one_and_two_degrees_of_freedom(p):
    assert student_t_quantile(p, 1) == pytest.approx(math.tan(math.pi * (p - 0.5)), rel=1e-9)
    assert student_t_quantile(p, 2) == pytest.approx((2 * p - 1) / math.sqrt(2 * p * (1 - p)),
                                                     rel=1e-9)


def test_t_quantile_is_antisymmetric():
    assert student_t_quantile(0.025, 7) == pytest.approx(-student_t_quantile(0.975, 7))


def test_welch_test_matches_the_closed_form_of_two_degrees_of_freedom():
    # equal variances and sizes: df = 2 (n - 1) = 2, where P(T <= t) = 1/2 + t / (2 sqrt(2 + t^2))
    result = welch_test([1.0, 3.0], [0.0, 2.0])
    t = 1.0 / math.sqrt(2.0)
    assert result["difference"] == pytest.approx(1.0) and result["t"] == pytest.approx(t)
    assert result["df"] == pytest.approx(2.0)
    assert result["p_greater"] == pytest.approx(0.5 - t / (2 * math.sqrt(2 + t * t)), rel=1e-9)
    assert result["p_two_sided"] == pytest.approx(2 * result["p_greater"], rel=1e-9)
    assert welch_test([0.0, 2.0], [1.0, 3.0])["p_greater"] == pytest.approx(1 - result["p_greater"])


def test_welch_test_matches_scipy_with_unequal_variances():
    stats = pytest.importorskip("scipy.stats")
    a, b = [0.936, 0.936, 0.923, 0.959, 0.902], [0.962, 0.892, 0.927]
    result = welch_test(a, b)
    reference = stats.ttest_ind(a, b, equal_var=False)
    assert result["t"] == pytest.approx(float(reference.statistic), rel=1e-9)
    assert result["p_two_sided"] == pytest.approx(float(reference.pvalue), rel=1e-7)
    greater = stats.ttest_ind(a, b, equal_var=False, alternative="greater")
    assert result["p_greater"] == pytest.approx(float(greater.pvalue), rel=1e-7)


def test_welch_test_refuses_too_few_values_and_constant_groups():
    with pytest.raises(ValueError, match="at least two values per group, got 1 and 2"):
        welch_test([0.9], [0.8, 0.7])
    with pytest.raises(ValueError, match="both groups are constant"):
        welch_test([0.9, 0.9], [0.8, 0.8])


def test_one_sample_t_test_matches_the_closed_form_of_one_degree_of_freedom_and_scipy():
    # two values: df = 1, where P(T <= t) = 1/2 + atan(t) / pi
    result = one_sample_t_test([0.9, 1.0], 0.9)
    t = 0.05 / (math.sqrt(0.005) / math.sqrt(2))
    assert result["t"] == pytest.approx(t) and result["df"] == 1
    assert result["p_greater"] == pytest.approx(0.5 - math.atan(t) / math.pi, rel=1e-9)
    with pytest.raises(ValueError, match="at least two values, got 1"):
        one_sample_t_test([0.9], 0.8)
    with pytest.raises(ValueError, match="constant"):
        one_sample_t_test([0.9, 0.9], 0.8)
    stats = pytest.importorskip("scipy.stats")
    values = [0.927, 0.957, 0.933, 0.961, 0.978, 0.967]
    reference = stats.ttest_1samp(values, 0.944, alternative="greater")
    assert one_sample_t_test(values, 0.944)["p_greater"] == pytest.approx(
        float(reference.pvalue), rel=1e-7)


def test_inverse_normal_combination_of_two_equal_stages():
    # z = Phi^-1(0.9) in both stages, weights 1/sqrt(2): Z = sqrt(2) z
    z = statistics.NormalDist().inv_cdf(0.9)
    result = inverse_normal_combination([0.1, 0.1], [6, 6])
    assert result["z"] == pytest.approx(math.sqrt(2) * z)
    assert result["p"] == pytest.approx(1 - statistics.NormalDist().cdf(math.sqrt(2) * z))
    assert result["p"] < 0.05  # two stages of p 0.1 each combine below 0.05
    # weights from the planned sizes: a stage four times as large weighs twice as much
    assert inverse_normal_combination([0.5, 0.2], [1, 4])["weights"] == pytest.approx(
        [math.sqrt(0.2), math.sqrt(0.8)])
    assert inverse_normal_combination([0.5, 0.5], [3, 3])["p"] == pytest.approx(0.5)
    with pytest.raises(ValueError, match=r"p-values \[1.5\] are outside"):
        inverse_normal_combination([0.1, 1.5], [6, 6])
    with pytest.raises(ValueError, match="2 p-values for 1 stage sizes"):
        inverse_normal_combination([0.1, 0.2], [6])
    with pytest.raises(ValueError, match=r"stage sizes \[6, 0\] must be positive"):
        inverse_normal_combination([0.1, 0.2], [6, 0])


def test_rank_sum_test_matches_scipy_exact_mann_whitney():
    stats = pytest.importorskip("scipy.stats")
    a, b = [0.15, 0.30, 0.35, 0.40, 0.45, 0.50], [0.31, 0.80, 0.41, 0.46, 0.451, 0.9, 0.7]
    result = rank_sum_test(a, b)
    for alternative, key in (("two-sided", "p_two_sided"), ("less", "p_less"),
                             ("greater", "p_greater")):
        reference = stats.mannwhitneyu(a, b, method="exact", alternative=alternative)
        assert result[key] == pytest.approx(float(reference.pvalue), rel=1e-12)
    assert result["u"] == float(stats.mannwhitneyu(a, b, method="exact").statistic)


def test_rank_sum_test_counts_ties_and_infinities_by_midranks():
    # ranks 1, 2.5, 2.5 | 4, 5.5, 5.5 (the two infinities tie); of the 20 splits, one has a
    # rank sum <= 6 (the observed), and 19 have >= 6
    result = rank_sum_test([1.0, 2.0, 2.0], [3.0, math.inf, math.inf])
    assert result["u"] == 0.0
    assert result["p_less"] == pytest.approx(1 / 20) and result["p_greater"] == 1.0
    assert result["p_two_sided"] == pytest.approx(2 / 20)
    with pytest.raises(ValueError, match="values in both groups, got 0 and 1"):
        rank_sum_test([], [1.0])
    with pytest.raises(ValueError, match="NaN among"):
        rank_sum_test([math.nan], [1.0])


def test_rank_sum_test_counts_every_split_of_large_groups_with_ties():
    """12 + 12 values, 2704156 splits, ties and infinities among them: the dynamic programme
    gives the p of enumerating every split by brute force, and scipy's exact test without ties."""
    import itertools

    a = [150528.0, 200704.0, 250880.0, 250880.0, 301056.0, 351232.0, 351232.0, 351232.0,
         401408.0, 451584.0, 501760.0, math.inf]
    b = [250880.0, 301056.0, 401408.0, 451584.0, 451584.0, 551936.0, math.inf, math.inf,
         math.inf, 351232.0, 602112.0, math.inf]
    result = rank_sum_test(a, b)
    values = a + b
    ranks = {v: sum(w < v for w in values) + (sum(w == v for w in values) + 1) / 2 for v in values}
    observed = sum(ranks[v] for v in a)
    lower = upper = splits = 0
    for chosen in itertools.combinations([ranks[v] for v in values], len(a)):
        total = sum(chosen)
        lower += total <= observed + 1e-9
        upper += total >= observed - 1e-9
        splits += 1
    assert splits == math.comb(24, 12)
    assert result["p_less"] == pytest.approx(lower / splits, rel=1e-12)
    assert result["p_greater"] == pytest.approx(upper / splits, rel=1e-12)
    stats = pytest.importorskip("scipy.stats")
    a, b = [float(k) for k in range(0, 24, 2)], [float(k) + 3.5 for k in range(0, 24, 2)]
    reference = stats.mannwhitneyu(a, b, method="exact", alternative="less")
    assert rank_sum_test(a, b)["p_less"] == pytest.approx(float(reference.pvalue), rel=1e-10)


def test_fisher_exact_test_sums_the_hypergeometric_tables():
    # 0 of 10 against 3 of 10: the one table with a's count <= 0 has C(10,0) C(10,3) / C(20,3)
    result = fisher_exact_test(0, 10, 3, 10)
    assert result["p_less"] == pytest.approx(math.comb(10, 3) / math.comb(20, 3))
    assert result["p_greater"] == 1.0
    # both groups alike: each one-sided p includes the observed table, so both exceed 1/2
    even = fisher_exact_test(2, 6, 2, 6)
    assert even["p_less"] > 0.5 and even["p_greater"] > 0.5 and even["p_two_sided"] == 1.0
    for bad, message in (((-1, 5, 0, 5), "group a has -1 events of 5"),
                         ((3, 2, 0, 5), "group a has 3 events of 2"),
                         ((0, 5, 1, 0), "group b has 1 events of 0"),
                         ((0, 5, 1.0, 5), "group b has 1.0 events of 5")):
        with pytest.raises(ValueError, match=message):
            fisher_exact_test(*bad)


def test_fisher_exact_test_matches_scipy():
    stats = pytest.importorskip("scipy.stats")
    for table in ((4, 36, 14, 36), (1, 12, 5, 12), (0, 10, 3, 10), (7, 9, 2, 11), (3, 8, 3, 8)):
        events_a, n_a, events_b, n_b = table
        result = fisher_exact_test(*table)
        contingency = [[events_a, n_a - events_a], [events_b, n_b - events_b]]
        for alternative, key in (("less", "p_less"), ("greater", "p_greater"),
                                 ("two-sided", "p_two_sided")):
            reference = stats.fisher_exact(contingency, alternative=alternative).pvalue
            assert result[key] == pytest.approx(float(reference), rel=1e-10), (table, key)


# ---------------------------------------------------------------- real environment
def test_with_crash_every_uav_arrives_collides_or_strays(straight_flight):
    _, values = straight_flight
    outcomes = values["F1_arrival_rate"] + values["F3_collision_rate"] + values["F4_stray_rate"]
    assert values["F1_arrival_rate"].sum() > 0 and values["F3_collision_rate"].sum() > 0
    torch.testing.assert_close(outcomes, torch.ones(8))


def test_full_speed_flight_has_normalized_velocity_one(straight_flight):
    _, values = straight_flight
    torch.testing.assert_close(values["F8_normalized_velocity"], torch.ones(8))


def test_parallel_flight_has_velocity_consistency_one(straight_flight):
    _, values = straight_flight
    torch.testing.assert_close(values["F2_velocity_consistency"], torch.ones(8))


def test_without_crash_a_collided_uav_counts_as_collided_and_stray(make_scene):
    # two UAVs side by side, an obstacle straight ahead of both
    env, td = make_scene([[[0.0, 0.0], [0.0, 0.03]]], [0.9, 0.015], [[0.2, 0.015]], [0.1],
                         crash_on_collision=False)
    traj = rollout(env, td, 20, [1.0, 0.0])
    values = per_episode_metrics(traj, env.task)
    assert values["F3_collision_rate"].item() == 1.0
    assert values["F4_stray_rate"].item() == 1.0


def test_collision_causes_name_the_obstacle(make_scene):
    # two UAVs side by side, 0.03 apart (> d1), an obstacle straight ahead of both
    env, td = make_scene([[[0.0, 0.0], [0.0, 0.03]]], [0.9, 0.015], [[0.2, 0.015]], [0.1])
    causes = collision_causes(rollout(env, td, 20, [1.0, 0.0]), env.task)
    assert causes["F3_with_obstacle"].item() == 1.0 and causes["F3_with_uav"].item() == 0.0


def test_collision_causes_name_the_other_uav(make_scene):
    # two UAVs head-on along x, the obstacle far off their line
    env, td = make_scene([[[0.0, 0.0], [0.2, 0.0]]], [0.1, 0.5], [[0.1, -0.5]], [0.05])
    heading = torch.tensor([[0.0, math.pi]])
    td["agents", "heading"] = heading
    td["agents", "vel"] = torch.stack((heading.cos(), heading.sin()), -1) * env.task.v_max
    td = env.reset(td, set_state=True, set_motion=True)
    causes = collision_causes(rollout(env, td, 20, [1.0, 0.0]), env.task)
    assert causes["F3_with_uav"].item() == 1.0 and causes["F3_with_obstacle"].item() == 0.0


def test_every_crash_of_straight_flight_has_a_cause():
    env = FlockingEnv(num_envs=8, seed=0)
    traj = rollout(env, env.reset(), env.task.max_steps, [1.0, 0.0])
    causes, crashed = collision_causes(traj, env.task), per_episode_metrics(traj, env.task)
    assert causes["F3_with_obstacle"].sum() > 0
    assert (causes["F3_with_uav"] + causes["F3_with_obstacle"] >= crashed["F3_collision_rate"]).all()
    assert (causes["F3_with_uav"] <= crashed["F3_collision_rate"]).all()
    assert (causes["F3_with_obstacle"] <= crashed["F3_collision_rate"]).all()
