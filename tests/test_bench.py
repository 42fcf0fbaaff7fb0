"""Smoke tests of `flock-bench env` and `flock-bench train` with tiny settings."""

import json

import pytest

from flock_torchrl import bench

try:
    import vmas  # noqa: F401
    HAS_VMAS = True
except ImportError:
    HAS_VMAS = False
needs_vmas = pytest.mark.skipif(not HAS_VMAS, reason="vmas is not installed")

TINY = ["env", "--batch-sizes", "1,4", "--repeats", "2", "--steps", "3", "--floor-batch", "16",
        "--copy-mb", "4", "--threads", "1"]
TINY_TRAIN = ["train", "--threads", "1", "--repeats", "2", "--num-envs", "4",
              "--frames-per-batch", "8", "--batch-size", "16", "--updates", "2",
              "--collect-batches", "1", "--prefill-frames", "16", "--warmup-updates", "1",
              "--breakdown-updates", "2", "--profile-top", "3"]


def _positive_rates(rows, names):
    for row in rows:
        for name in names:
            fig = row[name]
            assert fig["median_s"] > 0
            assert fig["env_steps_per_s"] > 0
            assert fig["agent_steps_per_s"] == pytest.approx(6 * fig["env_steps_per_s"])
        if "vmas" in names:
            assert row["ratio"] > 0


@needs_vmas
def test_bench_env_smoke(tmp_path, capsys):
    path = tmp_path / "bench.json"
    result = bench.run(TINY + ["--json", str(path)])
    printed = capsys.readouterr().out
    for title in ("raw step", "EnvBase.step", "Collector", "memory floor", "threads: 1"):
        assert title in printed
    loaded = json.loads(path.read_text())
    assert loaded["header"]["threads"] == 1
    assert loaded["header"]["versions"]["vmas"]
    for section in ("raw", "wrapped", "collector"):
        assert [r["batch"] for r in loaded[section]] == [1, 4]
        _positive_rates(loaded[section], ("flock", "vmas"))
        _positive_rates(result[section], ("flock", "vmas"))
    floor = loaded["floor"]
    assert floor["step_bytes"]["read_bytes"] > 0 and floor["step_bytes"]["written_bytes"] > 0
    assert floor["bandwidth"]["bytes_per_s"] > 0 and floor["floor_s_per_step"] > 0
    assert floor["measured_over_floor"]["raw"] > 0


def test_bench_env_flock_only_and_main_exit_code(capsys):
    code = bench.main(["env", "--no-vmas", "--batch-sizes", "2", "--repeats", "1", "--steps", "2",
                       "--sections", "raw,wrapped"])
    assert code == 0
    out = capsys.readouterr().out
    assert "VMAS" not in out.split("==", 1)[1] and "raw step" in out


def test_bench_parser_rejects_unknown_section():
    with pytest.raises(SystemExit):
        bench.run(["env", "--no-vmas", "--sections", "nope"])


def test_bench_train_smoke(tmp_path, capsys):
    path = tmp_path / "train.json"
    result = bench.run(TINY_TRAIN + ["--json", str(path)])
    printed = capsys.readouterr().out
    for text in ("flock-bench train", "threads: 1", "collection", "updates/s",
                 "BCDDPG/DDPG updates/s", "bcddpg: one update", "ddpg: one update",
                 "WindowLSTM"):
        assert text in printed
    loaded = json.loads(path.read_text())
    assert loaded["header"]["threads"] == 1
    fig = loaded["figures"]
    for algo in ("bcddpg", "ddpg"):
        assert loaded["config"][algo]["algo"]["name"] == algo
        assert loaded["config"][algo]["env"]["num_envs"] == 4
        assert loaded["config"][algo]["experiment"]["batch_size"] == 16
        for key in ("collect_frames_per_s", "updates_per_s", "sample_and_update_per_s",
                    "loop_frames_per_s"):
            assert fig[algo][key] > 0
        for phase in ("collect", "store", "sample", "update"):
            assert len(loaded["repeat_seconds"][f"{phase}/{algo}"]["wall_s"]) == 2
        br = loaded["breakdown"][algo]
        assert all(v > 0 for v in br["phases_s"].values())
        assert len(br["profile"]) == 3
    ratio = result["figures"]["ratio_bcddpg_over_ddpg"]["updates_per_s"]
    assert ratio == pytest.approx(fig["bcddpg"]["updates_per_s"] / fig["ddpg"]["updates_per_s"])
    # the BCDDPG actor has its sub-actors and LSTM, the DDPG actor one MLP
    assert len(loaded["breakdown"]["bcddpg"]["actor_modules_s"]) > len(
        loaded["breakdown"]["ddpg"]["actor_modules_s"])


def test_bench_algos_times_every_algorithm_against_ddpg(tmp_path, capsys):
    path = tmp_path / "algos.json"
    argv = ["algos", *TINY_TRAIN[1:-4]]  # without the breakdown options
    bench.run(argv + ["--json", str(path)])
    printed = capsys.readouterr().out
    assert "flock-bench algos" in printed and "vs ddpg" in printed
    fig = json.loads(path.read_text())["figures"]
    for algo in ("bcddpg", "ddpg", "td3", "maddpg"):
        assert fig[algo]["updates_per_s"] > 0 and fig[algo]["collect_frames_per_s"] > 0
        assert fig[algo]["relative_to_ddpg"]["updates_per_s"] > 0
    assert fig["ddpg"]["relative_to_ddpg"]["updates_per_s"] == 1.0


def test_bench_algos_rejects_an_unknown_algorithm():
    with pytest.raises(SystemExit):
        bench.run(["algos", "--algos", "bcddpg,sac"])


def test_bench_train_times_a_variant_beside_the_algorithms(tmp_path, capsys):
    path = tmp_path / "variant.json"
    bench.run([*TINY_TRAIN, "--variant", "bcddpg_bc", "algo.behaviour_critic_weight=1.0",
               "--json", str(path)])
    result = json.loads(path.read_text())
    fig = result["figures"]
    assert fig["bcddpg_bc"]["updates_per_s"] > 0
    assert fig["bcddpg_bc"]["relative_to_ddpg"]["updates_per_s"] > 0
    assert result["config"]["bcddpg_bc"]["algo"]["behaviour_critic_weight"] == 1.0
    assert result["config"]["bcddpg"]["algo"]["behaviour_critic_weight"] == 0.0
    assert result["bench"]["variant"] == [["bcddpg_bc", "algo.behaviour_critic_weight=1.0"]]
    # the breakdown re-enacts the update without a behaviour critic: not given for the variant
    assert set(result["breakdown"]) == {"bcddpg", "ddpg"}
    assert "bcddpg_bc" in capsys.readouterr().out


@pytest.mark.parametrize("variant", [["bcddpg", "algo.behaviour_critic_weight=1.0"], ["alone"]])
def test_bench_train_rejects_a_variant_without_its_own_label_or_overrides(variant, capsys):
    with pytest.raises(SystemExit):
        bench.run(["train", "--variant", *variant])
    assert "--variant" in capsys.readouterr().err


def test_bench_collect_compares_one_and_two_collector_processes(tmp_path, capsys):
    path = tmp_path / "collect.json"
    bench.run(["collect", "--batch-sizes", "4", "--workers", "2", "--steps", "2", "--repeats",
               "2", "--json", str(path)])
    printed = capsys.readouterr().out
    assert "flock-bench collect" in printed and "threads: 1" in printed
    fig = json.loads(path.read_text())["figures"]["4"]
    assert fig["frames_per_s"]["1"] > 0 and fig["frames_per_s"]["2"] > 0
    assert fig["ratio_multi_over_single"] == fig["frames_per_s"]["2"] / fig["frames_per_s"]["1"]
