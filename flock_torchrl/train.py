"""`flock-train`: train a flocking policy, then evaluate it (docs/training.md)."""

from __future__ import annotations

import sys
from collections.abc import Collection
from pathlib import Path

import hydra
from omegaconf import DictConfig

from flock_torchrl import CONF_DIR
from flock_torchrl.checkpoint import (find_checkpoint, init_networks, read_saved_config, restore,
                                      run_folder)
from flock_torchrl.config import (TrainConfig, TrainConfigError, check_resume_overrides,
                                  override_key, resumed_config, train_config_from_hydra)
from flock_torchrl.experiment import STOP_SIGNALS, Experiment
from flock_torchrl.fields import reports_errors
from flock_torchrl.task import TaskConfigError


def run(cfg: TrainConfig, run_dir: Path, given: Collection[str] = ()) -> dict:
    """Train (or resume) `cfg` in `run_dir`; run the final evaluation when training finished.
    `given`: the dotted keys set on the command line (a resume keeps the run's other settings)."""
    checkpoint = None
    if cfg.resume:
        checkpoint = find_checkpoint(cfg.resume)
        cfg = resumed_config(read_saved_config(checkpoint), cfg, given)
        run_dir = run_folder(checkpoint)
    experiment = Experiment(cfg, run_dir)
    if checkpoint is not None:
        restore(experiment, checkpoint)
    elif cfg.init_from:
        init_networks(experiment, cfg.init_from)
    stats = experiment.train(stop_after_frames=cfg.experiment.stop_after_frames)
    finished = stats["frames"] >= cfg.experiment.total_frames or (
        cfg.experiment.max_wall_minutes is not None
        and stats["train_seconds"] >= 60 * cfg.experiment.max_wall_minutes)
    if finished and stats["stopped_by"] is None and (note := experiment.no_onset_note()):
        print(note, file=sys.stderr)
    # the evaluation protocol is the flocking task's (natively or through PettingZoo)
    if cfg.experiment.final_eval and finished and stats["stopped_by"] is None \
            and cfg.env.kind != "vmas":
        from flock_torchrl.evaluate import evaluate_trained

        evaluate_trained(cfg, run_dir)
    return {**stats, "run_dir": run_dir}


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="config")
@reports_errors(TrainConfigError, TaskConfigError)
def main(cfg: DictConfig) -> None:
    from hydra.core.hydra_config import HydraConfig

    overrides = list(HydraConfig.get().overrides.task)
    given = {override_key(o) for o in overrides}
    if cfg.get("resume"):  # before the composed config, which a resume mostly ignores
        check_resume_overrides(cfg.resume, overrides)
    train_cfg = train_config_from_hydra(cfg)
    if train_cfg.check_only:
        if train_cfg.resume:
            resumed_config(read_saved_config(find_checkpoint(train_cfg.resume)), train_cfg, given)
        print(f"flock-train: settings checked, nothing trained ({' '.join(overrides)})")
        return
    stats = run(train_cfg, Path(HydraConfig.get().runtime.output_dir), given)
    exit_if_signalled(stats)


def exit_if_signalled(stats: dict) -> None:
    """After a stop signal (checkpoint written) exit with 128 + the signal's number, as a
    killed process would: a scheduler sees the run unfinished, and a sweep stops there."""
    stopped_by = next((s for s in STOP_SIGNALS if s.name == stats["stopped_by"]), None)
    if stopped_by is None:
        return
    print(f"flock-train: stopped by {stopped_by.name} at {stats['frames']} frames; checkpoint "
          f"written, continue with: flock-train resume={stats['run_dir']}", file=sys.stderr)
    raise SystemExit(128 + stopped_by)


if __name__ == "__main__":
    main()
