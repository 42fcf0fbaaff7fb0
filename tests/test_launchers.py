"""Hydra launchers as config: a two-seed sweep through submitit (its local executor, as a Slurm
sweep runs) and through joblib, each run in its own process."""

import subprocess
import sys

import pytest
import torch
from hydra import compose, initialize_config_dir

from flock_torchrl import CONF_DIR
from test_training import TINY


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
