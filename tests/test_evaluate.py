import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from tensordict import TensorDict

from flock_torchrl import CONF_DIR
from flock_torchrl.evaluate import EvalConfigError, config_from_hydra, evaluate, load_policy
from flock_torchrl.metrics import evaluate_metrics
from flock_torchrl.results import METRIC_NAMES
from flock_torchrl.task import TaskConfig


def eval_config(*overrides):
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        return config_from_hydra(compose("eval", overrides=list(overrides)))


def test_default_config_is_the_paper_protocol():
    cfg = eval_config()
    assert cfg.episodes == 500 and cfg.n_obstacles == [5, 6, 7, 8, 9, 10] and cfg.n_agents == 6
    assert {"greedy", "apf_tight", "apf_spread", "olfati_saber"} <= set(cfg.policies)


@pytest.mark.parametrize("override, named", [
    ("episodes=0", "episodes"), ("n_obstacles=[5,-1]", "n_obstacles"),
    ("policies=[no_such_policy]", "no_such_policy"), ("+task.v_min=2.0", "v_min"),
    ("+task.crash_on_collision=false", "crash_on_collision"), ("batch_size=0", "batch_size"),
    ("+unknown_key=1", "unknown_key"), ("episodes=many", "episodes"),
    ("+task.n_agents=3", "task.n_agents=3: set n_agents instead"),
    ("+task.dt=abc", "dt='abc' must be a finite number"),
    ("seed=-5", "seed=-5 must be >= 1000000"), ("scene_seed=-1", "scene_seed=-1 must be >= 0"),
    ("device=foo", "device='foo' is not a torch device"),
    ("policies=[os:getcwd]", "policy 'os:getcwd': getcwd.task. failed"),
    ("policies=[math:pi]", "policy 'math:pi' gave float, not a torch.nn.Module"),
    (f"policies=[{Path(__file__).parent.parent}/results/train_r200/bcddpg_seed2_best.pt] n_agents=4",
     "reads observation blocks of sizes .*'obs_neighbours': .25, 15."),
    (f"policies=[{Path(__file__).parent.parent}/results/twin/bcddpg_twin_seed2_learner.pt]",
     "bcddpg_twin_seed2_learner.pt is not a trained policy"),
])
def test_bad_settings_are_named_before_any_episode(override, named, tmp_path):
    with pytest.raises(EvalConfigError, match=named):
        cfg = eval_config(*override.split())
        for spec in cfg.policies:
            load_policy(spec, cfg.task_for(cfg.n_obstacles[0]))
    assert not any(tmp_path.iterdir())


def test_policy_from_a_module_path_is_accepted():
    from flock_torchrl.policies import GreedyPolicy

    policy = load_policy("flock_torchrl.policies.greedy:GreedyPolicy", TaskConfig())
    assert isinstance(policy.module, GreedyPolicy) and policy.label == "GreedyPolicy"


def test_a_labelled_policy_keeps_its_label_and_a_bad_label_is_named():
    cfg = eval_config("policies=['tight=apf_tight',apf_tight]")
    loaded = [load_policy(spec, TaskConfig()) for spec in cfg.policies]
    assert [p.label for p in loaded] == ["tight", "apf_tight"]
    assert type(loaded[0].module) is type(loaded[1].module)
    with pytest.raises(EvalConfigError, match="a b"):
        load_policy("a b=apf_tight", TaskConfig())
    with pytest.raises(EvalConfigError, match="no_such"):
        load_policy("tight=no_such", TaskConfig())


def test_evaluation_writes_metrics_report_figures_and_trajectories(tmp_path):
    cfg = eval_config("policies=[greedy,apf_spread]", "n_obstacles=[5,7]", "episodes=6",
                      "batch_size=4", "scene_obstacles=5")
    results = evaluate(cfg, tmp_path)
    payload = json.loads((tmp_path / "metrics.json").read_text())
    assert set(payload["metrics"]) == {"greedy", "apf_spread"}
    assert set(payload["metrics"]["greedy"]) == {"5", "7"}
    assert set(METRIC_NAMES) <= set(payload["metrics"]["greedy"]["5"])
    for name in ("report.md", "metrics_vs_obstacles.png", "scene_trajectories.png"):
        assert (tmp_path / name).stat().st_size > 0
    assert "apf_spread" in (tmp_path / "report.md").read_text()
    traj = TensorDict.load_memmap(tmp_path / "trajectories" / "apf_spread" / "M7")
    assert traj.batch_size == (6, 151)
    recomputed = evaluate_metrics(traj, TaskConfig(n_obstacles=7))
    assert recomputed["F1_arrival_rate"] == results["apf_spread"]["7"]["F1_arrival_rate"]


def test_every_policy_flies_the_same_layouts(tmp_path):
    cfg = eval_config("policies=[greedy,random]", "n_obstacles=[6]", "episodes=3")
    evaluate(cfg, tmp_path)
    a = TensorDict.load_memmap(tmp_path / "trajectories" / "greedy" / "M6")
    b = TensorDict.load_memmap(tmp_path / "trajectories" / "random" / "M6")
    assert torch.equal(a["obstacle_pos"][:, 0], b["obstacle_pos"][:, 0])
    assert torch.equal(a["agents", "pos"][:, 0], b["agents", "pos"][:, 0])


def test_flock_eval_command_runs_end_to_end(tmp_path):
    out = tmp_path / "run"
    result = subprocess.run(
        [sys.executable, "-m", "flock_torchrl.evaluate", "policies=[apf_tight]",
         "n_obstacles=[6]", "episodes=2", f"hydra.run.dir={out}"],
        capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    assert (out / "metrics.json").exists() and (out / "report.md").exists()


def test_flock_eval_check_only_loads_the_policies_and_flies_nothing(tmp_path):
    def check(*overrides):
        return subprocess.run([sys.executable, "-m", "flock_torchrl.evaluate", *overrides,
                               "check_only=true", f"hydra.run.dir={tmp_path / 'run'}"],
                              capture_output=True, text=True, timeout=300)

    result = check("policies=[apf_tight,olfati_saber]", "n_obstacles=[6]")
    assert result.returncode == 0, result.stderr[-2000:]
    assert "settings valid (2 policies" in result.stdout
    assert not (tmp_path / "run" / "metrics.json").exists()
    missing = tmp_path / "no_such_run"
    result = check(f"policies=[apf_tight,{missing}]")
    assert result.returncode != 0 and str(missing) in result.stderr
    # a bad setting: one line that names it, no traceback
    result = check("episodes=0")
    assert result.returncode == 2
    assert "evaluate.py: error: episodes=0 must be >= 1" in result.stderr
    assert "Traceback" not in result.stderr


def test_policies_under_several_seeds_are_summarized_over_seeds():
    from flock_torchrl.results import over_seeds

    def entry(value):
        return {"mean": value, "ci95": 0.0, "low": value, "high": value, "n": 10}

    results = {f"bcddpg_seed{k}": {"6": {m: entry(0.5 + 0.1 * k) for m in METRIC_NAMES}}
               for k in range(3)}
    results["apf_tight"] = {"6": {m: entry(0.9) for m in METRIC_NAMES}}
    summary = over_seeds(results)
    assert list(summary) == ["bcddpg (3 seeds)"]
    f1 = summary["bcddpg (3 seeds)"]["6"]["F1_arrival_rate"]
    assert f1["mean"] == pytest.approx(0.6) and f1["n"] == 3
    assert f1["ci95"] == pytest.approx(4.302653 * 0.1 / 3 ** 0.5, rel=1e-4)


def test_learning_curves_are_drawn_from_the_run_logs(tmp_path):
    from flock_torchrl.report import plot_learning_curves, read_scalar

    scalars = tmp_path / "run" / "logs" / "train" / "scalars"
    (scalars / "eval").mkdir(parents=True)
    (scalars / "eval" / "F1_arrival_rate.csv").write_text("1024,0.1\n2048,0.5\n")
    (scalars / "train_seconds.csv").write_text("1024,30.0\n2048,60.0\n")
    assert read_scalar(tmp_path / "run", "eval/F1_arrival_rate") == [(1024, 0.1), (2048, 0.5)]
    plot_learning_curves({"bcddpg": tmp_path / "run"}, tmp_path / "curves.png")
    assert (tmp_path / "curves.png").stat().st_size > 0
