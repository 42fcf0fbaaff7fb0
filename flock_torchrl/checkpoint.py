"""Save and restore a whole training run with `torchrl.checkpoint`.

A checkpoint holds everything the run needs to continue exactly: the algorithm (networks, target
networks, optimizers, exploration noise), the replay buffer, the env's episodes and generator,
the history window, the collector's pending tensordict, the global RNG, the counters (the
logger's step is the frame count; CSV logs append on resume) and the resolved config. torchrl
writes each checkpoint into a staging folder and renames it into place, so a kill mid-write
leaves the previous checkpoints intact; the newest `keep_checkpoints` are kept.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from torchrl.checkpoint import (Checkpoint, CheckpointRotation, GlobalRNGState,
                                StateDictCheckpointAdapter)

from flock_torchrl.config import TrainConfig, train_config_from_hydra

if TYPE_CHECKING:
    from flock_torchrl.experiment import Experiment

CHECKPOINT_DIR = "checkpoints"
LOAD_KWARGS = {"weights_only": False}  # our own files: they hold tensordicts and optimizer state


class _StateHolder:
    """A `state_dict` / `load_state_dict` pair over callables, for torchrl's state-dict adapter."""

    def __init__(self, get, put):
        self._get, self._put = get, put

    def state_dict(self) -> dict[str, Any]:
        return self._get()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self._put(state)


def _collector_carrier(experiment: "Experiment"):
    # torchrl's Collector keeps the tensordict of the next step in `_carrier` and offers no
    # public accessor; the exact-resume test fails if that ever changes.
    return experiment.collector._carrier


def _set_collector_carrier(experiment: "Experiment", carrier) -> None:
    experiment.collector._carrier = carrier


def _run_state(experiment: "Experiment") -> dict[str, Any]:
    env = experiment.env
    return {
        "algorithm": experiment.algorithm.state_dict(),
        "buffer": experiment.buffer.state_dict(),
        # only FlockingEnv in this process can save its episodes; others restart on resume
        "env": env.base_env.state_dict_for_checkpoint() if experiment.exact_resume else None,
        "env_transform": env.transform.state_dict() if experiment.exact_resume else None,
        "carrier": _collector_carrier(experiment).clone() if experiment.exact_resume else None,
        "running_return": experiment.running_return.clone(),
    }


def _load_run_state(experiment: "Experiment", state: dict[str, Any]) -> None:
    experiment.algorithm.load_state_dict(state["algorithm"])
    experiment.buffer.load_state_dict(state["buffer"])
    if state["env"] is not None:
        experiment.env.transform.load_state_dict(state["env_transform"])
        experiment.env.base_env.load_state_dict_from_checkpoint(state["env"])
        _set_collector_carrier(experiment, state["carrier"])
    elif experiment.workers == 1:
        _set_collector_carrier(experiment, experiment.env.reset())
    experiment.running_return = state["running_return"]


def _checkpoint(experiment: "Experiment", counters: dict, config: dict) -> Checkpoint:
    actor = experiment.algorithm.policy
    ck = Checkpoint(run=_StateHolder(lambda: _run_state(experiment),
                                     lambda s: _load_run_state(experiment, s)),
                    policy=_StateHolder(actor.state_dict, lambda s: None),
                    rng=GlobalRNGState(), counters=counters, config=config)
    ck.register_adapter(_StateHolder, StateDictCheckpointAdapter(payload_format="torch"))
    return ck


class RunCheckpointer:
    """Writes the run's checkpoints into `<run>/checkpoints/checkpoint-<frames>`."""

    def __init__(self, experiment: "Experiment"):
        self.experiment = experiment
        self.rotation = CheckpointRotation(experiment.run_dir / CHECKPOINT_DIR,
                                           keep_last=experiment.cfg.experiment.keep_checkpoints)

    def save(self) -> Path:
        exp = self.experiment
        exp.counters["last_checkpoint_frames"] = exp.counters["frames"]
        path = self.rotation.save(_checkpoint(exp, dict(exp.counters), exp.cfg.to_dict()),
                                  step=exp.counters["frames"],
                                  metadata={"frames": exp.counters["frames"],
                                            "algo": exp.cfg.algo_name})
        save_policy(exp, exp.run_dir / "policy.pt")
        return path

    def latest(self) -> Path | None:
        return self.rotation.latest()


def find_checkpoint(path: str | Path) -> Path:
    """The checkpoint folder of `path`: a checkpoint itself, or the newest in a run folder."""
    path = Path(path).expanduser()
    if (path / "manifest.json").exists() or path.name.startswith("checkpoint-"):
        if not path.exists():
            raise FileNotFoundError(f"checkpoint {path} does not exist")
        return path
    latest = CheckpointRotation(path / CHECKPOINT_DIR, keep_last=1).latest() \
        if (path / CHECKPOINT_DIR).is_dir() else None
    if latest is None:
        raise FileNotFoundError(f"{path} is neither a checkpoint nor a run folder with "
                                f"checkpoints in {path / CHECKPOINT_DIR}")
    return latest


def run_folder(path: str | Path) -> Path:
    """The run folder of `path`'s checkpoint (`path`: a checkpoint or a run folder)."""
    return find_checkpoint(path).parent.parent


def read_saved_config(path: str | Path) -> dict[str, Any]:
    """The resolved config a checkpoint was written with (without loading the rest)."""
    ck = Checkpoint(config={})
    result = ck.load(find_checkpoint(path), components=["config"], strict="ignore")
    return result.values["config"]


def read_saved_counters(path: str | Path) -> dict[str, Any]:
    """The counters a checkpoint was written with (frames, restarts, the kept evaluation's
    frames and score, training seconds), without loading the rest."""
    ck = Checkpoint(counters={})
    return ck.load(find_checkpoint(path), components=["counters"],
                   strict="ignore").values["counters"]


def restore(experiment: "Experiment", path: str | Path) -> Path:
    """Load the checkpoint at `path` (or the newest of a run folder) into `experiment`."""
    checkpoint_path = find_checkpoint(path)
    saved = read_saved_counters(checkpoint_path)
    if saved.get("restarts", 0) != experiment.counters["restarts"]:
        # the networks and noise schedule of a later attempt are built for its own seed and frames
        experiment.start_attempt(saved["restarts"], saved["attempt_start_frames"])
    counters = dict(experiment.counters)
    ck = _checkpoint(experiment, counters, {})
    result = ck.load(checkpoint_path, tensor_load_kwargs=LOAD_KWARGS)
    experiment.counters.update(result.values["counters"])
    return checkpoint_path


def read_algorithm_state(path: str | Path) -> tuple[Path, dict[str, Any]]:
    """The algorithm state (networks, target networks, optimizers, noise) of the checkpoint at
    `path` (or the newest of a run folder), and that checkpoint's path."""
    checkpoint_path = find_checkpoint(path)
    saved = {}
    ck = Checkpoint(run=_StateHolder(dict, saved.update))
    ck.register_adapter(_StateHolder, StateDictCheckpointAdapter(payload_format="torch"))
    ck.load(checkpoint_path, components=["run"], strict="ignore", tensor_load_kwargs=LOAD_KWARGS)
    return checkpoint_path, saved["algorithm"]


def load_algorithm_state(algorithm, path: str | Path) -> Path:
    """Load the whole algorithm state of the checkpoint at `path` into `algorithm`."""
    checkpoint_path, state = read_algorithm_state(path)
    algorithm.load_state_dict(state)
    return checkpoint_path


def init_networks(experiment: "Experiment", path: str | Path) -> Path:
    """Start `experiment` from the networks, target networks and optimizer moments of the
    checkpoint at `path`; its buffer, envs, counters, learning rates and noise schedule stay
    this run's. Fine-tuning, e.g. on the digital twin's calibrated model."""
    try:
        checkpoint_path, state = read_algorithm_state(path)
        experiment.algorithm.init_from_state(state)
        return checkpoint_path
    except (KeyError, RuntimeError, ValueError) as error:
        raise ValueError(f"init_from={str(path)!r}: its algorithm state does not fit "
                         f"{experiment.cfg.algo_name} with this config ({error})") from error


@dataclass
class TrainedPolicy:
    """A trained actor ready to fly, with what its environment must provide."""

    module: torch.nn.Module
    name: str
    history_length: int
    frames: int
    config: TrainConfig
    neighbour_history: str = "frames"  # the window's kind (envs/history.py)


def build_algorithm(cfg: TrainConfig, device: str | torch.device = "cpu"):
    """`cfg`'s algorithm, untrained, without an env (its sizes from the config)."""
    from flock_torchrl.algorithms.common import TrainingHyperparameters
    from flock_torchrl.envs.factory import env_info_for

    env_info = env_info_for(cfg)
    exp = cfg.experiment
    hparams = TrainingHyperparameters(exp.gamma, exp.actor_lr, exp.critic_lr, exp.tau,
                                      exp.total_frames, exp.max_grad_norm)
    return cfg.algorithm_class()(cfg.algorithm_config(), env_info, hparams,
                                 torch.device(device))


def build_actor(cfg: TrainConfig, device: str | torch.device = "cpu") -> torch.nn.Module:
    """The (untrained) deterministic actor of `cfg`'s algorithm."""
    return build_algorithm(cfg, device).policy


def load_trained_policy(path: str | Path, device: str | torch.device = "cpu") -> TrainedPolicy:
    """A policy from `policy.pt`, a checkpoint folder, or a run folder (its `policy.pt`)."""
    path = Path(path).expanduser()
    if path.is_dir() and (path / "policy.pt").exists():
        path = path / "policy.pt"
    if path.is_file():
        try:
            payload = torch.load(path, map_location=device, **LOAD_KWARGS)
            config, actor_state, frames = payload["config"], payload["actor"], payload["frames"]
        except Exception as error:
            raise ValueError(f"{path} is not a trained policy (policy.pt: the actor's weights "
                             f"and its config) that torch can load: {error!r}") from error
    else:
        captured: dict[str, Any] = {}
        ck = Checkpoint(policy=_StateHolder(dict, captured.update), config={}, counters={})
        ck.register_adapter(_StateHolder, StateDictCheckpointAdapter(payload_format="torch"))
        result = ck.load(find_checkpoint(path), components=["policy", "config", "counters"],
                         map_location=device, tensor_load_kwargs=LOAD_KWARGS)
        config, actor_state = result.values["config"], captured
        frames = result.values["counters"]["frames"]
    cfg = train_config_from_hydra(config, run_inputs=False)
    actor = build_actor(cfg, device)
    actor.load_state_dict(actor_state)
    return TrainedPolicy(actor.eval(), cfg.algo_name, cfg.env.history_length, frames, cfg,
                         cfg.env.neighbour_history)


def save_policy(experiment: "Experiment", path: Path) -> None:
    """The deployable actor: its weights and the config that builds it (small; commit it)."""
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"config": experiment.cfg.to_dict(),
                "frames": experiment.counters["frames"],
                "actor": experiment.algorithm.policy.state_dict()}, tmp)
    tmp.replace(path)
