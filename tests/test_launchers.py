"""Hydra launchers as config: a two-seed sweep through submitit (its local executor, as a Slurm
sweep runs) and through joblib, each run in its own process."""

import contextlib
import io
import runpy
import subprocess
import sys
import traceback
from pathlib import Path

import pytest
import torch
import yaml
from hydra import compose, initialize_config_dir

from flock_torchrl import CONF_DIR
from test_training import TINY


def run_script(script, *args, in_process=True) -> subprocess.CompletedProcess:
    """`python script args`: its exit status, stdout and stderr. In this process by default, as
    the interpreter runs a script (its folder first on sys.path, `SystemExit` as the status), so
    a call does not pay for importing torch again; `in_process=False` starts a real process."""
    argv = [str(script), *map(str, args)]
    if not in_process:
        return subprocess.run([sys.executable, *argv], capture_output=True, text=True,
                              timeout=600)
    stdout, stderr, status = io.StringIO(), io.StringIO(), 0
    saved_argv, saved_path = sys.argv, sys.path[:]
    sys.argv, sys.path[:0] = argv, [str(Path(script).parent)]
    try:
        with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
            try:
                runpy.run_path(str(script), run_name="__main__")
            except SystemExit as stop:
                if isinstance(stop.code, str):
                    print(stop.code, file=sys.stderr)
                status = stop.code if isinstance(stop.code, int) else int(stop.code is not None)
            except Exception:  # reported as the interpreter reports an uncaught error
                traceback.print_exc()
                status = 1
    finally:
        sys.argv, sys.path[:] = saved_argv, saved_path
    return subprocess.CompletedProcess(argv, status, stdout.getvalue(), stderr.getvalue())


@pytest.mark.parametrize("launcher, marker", [("local", ".submitit"), ("parallel", None)])
def test_two_seed_sweep_through_a_launcher(launcher, marker, tmp_path):
    sweep = tmp_path / "sweep"
    result = subprocess.run(
        [sys.executable, "-m", "flock_torchrl.train", "-m", f"hydra/launcher={launcher}",
         "seed=0,1", *TINY, "experiment.total_frames=256", f"hydra.sweep.dir={sweep}"],
        capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    runs = sorted(p.name for p in sweep.iterdir() if (p / "policy.pt").exists())
    assert runs == ["0_bcddpg_n6_seed0", "1_bcddpg_n6_seed1"]
    if marker is not None:  # submitit wrote its job folders: the jobs ran through it
        assert any((sweep / marker).iterdir())
    a = torch.load(sweep / runs[0] / "policy.pt", weights_only=False)["actor"]
    b = torch.load(sweep / runs[1] / "policy.pt", weights_only=False)["actor"]
    assert any(not torch.equal(a[k], b[k]) for k in a)


def test_slurm_preset_composes_with_the_project_defaults():
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose("config", overrides=["hydra/launcher=slurm"], return_hydra_config=True)
    launcher = cfg.hydra.launcher
    assert launcher._target_.endswith("SlurmLauncher")
    assert (launcher.timeout_min, launcher.cpus_per_task) == (60, 2)


def test_flock_size_sweep_script_trains_and_evaluates_each_n(tmp_path):
    """launch/sweep_agents.sh with its knobs at a tiny budget: one run per N, each N's policies
    evaluated at that N."""
    import json
    import os

    script = Path(__file__).resolve().parents[1] / "launch" / "sweep_agents.sh"
    env = {**os.environ, "SEEDS": "0", "ALGOS": "ddpg", "AGENTS": "3,4", "JOBS": "1",
           "EVAL": "episodes=3 n_obstacles=[2] scene_obstacles=2 save_trajectories=false",
           "PATH": os.path.dirname(sys.executable) + os.pathsep + os.environ["PATH"]}
    out = tmp_path / "agents"
    result = subprocess.run(["bash", str(script), str(out), *TINY, "experiment.total_frames=256"],
                            capture_output=True, text=True, timeout=600, env=env)
    assert result.returncode == 0, result.stderr[-3000:]
    runs = sorted(p.name for p in (out / "runs").iterdir() if (p / "policy.pt").exists())
    assert runs == ["0_ddpg_n3_seed0", "1_ddpg_n4_seed0"]
    for run in runs:  # each job of the sweep composed the main job's DDPG recipe
        saved = yaml.safe_load((out / "runs" / run / ".hydra" / "config.yaml").read_text())
        assert saved["algo"]["policy_average_tau"] == 0.001
        assert saved["env"]["collision_margin"] == 0.005
    for n in (3, 4):
        saved = json.loads((out / f"eval_n{n}" / "metrics.json").read_text())
        assert saved["config"]["n_agents"] == n
        assert set(saved["metrics"]) == {"ddpg_seed0", "apf_tight", "apf_spread"}
        assert saved["config"]["policies"][0].endswith(f"_ddpg_n{n}_seed0")
    # a bad value in the sweep's second job stops it before the first job trains
    bad = tmp_path / "bad"
    result = subprocess.run(["bash", str(script), str(bad), *TINY, "experiment.total_frames=256"],
                            capture_output=True, text=True, timeout=600,
                            env={**env, "AGENTS": "3,0"})
    assert result.returncode != 0 and "n_agents=0 must be >= 1" in result.stderr
    assert not bad.exists()
    # and a bad evaluation setting, before any job trains too
    result = subprocess.run(["bash", str(script), str(bad), *TINY, "experiment.total_frames=256"],
                            capture_output=True, text=True, timeout=600,
                            env={**env, "EVAL": "episodes=0"})
    assert result.returncode != 0 and "episodes=0 must be >= 1" in result.stderr
    assert not bad.exists()


def test_collision_causes_script_splits_the_crashes_of_f3(tmp_path):
    """launch/collision_causes.py on apf_tight: each M's F3 is covered by its two causes."""
    import json

    script = Path(__file__).resolve().parents[1] / "launch" / "collision_causes.py"
    out = tmp_path / "causes.json"
    result = run_script(script, out, "apf_tight", "--episodes", "40", "--obstacles", "6",
                        "10", in_process=False)
    assert result.returncode == 0, result.stderr[-3000:]
    rows = json.loads(out.read_text())["policies"]["apf_tight"]
    assert set(rows) == {"6", "10"}
    for row in rows.values():
        f3, uav, obstacle = (row[k]["mean"] for k in
                             ("F3_collision_rate", "F3_with_uav", "F3_with_obstacle"))
        assert f3 > 0 and uav + obstacle >= f3 - 1e-9 and max(uav, obstacle) <= f3


def test_proposal_saturation_script_finds_the_constant_neighbour_sub_actor(tmp_path):
    """launch/proposal_saturation.py on a committed actor whose neighbour sub-actor sits on
    tanh's tail (results/recipes/m6_proposal_saturation.json); a DDPG actor is refused."""
    import json

    root = Path(__file__).resolve().parents[1]
    script = root / "launch" / "proposal_saturation.py"
    actor = root / "results/recipes/bcddpg_c256_m6_seed1_best.pt"
    out = tmp_path / "saturation.json"
    result = run_script(script, actor, "--episodes", "8", "--obstacles", "6", "--ablate",
                        "--out", out, in_process=False)
    assert result.returncode == 0, result.stderr[-3000:]
    row = json.loads(out.read_text())["policies"][str(actor)]["6"]
    for component in ("speed", "steer"):
        assert row["a_neighbours"][component]["saturated"] > 0.9
        assert row["a_neighbours"][component]["std"] < 0.05
        assert row["a_target"][component]["saturated"] < 0.5
    # held at its mean, the constant proposal changes nothing; the obstacle sub-actor's does
    assert row["F1"] > 0.5
    assert abs(row["a_neighbours"]["F1_held_at_mean"] - row["F1"]) <= 0.05
    assert row["a_obstacles"]["F1_held_at_mean"] < row["F1"] - 0.3
    ddpg = root / "results/recipes/ddpg_avg_m6_seed0_best.pt"
    refused = run_script(script, ddpg, "--episodes", "2")
    assert refused.returncode != 0 and "has no sub-actors" in refused.stderr


def test_merge_seed_reports_joins_seeds_evaluated_in_two_runs(tmp_path):
    """Two flock-eval runs of one protocol merge into one over-seeds summary; a baseline in both
    must agree, and a run of another protocol is refused."""
    import json

    from flock_torchrl.evaluate import EvalConfig, evaluate
    from flock_torchrl.stats import one_sample_t_test

    def run(name, policies, episodes=20):
        cfg = EvalConfig(policies=policies, n_obstacles=[6], episodes=episodes,
                         batch_size=episodes, save_trajectories=False)
        evaluate(cfg, tmp_path / name)
        return tmp_path / name / "metrics.json"

    first = run("first", ["ctl_seed0=apf_tight", "ctl_seed1=apf_spread", "apf_tight"])
    second = run("second", ["ctl_seed2=olfati_saber", "apf_tight"])
    script = Path(__file__).resolve().parents[1] / "launch" / "merge_seed_reports.py"
    out = tmp_path / "merged.json"
    result = run_script(script, out, first, second, in_process=False)
    assert result.returncode == 0, result.stderr[-3000:]
    merged = json.loads(out.read_text())
    per_seed = [json.loads(path.read_text())["metrics"] for path in (first, second)]
    f1 = [per_seed[0]["ctl_seed0"]["6"]["F1_arrival_rate"]["mean"],
          per_seed[0]["ctl_seed1"]["6"]["F1_arrival_rate"]["mean"],
          per_seed[1]["ctl_seed2"]["6"]["F1_arrival_rate"]["mean"]]
    summary = merged["over_seeds"]["ctl (3 seeds)"]["6"]["F1_arrival_rate"]
    assert summary["n"] == 3 and abs(summary["mean"] - sum(f1) / 3) < 1e-12
    assert "ctl (3 seeds)" in result.stdout

    # a merged file merges again, and --compare tests one seed group against another
    base = run("base", ["base_seed0=apf_spread", "base_seed1=olfati_saber", "apf_tight"])
    compared = tmp_path / "compared.json"
    result = run_script(script, compared, out, base, "--compare", "ctl", "base",
                        "--against", "ctl", "apf_tight", "--threshold", "ctl", "F1_arrival_rate",
                        "0.5")
    assert result.returncode == 0, result.stderr[-3000:]
    comparisons = json.loads(compared.read_text())["comparisons"]
    test = comparisons["ctl vs base"]["6"]["F1_arrival_rate"]
    apf_f1 = per_seed[0]["apf_tight"]["6"]["F1_arrival_rate"]["mean"]
    assert comparisons["ctl above apf_tight"]["6"]["F1_arrival_rate"] == {
        **one_sample_t_test(f1, apf_f1), "reference": apf_f1}
    against_half = one_sample_t_test(f1, 0.5)
    assert comparisons["ctl F1_arrival_rate against 0.5"]["6"] == {"F1_arrival_rate": {
        **against_half, "reference": 0.5, "p_less": 1.0 - against_half["p_greater"]}}
    assert "F1_arrival_rate, ctl F1_arrival_rate against 0.5: M=6" in result.stdout
    for threshold, named in ((["ctl", "F1", "0.5"], "no metric 'F1'"),
                             (["ctl", "F1_arrival_rate", "half"], "--threshold: could not convert"),
                             (["ctl", "F1_arrival_rate", "nan"], "the value must be finite")):
        refused = run_script(script, tmp_path / "no.json", out, "--threshold", *threshold)
        assert refused.returncode != 0 and named in refused.stderr, refused.stderr[-500:]
    base_f1 = [json.loads((tmp_path / "base/metrics.json").read_text())["metrics"][label]["6"]
               ["F1_arrival_rate"]["mean"] for label in ("base_seed0", "base_seed1")]
    assert test["n_a"] == 3 and test["n_b"] == 2
    assert abs(test["difference"] - (sum(f1) / 3 - sum(base_f1) / 2)) < 1e-12
    assert "F1, ctl vs base" in result.stdout
    refused = run_script(script, tmp_path / "no.json", out, "--compare", "ctl",
                         "apf_tight")
    assert refused.returncode != 0 and "'apf_tight' needs at least two seeds" in refused.stderr
    refused = run_script(script, tmp_path / "no.json", out, "--against", "ctl",
                         "apf_loose")
    assert refused.returncode != 0 and "no policy 'apf_loose'" in refused.stderr
    dropped = tmp_path / "dropped.json"
    result = run_script(script, dropped, out, "--drop", "ctl_seed2")
    assert result.returncode == 0, result.stderr[-3000:]
    assert "ctl_seed2" not in json.loads(dropped.read_text())["metrics"]
    kept = json.loads(dropped.read_text())["over_seeds"]["ctl (2 seeds)"]["6"]["F1_arrival_rate"]
    assert abs(kept["mean"] - (f1[0] + f1[1]) / 2) < 1e-12
    refused = run_script(script, tmp_path / "no.json", out, "--drop", "ctl_seed9")
    assert refused.returncode != 0 and "--drop ['ctl_seed9']: no such policy label" in refused.stderr
    # --substitute: base_seed1's metrics stand in for ctl_seed2's, in ctl's group
    substituted = tmp_path / "substituted.json"
    result = run_script(script, substituted, out, base, "--substitute",
                        "ctl_seed2=base_seed1")
    assert result.returncode == 0, result.stderr[-3000:]
    payload = json.loads(substituted.read_text())
    assert "base_seed1" not in payload["metrics"]
    assert payload["substituted"] == {"ctl_seed2": "base_seed1"}
    assert "--substitute ctl_seed2=base_seed1" in payload["command"]
    summary = payload["over_seeds"]["ctl (3 seeds)"]["6"]["F1_arrival_rate"]
    assert abs(summary["mean"] - (f1[0] + f1[1] + base_f1[1]) / 3) < 1e-12
    for bad, named in [("ctl_seed2=base_seed7", "--substitute ['base_seed7']: no such policy"),
                       ("ctl_seed2", "'ctl_seed2' is not LABEL=REPLACEMENT")]:
        refused = run_script(script, tmp_path / "no.json", out, base,
                             "--substitute", bad)
        assert refused.returncode != 0 and named in refused.stderr, refused.stderr[-2000:]

    other = run("other", ["ctl_seed3=apf_tight"], episodes=10)
    refused = run_script(script, tmp_path / "no.json", first, other)
    assert refused.returncode != 0 and "protocol" in refused.stderr
    assert not (tmp_path / "no.json").exists()


def test_learning_onset_script_reads_the_committed_training_logs(tmp_path):
    """launch/learning_onset.py on the committed logs of the M = 6 penalty and DDPG runs:
    each onset is the first online evaluation with F1 >= 0.1, DDPG seed 5 never arrives, and the
    comparison is the rank-sum test of those onsets; a censored run stopped too early is refused."""
    import csv
    import json
    import math
    import shutil

    from flock_torchrl.stats import fisher_exact_test, rank_sum_test

    root = Path(__file__).resolve().parents[1]
    script = root / "launch" / "learning_onset.py"
    runs = root / "results/recipes/runs"
    labels = {**{f"pp_seed{s}": runs / f"bcddpg_c256pp_m6_seed{s}" for s in range(6)},
              **{f"ddpg_seed{s}": runs / f"ddpg_avg_m6_seed{s}" for s in range(6)}}
    out = tmp_path / "onset.json"
    result = run_script(script, out, *[f"{label}={run}" for label, run in labels.items()],
                        "--compare", "pp", "ddpg", in_process=False)
    assert result.returncode == 0, result.stderr[-3000:]
    payload = json.loads(out.read_text())

    def first_arrival(run, horizon=math.inf):
        with (run / "logs/train/scalars/eval_online/F1_arrival_rate.csv").open() as file:
            return next((int(f) for f, v in csv.reader(file)
                         if float(v) >= 0.1 and int(f) <= horizon), None)

    expected = {label: first_arrival(run) for label, run in labels.items()}
    assert {label: run["onset_frame"] for label, run in payload["runs"].items()} == expected
    assert expected["ddpg_seed5"] is None and payload["groups"]["ddpg"]["arrived"] == 5
    assert payload["groups"]["pp"]["arrived"] == 6
    onsets = {name: [math.inf if expected[f"{name}_seed{s}"] is None
                     else expected[f"{name}_seed{s}"] for s in range(6)] for name in ("pp", "ddpg")}
    comparison = payload["comparisons"][0]
    assert comparison["p_less"] == rank_sum_test(onsets["pp"], onsets["ddpg"])["p_less"]
    assert "late" not in comparison and "late" not in payload["groups"]["pp"]
    # late by 0.61M frames: DDPG seeds 1 (onset 0.80M) and 5 (none), no penalty seed
    late = run_script(script, out, "--late-by", "610000",
                      *[f"{label}={run}" for label, run in labels.items()], "--compare", "pp",
                      "ddpg")
    assert late.returncode == 0, late.stderr[-3000:]
    late_payload = json.loads(out.read_text())
    late_runs = {name: sum(onsets[name][s] > 610_000 for s in range(6)) for name in onsets}
    assert late_runs == {"pp": 0, "ddpg": 2}
    assert {name: late_payload["groups"][name]["late"] for name in onsets} == late_runs
    assert late_payload["comparisons"][0]["late"] == fisher_exact_test(0, 6, 2, 6)
    for extra, message in ((["--late-by", "0"], "--late-by 0 must be a positive frame count"),
                           (["--late-by", "400000", "--horizon", "350000"],
                            "--late-by 400000 is past --horizon 350000")):
        wrong = run_script(script, tmp_path / "no.json", *extra,
                           f"pp_seed0={labels['pp_seed0']}")
        assert wrong.returncode != 0 and message in wrong.stderr
    early = run_script(script, out, "--horizon", "350000",
                       *[f"{label}={run}" for label, run in labels.items()])
    assert early.returncode == 0, early.stderr[-3000:]
    runs_early = json.loads(out.read_text())["runs"]
    assert {label: run["onset_frame"] for label, run in runs_early.items()} == {
        label: first_arrival(run, 350_000) for label, run in labels.items()}
    assert max(run["last_frame"] for run in runs_early.values()) <= 350_000
    assert sum(run["onset_frame"] is None for run in runs_early.values()) >= 6
    # DDPG seed 5 cut after its first 0.2M frames: whether it would have arrived after the
    # others' onsets is unknown
    def copy_logs_up_to(run, folder, last_frame):
        shutil.copytree(run, folder)
        for csv_path in (folder / "logs/train/scalars").rglob("*.csv"):
            with csv_path.open() as file:
                rows = [row for row in csv.reader(file) if row and float(row[0]) <= last_frame]
            with csv_path.open("w", newline="") as file:
                csv.writer(file).writerows(rows)
        return folder

    cut = copy_logs_up_to(labels["ddpg_seed5"], tmp_path / "ddpg_cut", 200_000)
    refused = run_script(script, tmp_path / "no.json", f"pp_seed0={labels['pp_seed0']}",
                         f"ddpg_seed5={cut}", "--compare", "pp", "ddpg")
    assert refused.returncode != 0 and "ddpg_seed5 never arrived but stopped at" in refused.stderr
    refused_late = run_script(script, tmp_path / "no.json", f"ddpg_seed5={cut}", "--late-by",
                              "610000")
    assert refused_late.returncode != 0 and (
        "--late-by 610000: ddpg_seed5 never arrived but stopped at 150528 frames, before its "
        "evaluation due at 200704" in refused_late.stderr)
    # stopped at its evaluation of 602112 frames, the last before 610000: late by 610000, and
    # not known to be late by 652288, when its next evaluation was due
    stopped = copy_logs_up_to(labels["ddpg_seed5"], tmp_path / "ddpg_stopped", 610_000)
    kept = run_script(script, out, f"ddpg_seed5={stopped}", "--late-by", "610000")
    assert kept.returncode == 0, kept.stderr[-3000:]
    kept_run = json.loads(out.read_text())["runs"]["ddpg_seed5"]
    assert (kept_run["last_frame"], kept_run["evaluation_every"]) == (602112, 50176)
    assert json.loads(out.read_text())["groups"]["ddpg"]["late"] == 1
    past = run_script(script, tmp_path / "no.json", f"ddpg_seed5={stopped}", "--late-by",
                      "652288")
    assert past.returncode != 0 and "before its evaluation due at 652288" in past.stderr
    assert not (tmp_path / "no.json").exists()
    bad = run_script(script, tmp_path / "no.json", "pp_seed0")
    assert bad.returncode != 0 and "['pp_seed0']: each run is LABEL=RUN_DIR" in bad.stderr


def test_history_ablation_script_replaces_only_the_past_of_the_window(tmp_path):
    """launch/history_ablation.py: the past steps of the window are replaced and the present
    kept; the replaced window reaches the actor's LSTM and the environment's window is put
    back; with the window untouched the script's F1 is that of flying the actor itself; an actor
    without a window is refused before anything flies."""
    import importlib.util
    import json

    from flock_torchrl.checkpoint import load_trained_policy
    from flock_torchrl.envs import FlockingEnv, with_neighbour_history
    from flock_torchrl.envs.history import NEIGHBOUR_HISTORY
    from flock_torchrl.evaluate import EvalConfig, layout_seed
    from flock_torchrl.metrics import evaluate_metrics
    from flock_torchrl.rollout import fly_episodes, layouts_td

    root = Path(__file__).resolve().parents[1]
    script = root / "launch" / "history_ablation.py"
    spec = importlib.util.spec_from_file_location("history_ablation", script)
    ablation = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ablation)

    window = torch.arange(2 * 4 * 3, dtype=torch.float32).reshape(2, 4, 3) + 1
    zeroed = ablation.replaced_past(window, "past_zeroed")
    repeated = ablation.replaced_past(window, "present_repeated")
    assert torch.equal(ablation.replaced_past(window, "window"), window)
    assert torch.equal(zeroed[:, -1], window[:, -1]) and not zeroed[:, :-1].any()
    assert all(torch.equal(repeated[:, k], window[:, -1]) for k in range(4))
    with pytest.raises(ValueError, match="'future'"):
        ablation.ReplacedPast(torch.nn.Identity(), "future")

    actor_path = root / "results/recipes/bcddpg_c256pp_sig03_m6_seed4_best.pt"
    trained = load_trained_policy(str(actor_path))
    task = trained.config.env.task_config().replace(crash_on_collision=True)
    env = with_neighbour_history(FlockingEnv(num_envs=8, task=task), trained.history_length,
                                 trained.neighbour_history)
    td = env.reset(layouts_td(task, 8, layout_seed(EvalConfig(), 6)), set_state=True)
    for _ in range(5):
        td = env.step(trained.module(td.clone())).get("next")
    seen = td.get(NEIGHBOUR_HISTORY).clone()
    assert seen[..., :-1, :].any()
    actions = {variant: ablation.ReplacedPast(trained.module, variant)(td.clone())
               for variant in ablation.VARIANTS}
    for variant, out in actions.items():
        assert torch.equal(out.get(NEIGHBOUR_HISTORY), seen), variant
    base = actions["window"].get(("agents", "action"))
    assert torch.equal(base, trained.module(td.clone()).get(("agents", "action")))
    for variant in ("past_zeroed", "present_repeated"):
        assert not torch.equal(actions[variant].get(("agents", "action")), base), variant

    out = tmp_path / "ablation.json"
    result = run_script(script, actor_path, "--episodes", "8", "--obstacles", "6", "--out",
                        out, in_process=False)
    assert result.returncode == 0, result.stderr[-3000:]
    row = json.loads(out.read_text())["policies"][str(actor_path)]["6"]
    assert set(row) == set(ablation.VARIANTS)
    metrics = evaluate_metrics(fly_episodes(env, trained.module, layouts_td(
        task, 8, layout_seed(EvalConfig(), 6))), task)
    assert row["window"]["F1"] == round(float(metrics["F1_arrival_rate"]["mean"]), 4)
    assert row["window"]["F3"] == round(float(metrics["F3_collision_rate"]["mean"]), 4)
    change = json.loads(out.read_text())["change"]["all"]["6"]
    for variant in ("past_zeroed", "present_repeated"):
        assert change[variant]["F1"]["n"] == 1
        assert change[variant]["F1"]["mean"] == round(row[variant]["F1"] - row["window"]["F1"], 4)
    summarized = run_script(script, "--summarize", out, "--group", "sig03=sig03", "--group",
                            "all=")
    assert summarized.returncode != 0 and "NAME=SUBSTRING" in summarized.stderr
    summarized = run_script(script, "--summarize", out, "--group", "sig03=sig03")
    assert summarized.returncode == 0, summarized.stderr[-3000:]
    assert json.loads(out.read_text())["change"] == {"sig03": {"6": change}}
    ddpg = root / "results/recipes/ddpg_avg_m6_seed0_best.pt"
    refused = run_script(script, actor_path, ddpg, "--episodes", "2", "--out",
                         tmp_path / "refused.json")
    assert refused.returncode != 0 and "reads no neighbour window" in refused.stderr
    assert str(ddpg) in refused.stderr and not (tmp_path / "refused.json").exists()


def test_two_stage_test_combines_the_stages_of_the_committed_margin_study(tmp_path):
    """launch/two_stage_test.py on the margin study's stage 1 and the same seeds relabelled as a
    second stage: each stage's p is Welch's (or the one-sample test against apf_tight), the
    combined p the inverse-normal rule; a seed in two stages, a baseline that differs between the
    stages and sizes that do not match the stages are refused."""
    import json
    import math

    from flock_torchrl.stats import inverse_normal_combination, one_sample_t_test, welch_test

    root = Path(__file__).resolve().parents[1]
    script = root / "launch" / "two_stage_test.py"
    stage1 = root / "results/recipes/m6_margin25.json"
    payload = json.loads(stage1.read_text())
    groups = ("bcddpg_c256pp_margin25", "ddpg_margin25")
    relabelled = {"protocol": payload["protocol"],
                  "metrics": {"apf_tight": payload["metrics"]["apf_tight"]}}
    for group in groups:
        for s in range(6):
            relabelled["metrics"][f"{group}_seed{s + 6}"] = payload["metrics"][f"{group}_seed{s}"]
    stage2 = tmp_path / "stage2.json"
    stage2.write_text(json.dumps(relabelled))
    out = tmp_path / "combined.json"

    def run(*args, out=out, in_process=True):
        return run_script(script, out, *args, in_process=in_process)

    result = run("--stage", stage1, "--stage", stage2, "--sizes", 6, 6, "--compare", *groups,
                 "--against", groups[0], "apf_tight", in_process=False)
    assert result.returncode == 0, result.stderr[-3000:]
    tests = json.loads(out.read_text())["tests"]

    def f1(label, m):
        return payload["metrics"][label][m]["F1_arrival_rate"]["mean"]

    expected_holds = {name: True for name in tests}
    for m in ("5", "6", "7", "8", "9", "10"):
        a = [f1(f"{groups[0]}_seed{s}", m) for s in range(6)]
        b = [f1(f"{groups[1]}_seed{s}", m) for s in range(6)]
        for name, stage_p in ((f"{groups[0]} vs {groups[1]}", welch_test(a, b)["p_greater"]),
                              (f"{groups[0]} above apf_tight",
                               one_sample_t_test(a, f1("apf_tight", m))["p_greater"])):
            entry = tests[name]["per_m"][m]
            assert [s["p_greater"] for s in entry["stages"]] == pytest.approx([stage_p] * 2)
            expected = inverse_normal_combination([stage_p, stage_p], [6, 6])
            assert entry["p"] == pytest.approx(expected["p"])
            assert entry["z"] == pytest.approx(math.sqrt(2) * expected["stage_z"][0])
            expected_holds[name] &= expected["p"] < 0.05
    assert {name: test["holds_at_every_m"] for name, test in tests.items()} == expected_holds
    assert set(expected_holds.values()) == {True, False}  # both outcomes exercised
    assert "holds at every M" in result.stdout

    refused = run("--stage", stage1, "--stage", stage1, "--sizes", 6, 6, "--compare", *groups,
                  out=tmp_path / "no.json")
    assert refused.returncode != 0 and "the stages must hold different seeds" in refused.stderr
    relabelled["metrics"]["apf_tight"] = json.loads(json.dumps(payload["metrics"]["apf_tight"]))
    relabelled["metrics"]["apf_tight"]["6"]["F1_arrival_rate"]["mean"] += 0.01
    moved = tmp_path / "moved.json"
    moved.write_text(json.dumps(relabelled))
    refused = run("--stage", stage1, "--stage", moved, "--sizes", 6, 6, "--against", groups[0],
                  "apf_tight", out=tmp_path / "no.json")
    assert refused.returncode != 0 and "differs between the stages" in refused.stderr
    refused = run("--stage", stage1, "--stage", stage2, "--sizes", 6, "--compare", *groups,
                  out=tmp_path / "no.json")
    assert refused.returncode != 0 and "one planned size per --stage" in refused.stderr
    relabelled["protocol"] = {**payload["protocol"], "episodes": 100}
    moved.write_text(json.dumps(relabelled))
    refused = run("--stage", stage1, "--stage", moved, "--sizes", 6, 6, "--compare", *groups,
                  out=tmp_path / "no.json")
    assert refused.returncode != 0 and "protocol" in refused.stderr
    assert not (tmp_path / "no.json").exists()


def test_late_vs_final_splits_the_evaluated_runs_by_their_onset(tmp_path):
    """launch/late_vs_final.py on the committed screen onsets and the margin study's stage-1
    evaluations relabelled as seeds 12-17: the late runs are those of --late-by, seeds without a
    policy are listed, the test is the rank-sum test of the two groups, and inputs that cannot
    say which runs were late are refused."""
    import json

    from flock_torchrl.stats import rank_sum_test

    root = Path(__file__).resolve().parents[1]
    script = root / "launch" / "late_vs_final.py"
    onsets = root / "results/recipes/late_onsets_screen.json"
    payload = json.loads((root / "results/recipes/m6_margin25.json").read_text())
    policies = {"bcddpg_margin25": "bcddpg_c256pp_margin25", "ddpg_margin25": "ddpg_margin25"}
    relabelled = {"protocol": payload["protocol"], "metrics": {
        f"{policy}_seed{s + 12}": payload["metrics"][f"{policy}_seed{s}"]
        for policy in policies.values() for s in range(6)}}
    metrics = tmp_path / "metrics.json"
    metrics.write_text(json.dumps(relabelled))
    out = tmp_path / "late.json"

    def run(*args, onsets=onsets, in_process=True):
        return run_script(script, out, onsets, metrics, *args, in_process=in_process)

    result = run(*(arg for a, b in policies.items() for arg in ("--pair", f"{a}={b}")),
                 in_process=False)
    assert result.returncode == 0, result.stderr[-3000:]
    report = json.loads(out.read_text())

    def f1(policy, seed):
        return relabelled["metrics"][f"{policy}_seed{seed}"]["6"]["F1_arrival_rate"]["mean"]

    # the screen's late runs among seeds 12-17: BCDDPG 17, DDPG 13 and 17
    expected_late = {"bcddpg_margin25": {17}, "ddpg_margin25": {13, 17}}
    pooled_late, pooled_on_time = [], []
    for group, policy in policies.items():
        entry = report["groups"][group]
        late = [f1(policy, s) for s in sorted(expected_late[group])]
        on_time = [f1(policy, s) for s in range(12, 18) if s not in expected_late[group]]
        assert entry["late"] == {f"{group}_seed{s}": f1(policy, s) for s in expected_late[group]}
        assert sorted(entry["on_time"].values()) == sorted(on_time)
        assert entry["not_evaluated"] == sorted(f"{group}_seed{s}" for s in range(18, 24))
        assert entry["test"] == rank_sum_test(late, on_time)
        pooled_late += late
        pooled_on_time += on_time
    assert report["pooled"]["test"] == rank_sum_test(pooled_late, pooled_on_time)
    assert "rank-sum p(late lower)" in result.stdout and "not evaluated" in result.stdout

    without_late_by = run("--pair", "bcddpg_margin=x",
                          onsets=root / "results/recipes/learning_onset_margin25.json")
    assert without_late_by.returncode != 0 and "--late-by" in without_late_by.stderr
    unknown = run("--pair", "bcddpg=bcddpg_c256pp_margin25")
    assert unknown.returncode != 0 and "no runs bcddpg_seed<k>" in unknown.stderr
    malformed = run("--pair", "bcddpg_margin25")
    assert malformed.returncode != 0 and "'bcddpg_margin25'" in malformed.stderr
    no_m = run("--pair", "ddpg_margin25=ddpg_margin25", "--obstacles", "11")
    assert no_m.returncode != 0 and "no M = 11" in no_m.stderr


def test_paired_sign_test_on_the_committed_screen_evaluations(tmp_path):
    """launch/paired_sign_test.py: BCDDPG against DDPG of the same seed, seeds 12-14 of the
    screen; the p is the binomial tail at one half, and bad pairs are refused by name."""
    import json
    import math

    root = Path(__file__).resolve().parents[1]
    script = root / "launch" / "paired_sign_test.py"
    files = [root / f"results/recipes/eval_screen_margin25_seed{s}/metrics.json"
             for s in (12, 13, 14)]
    pairs = [f"bcddpg_c256pp_margin25_seed{s}=ddpg_margin25_seed{s}" for s in (12, 13, 14)]
    out = tmp_path / "sign.json"
    result = run_script(script, out, *files,
                        *[arg for p in pairs for arg in ("--pair", p)], in_process=False)
    assert result.returncode == 0, result.stderr[-3000:]
    per_m = json.loads(out.read_text())["per_m"]
    assert sorted(per_m) == ["10", "5", "6", "7", "8", "9"]
    for m, row in per_m.items():
        values = [(json.loads(f.read_text())["metrics"][p.split("=")[0]][m]["F1_arrival_rate"]
                   ["mean"], json.loads(f.read_text())["metrics"][p.split("=")[1]][m]
                   ["F1_arrival_rate"]["mean"]) for f, p in zip(files, pairs)]
        wins = sum(a > b for a, b in values)
        assert row["wins"] == wins and row["n"] == 3
        assert row["p_greater"] == pytest.approx(sum(math.comb(3, k) for k in range(wins, 4)) / 8)
        assert row["mean_difference"] == pytest.approx(sum(a - b for a, b in values) / 3)
    assert f"M=6: {per_m['6']['wins']} of 3 pairs" in result.stdout
    for bad, named in [("ddpg_margin25_seed12=ddpg_margin25_seed99", "['ddpg_margin25_seed99']"),
                       ("ddpg_margin25_seed12", "is not A=B")]:
        refused = run_script(script, tmp_path / "no.json", files[0], "--pair", bad)
        assert refused.returncode != 0 and named in refused.stderr, refused.stderr[-2000:]
    assert not (tmp_path / "no.json").exists()


def test_fleet_pairs_on_the_committed_twin_reports(tmp_path):
    """launch/fleet_pairs.py: the lag-0.2 fine-tune against its source on the same 16 fleet
    layouts, per link setting; wins, mean and Wilcoxon's p from the reports' per-layout F1;
    bad pairs and pairs of different layouts refused by name."""
    import json

    from scipy.stats import wilcoxon

    root = Path(__file__).resolve().parents[1]
    script = root / "launch" / "fleet_pairs.py"
    reports = [root / "results/twin/scratch" / d for d in ("sim_to_real", "sim_to_real_ft200")]
    out = tmp_path / "pairs.json"
    result = run_script(script, out, *reports, "--pair", "ft_lag200_intended=r200_src552k")
    assert result.returncode == 0, result.stderr[-3000:]
    rows = json.loads(out.read_text())["pairs"]["ft_lag200_intended=r200_src552k"]
    flown = [{(f["latency_s"], f["loss"]): f["per_layout_F1"] for f in
              json.loads((d / "report.json").read_text())["variants"][name]["fleet"]}
             for d, name in zip(reports[::-1], ("ft_lag200_intended", "r200_src552k"))]
    assert [(r["latency_s"], r["loss"]) for r in rows] == [(0.0, 0.0), (0.1, 0.01)]
    for row in rows:
        a, b = (f[(row["latency_s"], row["loss"])] for f in flown)
        diffs = [x - y for x, y in zip(a, b)]
        assert row["layouts"] == len(diffs) == 16
        assert (row["wins"], row["losses"]) == (sum(d > 0 for d in diffs),
                                                sum(d < 0 for d in diffs))
        assert row["mean_difference"] == pytest.approx(sum(diffs) / 16)
        assert row["p_greater"] == pytest.approx(
            wilcoxon([d for d in diffs if d], alternative="greater").pvalue)
    assert "ft_lag200_intended=r200_src552k at 0 ms, 0%:" in result.stdout
    for bad, named in [("ft_lag200_intended=nosuch", "['nosuch'] not in the reports"),
                       ("ft_lag200_intended", "is not A=B")]:
        refused = run_script(script, tmp_path / "no.json", *reports, "--pair", bad)
        assert refused.returncode != 0 and named in refused.stderr, refused.stderr[-2000:]
    other = run_script(script, tmp_path / "no.json", root / "results/twin/rates/sim_to_real",
                       reports[1], "--pair", "ft_lag200_intended=bcddpg_src552k")
    assert other.returncode != 0 and "different layouts" in other.stderr
    twice = run_script(script, tmp_path / "no.json", *reports, reports[1],
                       "--pair", "ft_lag200_intended=r200_src552k")
    assert twice.returncode != 0 and "flew layouts 700000..700015" in twice.stderr
    assert not (tmp_path / "no.json").exists()
    # pooled with the 32 layouts after them, flown by both in one more report
    more = root / "results/twin/scratch/sim_to_real_more32"
    pooled = run_script(script, out, *reports, more, "--pair", "ft_lag200_intended=r200_src552k")
    assert pooled.returncode == 0, pooled.stderr[-3000:]
    extra = {name: {(f["latency_s"], f["loss"]): f["per_layout_F1"] for f in entry["fleet"]}
             for name, entry in json.loads((more / "report.json").read_text())["variants"].items()}
    for row in json.loads(out.read_text())["pairs"]["ft_lag200_intended=r200_src552k"]:
        cell = (row["latency_s"], row["loss"])
        a = flown[0][cell] + extra["ft_lag200_intended"][cell]
        b = flown[1][cell] + extra["r200_src552k"][cell]
        assert row["layouts"] == 48 and row["layout_seeds"] == "700000-700047"
        assert row["mean_A"] == pytest.approx(sum(a) / 48)
        assert row["mean_difference"] == pytest.approx((sum(a) - sum(b)) / 48)


def test_digital_model_lags_reproduces_the_committed_report_s_digital_model(tmp_path):
    """launch/digital_model_lags.py at the task's model (lag 1) and the report's lag, on the
    report's 16 layouts: the report's own digital-model F1s, beside its fleet F1."""
    import json

    root = Path(__file__).resolve().parents[1]
    folder = root / "results/twin/scratch/sim_to_real_ft200"
    out = tmp_path / "lags.json"
    result = run_script(root / "launch" / "digital_model_lags.py", folder, out, "1.0", "0.128")
    assert result.returncode == 0, result.stderr[-3000:]
    report = json.loads((folder / "report.json").read_text())["variants"]["ft_lag200_intended"]
    row = json.loads(out.read_text())["variants"]["ft_lag200_intended"]
    models = report["digital_model"]
    for lag, model in (("1.0", models["task_model"]), ("0.128", models["calibrated"])):
        assert row["digital_model"][lag]["F1_16_layouts"] == model["metrics"][
            "F1_arrival_rate"]["mean"]
    delayed = models["calibrated_with_link_delay"]["0.1"]
    assert delayed["command_delay_steps"] == 2
    assert row["digital_model"]["0.128"]["F1_16_layouts_delay_2"] == delayed["metrics"][
        "F1_arrival_rate"]["mean"]
    assert row["fleet_F1"]["0.0_0.0"] == report["fleet"][0]["metrics"]["F1_arrival_rate"]["mean"]
    for args, named in [((folder, "x", "0.2"), "lag 'x' is not a number"),
                        ((folder, "1.5"), "lag '1.5' must be in (0, 1]"),
                        ((tmp_path, "0.2"), "holds no report.json"),
                        ((folder, "second_order:15"), "is not second_order:OMEGA:ZETA"),
                        ((folder, "second_order:-1:0.4"), "velocity_omega=-1.0 must be null")]:
        refused = run_script(root / "launch" / "digital_model_lags.py", args[0],
                             tmp_path / "no.json", *args[1:])
        assert refused.returncode != 0 and named in refused.stderr, refused.stderr[-2000:]
    assert not (tmp_path / "no.json").exists()


def test_restart_rule_census_of_the_committed_ten_ddpg_runs(tmp_path):
    """launch/restart_rule_census.py on the ten DDPG runs at M = 6: the rule at 0.61M frames
    restarts the three that had no onset by then (seeds 1 and 9 started at 0.80M and 0.75M,
    seed 5 never); a bad --at or run folder is refused."""
    import json

    root = Path(__file__).resolve().parents[1]
    script = root / "launch" / "restart_rule_census.py"
    runs = [f"ddpg_seed{s}={root}/results/recipes/runs/ddpg_avg_m6_seed{s}" for s in range(10)]
    out = tmp_path / "census.json"
    result = run_script(script, out, *runs, "--at", "610304", in_process=False)
    assert result.returncode == 0, result.stderr[-3000:]
    census = json.loads(out.read_text())
    restarted = census["groups"]["ddpg"]["restarted"]
    assert sorted(restarted) == ["ddpg_seed1", "ddpg_seed5", "ddpg_seed9"]
    assert restarted["ddpg_seed5"] == 0.0 and restarted["ddpg_seed9"] > 0.9
    assert census["restarted"] == 3 and census["of"] == 10
    assert census["attempt_frames"] == 2_000_000 - 610304
    assert all(row["best_f1_by_at"] >= 0.1 for label, row in census["runs"].items()
               if label not in restarted)
    for bad, named in [([runs[0], "--at", "3000000"],
                        "--at 3000000 must be in (0, --total 2000000)"),
                       ([runs[0], "ddpg_seed0=/no/such/run", "--at", "610304"],
                        "existing folder")]:
        refused = run_script(script, tmp_path / "no.json", *bad)
        assert refused.returncode != 0 and named in refused.stderr, refused.stderr[-2000:]


def test_plot_learning_curves_script_names_a_run_without_the_metric(tmp_path):
    script = Path(__file__).resolve().parents[1] / "launch" / "plot_learning_curves.py"
    run = Path(__file__).resolve().parents[1] / "results" / "train_r200" / "runs" / "bcddpg_seed0"
    # (plotting itself: tests/test_evaluate.py) one run that logged the metric, one that did not
    missing = subprocess.run([sys.executable, str(script), str(tmp_path / "none.png"),
                              f"seed0={run}", f"gone={tmp_path / 'gone'}"],
                             capture_output=True, text=True, timeout=120)
    assert missing.returncode != 0 and "has no logged eval/F1_arrival_rate" in missing.stderr
    assert not (tmp_path / "none.png").exists()


def test_compare_tests_reads_the_committed_planned_tests(tmp_path):
    """launch/compare_tests.py on two committed merged reports: each group's mean over all its
    seeds and over those with F1 >= 0.5 at M = 6, the report's own Welch p; an ambiguous report,
    an unknown group, a spec without NAME= and an M the report lacks are refused by name."""
    import json
    import statistics

    root = Path(__file__).resolve().parents[1]
    script = root / "launch" / "compare_tests.py"
    recipes = root / "results" / "recipes"
    out = tmp_path / "across.json"
    result = run_script(script, out, f"fresh={recipes / 'm6_margin25_rule_fresh.json'}",
                        f"connect={recipes / 'connect.json'}")
    assert result.returncode == 0, result.stderr[-3000:]
    written = json.loads(out.read_text())
    assert written["command"].startswith(f"python launch/compare_tests.py {out} fresh=")
    summary = written["tests"]
    for name, source in (("fresh", "m6_margin25_rule_fresh.json"), ("connect", "connect.json")):
        payload = json.loads((recipes / source).read_text())
        a, b = summary[name]["groups"]
        assert a.startswith("bcddpg") and b.startswith("ddpg")
        for group in (a, b):
            labels = [label for label in payload["metrics"] if label.startswith(group + "_seed")]
            f1 = {m: [payload["metrics"][label][m]["F1_arrival_rate"]["mean"] for label in labels]
                  for m in ("6", "10")}
            learned = [i for i, value in enumerate(f1["6"]) if value >= 0.5]
            assert summary[name]["learned"][group] == len(learned)
            for m in ("6", "10"):
                row = summary[name]["by_m"][m][group]
                assert row["mean_all"] == statistics.mean(f1[m])
                assert row["mean_learned"] == statistics.mean(f1[m][i] for i in learned)
        assert summary[name]["by_m"]["6"]["p_a_above_b"] == \
            payload["comparisons"][f"{a} vs {b}"]["6"]["F1_arrival_rate"]["p_greater"]
    assert summary["connect"]["learned"] == {"bcddpg_connect": 10, "ddpg_connect": 10}
    assert "| connect | 10/12, 10/12 |" in result.stdout

    two_stage = recipes / "m6_margin25_12seeds.json"
    refused = run_script(script, tmp_path / "no.json", f"t={two_stage}")
    assert refused.returncode != 0 and "has 3 comparisons" in refused.stderr
    refused = run_script(script, tmp_path / "no.json",
                         f"t={two_stage}:bcddpg_c128,ddpg_margin25")
    assert refused.returncode != 0 and "no seed group 'bcddpg_c128'" in refused.stderr
    refused = run_script(script, tmp_path / "no.json", str(two_stage))
    assert refused.returncode != 0 and "is not NAME=MERGED.json" in refused.stderr
    refused = run_script(script, tmp_path / "no.json", f"t={recipes / 'connect.json'}",
                         "--obstacles", "6", "11")
    assert refused.returncode != 0 and "no M = '11' in the report" in refused.stderr
    assert not (tmp_path / "no.json").exists()
