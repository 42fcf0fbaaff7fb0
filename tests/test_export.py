"""Export of trained actors (flock_torchrl/twin/export.py) and `flock-bench export`: the exported
TorchScript and ONNX files give the original actor's actions on real FlockingEnv observations."""

import json
from pathlib import Path

import pytest
import torch

from flock_torchrl import bench
from flock_torchrl.checkpoint import load_trained_policy
from flock_torchrl.dynamics import observation_sizes
from flock_torchrl.twin.export import (OnboardActor, export_policy, load_exported, main,
                                       onnx_available, real_observations)

ROOT = Path(__file__).resolve().parents[1]
BCDDPG = ROOT / "results/train_seed0/bcddpg_seed0_best.pt"
DDPG = ROOT / "results/train_seed0/ddpg_seed0_best.pt"
needs_files = pytest.mark.skipif(not (BCDDPG.exists() and DDPG.exists()),
                                 reason="trained actors in results/train_seed0 are missing")
needs_onnx = pytest.mark.skipif(not onnx_available(), reason="onnx/onnxruntime not installed")


@pytest.fixture(scope="module")
def bcddpg_export(tmp_path_factory):
    out = tmp_path_factory.mktemp("bcddpg")
    return export_policy(BCDDPG, out, steps=10, seed=1)


@needs_files
@pytest.mark.parametrize("path", [BCDDPG, DDPG], ids=["bcddpg", "ddpg"])
def test_exported_actor_matches_original_on_env_observations(path, tmp_path):
    policy = load_trained_policy(path)
    result = export_policy(path, tmp_path, steps=8, seed=2)
    manifest = json.loads((tmp_path / "export.json").read_text())
    assert manifest == json.loads(json.dumps(result.manifest))
    assert manifest["inputs"] == (["observation", "neighbour_history"]
                                  if policy.name == "bcddpg" else ["observation"])
    # other layouts than those of the export's own check, one UAV per call (batch 1)
    inputs = real_observations(policy, steps=15, seed=5)
    reference = inputs["action"]
    assert reference.shape == (15 * 2 * 6, 2)
    assert reference.std(0).min() > 1e-3  # real, varied decisions, not a constant
    runtimes = ["torchscript"] + (["onnx"] if onnx_available() else [])
    for runtime in runtimes:
        actor = load_exported(tmp_path, runtime)
        got = torch.cat([actor(inputs["observation"][i:i + 1],
                               inputs["neighbour_history"][i:i + 1])
                         for i in range(reference.shape[0])])
        assert got.shape == reference.shape
        assert torch.allclose(got, reference, atol=1e-5), (runtime, (got - reference).abs().max())
        assert got.abs().max() <= 1.0


@needs_files
@needs_onnx
def test_export_files_and_batch(bcddpg_export):
    out = bcddpg_export.out_dir
    assert {p.name for p in out.iterdir()} == {"actor.ts", "actor.onnx", "export.json"}
    parity = bcddpg_export.manifest["parity"]
    assert parity["rows"] == 10 * 2 * 6
    assert set(parity["max_abs_diff"]) == {"module", "torchscript", "torchscript_batch", "onnx",
                                           "onnx_batch"}
    assert max(parity["max_abs_diff"].values()) <= 1e-5
    assert bcddpg_export.manifest["input_shapes"] == {"observation": [1, 47],
                                                      "neighbour_history": [1, 4, 25]}
    import onnx
    model = onnx.load(str(out / "actor.onnx"))
    onnx.checker.check_model(model)
    assert [i.name for i in model.graph.input] == ["observation", "neighbour_history"]
    assert any(node.op_type == "LSTM" for node in model.graph.node)


@needs_files
def test_onboard_actor_rejects_bad_input_and_bad_actor(bcddpg_export):
    policy = load_trained_policy(BCDDPG)
    onboard = OnboardActor(policy.module, observation_sizes(policy.config.env.task_config()))
    with pytest.raises(ValueError, match=r"observation has shape \(1, 46\)"):
        onboard(torch.zeros(1, 46), torch.zeros(1, 4, 25))
    with pytest.raises(ValueError, match="neighbour_history has shape None"):
        onboard(torch.zeros(1, 47))
    with pytest.raises(ValueError, match="expected the TensorDictSequential"):
        OnboardActor(torch.nn.Linear(47, 2), observation_sizes(policy.config.env.task_config()))
    with pytest.raises(ValueError, match="runtime='tflite'"):
        load_exported(bcddpg_export.out_dir, "tflite")
    with pytest.raises(FileNotFoundError, match="not an export folder"):
        load_exported(ROOT / "results", "torchscript")


@needs_files
def test_export_cli(tmp_path, capsys):
    assert main([str(DDPG), str(tmp_path), "--no-onnx", "--steps", "3"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["files"] == {"torchscript": "actor.ts"}
    assert not (tmp_path / "actor.onnx").exists()
    with pytest.raises(SystemExit):
        main([str(DDPG), str(tmp_path), "--steps", "0"])
    assert "--steps=0 must be >= 1" in capsys.readouterr().err


@needs_files
def test_bench_export_smoke(tmp_path, capsys):
    path = tmp_path / "bench.json"
    result = bench.run(["export", str(BCDDPG), "--calls", "20", "--repeats", "2", "--warmup",
                        "5", "--obs-steps", "2", "--json", str(path)])
    printed = capsys.readouterr().out
    subjects = ["torch module", "plain module", "TorchScript"] + (
        ["ONNX Runtime", "onboard step (ONNX)"] if onnx_available() else [])
    for text in subjects + ["torch threads: 1", "onnxruntime intra-op threads: 1", "load avg"]:
        assert text in printed
    assert list(result["figures"]) == subjects
    for name in subjects:
        fig = result["figures"][name]
        assert fig["calls"] == 40
        assert 0 < fig["min_s"] <= fig["median_s"] <= fig["p99_s"]
    assert result["figures"]["torch module"]["ratio_median_vs_torch_module"] == 1.0
    assert json.loads(path.read_text())["header"]["threads"] == 1
