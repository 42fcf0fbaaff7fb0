"""What an algorithm plug-in provides to the one training loop (`flock_torchrl/experiment.py`).

An algorithm is a class deriving from `Algorithm` with a typed config dataclass in
`config_class`; `conf/algo/<name>.yaml` names the class in `_target_` and sets the config fields.
The loop only calls the methods below, so a user's algorithm plugs in by config alone.
"""

from __future__ import annotations

import abc
import dataclasses
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Composite

from flock_torchrl.fields import check_fields
from flock_torchrl.task import TaskConfig


class AlgorithmConfigError(ValueError):
    """An algorithm setting has a value the algorithm cannot run with."""


@dataclass
class TrainingHyperparameters:
    """The loop's settings an algorithm needs to build its losses and optimizers."""

    gamma: float
    actor_lr: float
    critic_lr: float
    tau: float
    total_frames: int
    max_grad_norm: float | None


@dataclass
class EnvInfo:
    """What an algorithm may know of the environment when it builds its networks."""

    observation_sizes: dict[str, int]
    action_spec: Composite  # full action spec, with the ("agents", "action") leaf
    n_agents: int
    history_length: int
    task: TaskConfig | None  # the flocking task; None for another task (env.kind=vmas)
    kind: str = "flocking"  # env.kind: only "flocking" has the task's observation blocks


class Algorithm(abc.ABC):
    """Builds an algorithm's networks, losses and optimizers, and performs its updates."""

    config_class: ClassVar[type]
    # on-policy: each collected batch replaces the buffer's content, sampled without replacement
    on_policy: ClassVar[bool] = False

    def __init__(self, config: Any, env_info: EnvInfo, hparams: TrainingHyperparameters,
                 device: torch.device):
        self.config, self.env_info, self.hparams, self.device = config, env_info, hparams, device

    @property
    @abc.abstractmethod
    def policy(self) -> TensorDictModuleBase:
        """The deterministic actor, as deployed and evaluated."""

    @property
    @abc.abstractmethod
    def exploration_policy(self) -> TensorDictModuleBase:
        """The actor used by the collector during training."""

    def extra_eval_policies(self) -> dict[str, TensorDictModuleBase]:
        """Other deterministic actors the periodic evaluation also flies, logged under
        `eval_<name>/` (for example the online actor beside a weight-averaged `policy`)."""
        return {}

    def process_batch(self, batch: TensorDictBase) -> TensorDictBase:
        """What of a collected batch `[B, T]` goes into the replay buffer (default: all of it)."""
        return batch.reshape(-1)

    @abc.abstractmethod
    def update(self, sample: TensorDictBase) -> dict[str, torch.Tensor]:
        """One optimization step on a replay sample; returns the losses (detached scalars)."""

    def after_collection(self, frames: int) -> None:
        """Called once per collected batch with its frame count (noise annealing and the like)."""

    def set_learning_rate_scale(self, scale: float) -> None:
        """Set every learning rate to `scale` times its configured value (the loop calls this
        before each batch's updates when `experiment.lr_end_fraction` < 1)."""
        raise NotImplementedError(f"{type(self).__name__} has no learning-rate schedule")

    @abc.abstractmethod
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue training: networks, targets, optimizers, noise."""

    @abc.abstractmethod
    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what `state_dict` returned."""

    def init_from_state(self, state: dict[str, Any]) -> None:
        """Start from another run's `state_dict` (`init_from`): its networks, target networks
        and optimizer moments, with this run's optimizer settings (learning rates, ...)."""
        own = self.state_dict()
        self.load_state_dict({key: with_own_settings(value, own[key])
                              if is_optimizer_state(value) else value
                              for key, value in state.items()})


def is_optimizer_state(value: Any) -> bool:
    return isinstance(value, dict) and set(value) == {"state", "param_groups"}


def with_own_settings(saved: dict[str, Any], own: dict[str, Any]) -> dict[str, Any]:
    """An optimizer state dict with `saved`'s moments and `own`'s param groups (lr, betas, ...)."""
    if len(saved["param_groups"]) != len(own["param_groups"]):
        raise ValueError(f"{len(saved['param_groups'])} parameter groups saved, "
                         f"{len(own['param_groups'])} here")
    return {"state": saved["state"], "param_groups": own["param_groups"]}


def build_config(config_class: type, values: dict[str, Any]):
    """The typed config of an algorithm from its YAML values; unknown keys are named."""
    names = {f.name for f in dataclasses.fields(config_class)}
    unknown = set(values) - names
    if unknown:
        raise AlgorithmConfigError(f"unknown setting(s) {sorted(unknown)} for "
                                   f"{config_class.__name__}; known: {sorted(names)}")
    check_fields(config_class, values, AlgorithmConfigError, "algo.")
    try:
        config = config_class(**values)
    except TypeError as error:
        raise AlgorithmConfigError(f"{config_class.__name__}: {error}") from error
    validate = getattr(config, "validate", None)
    if callable(validate):
        try:
            validate()
        except AlgorithmConfigError:
            raise
        except ValueError as error:  # a user's config may raise plain ValueError
            raise AlgorithmConfigError(f"{config_class.__name__}: {error}") from error
    return config


def scale_reward(transitions: TensorDictBase, factor: float,
                 rewards: tuple[str, ...] = ("reward",)) -> TensorDictBase:
    """Multiply each `("next", "agents", <reward>)` of `rewards` by `factor` in place (what the
    critics see)."""
    if factor != 1.0:
        for reward in rewards:
            key = ("next", "agents", reward)
            transitions.set(key, transitions.get(key) * factor)
    return transitions


def flatten_active_agents(batch: TensorDictBase, keys: list, next_keys: list) -> TensorDict:
    """Agent transitions `[K]` of the UAVs flying at the start of each step of `batch`.

    Independent learners with shared parameters learn from each UAV's transition on its own;
    UAVs that already arrived or crashed add nothing (zero reward, no control).
    """
    agents = batch.get("agents")
    active = agents.get("status") == 0
    flat = agents.select(*keys)[active]
    flat_next = batch.get(("next", "agents")).select(*next_keys)[active]
    return TensorDict({"agents": flat, "next": TensorDict({"agents": flat_next},
                                                          batch_size=flat.batch_size)},
                      batch_size=flat.batch_size)
