"""IPPO and MAPPO: torchrl's `ClipPPOLoss` with GAE, collected on-policy through the same loop.

The actor is the BCDDPG or MLP actor with its pre-tanh output as the location of a `TanhNormal`
(a learned, state-independent log-std per action dimension), so the deterministic policy is
the same `tanh(pre-activation)` the DDPG actors deploy. IPPO's value function reads each UAV's
own observation; MAPPO's (`centralized_value`) every UAV's (`models/central.py: CentralValue`).
Each collected batch replaces the replay buffer's content (`on_policy`); the loop's
`updates_per_batch` minibatches of `batch_size` steps are drawn from it without replacement.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, ClassVar

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.modules import ProbabilisticActor, TanhNormal
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from flock_torchrl.algorithms.common import (Algorithm, AlgorithmConfigError, EnvInfo,
                                             TrainingHyperparameters, scale_reward)
from flock_torchrl.algorithms.ddpg import OBS_KEYS, validate_actor
from flock_torchrl.models import NetworkConfig, make_bcddpg_actor, make_mlp_actor, make_value
from flock_torchrl.models.central import make_central_value

LOC, SCALE = ("agents", "action_preactivation"), ("agents", "action_scale")
ACTION, LOG_PROB = ("agents", "action"), ("agents", "action_log_prob")
ACTIVE = ("agents", "active")


@dataclass
class PPOConfig:
    """Settings of IPPO / MAPPO; `conf/algo/ippo.yaml` and `mappo.yaml` comment each."""

    actor: str = "bcddpg"  # "bcddpg" or "mlp"
    network: NetworkConfig = field(default_factory=NetworkConfig)
    centralized_value: bool = False  # MAPPO: the value of UAV i reads every UAV's observation
    scale_observations: bool = True
    reward_scale: float = 0.1
    clip_epsilon: float = 0.2
    gae_lambda: float = 0.95
    entropy_coeff: float = 1e-3
    critic_coeff: float = 1.0
    init_log_std: float = -1.0  # the exploration std starts at exp(-1) ~ 0.37 (pre-tanh)
    normalize_advantage: bool = True

    def __post_init__(self):
        if isinstance(self.network, dict):
            self.network = NetworkConfig(**self.network)

    def validate(self) -> None:
        validate_actor(self.actor, self.network)
        if not 0 < self.clip_epsilon < 1:
            raise AlgorithmConfigError(f"algo.clip_epsilon={self.clip_epsilon} must be in (0, 1)")
        if not 0 <= self.gae_lambda <= 1:
            raise AlgorithmConfigError(f"algo.gae_lambda={self.gae_lambda} must be in [0, 1]")
        for name in ("entropy_coeff", "critic_coeff"):
            if getattr(self, name) < 0:
                raise AlgorithmConfigError(f"algo.{name}={getattr(self, name)} must be >= 0")
        if self.reward_scale <= 0:
            raise AlgorithmConfigError(f"algo.reward_scale={self.reward_scale} must be > 0")


class LogStd(torch.nn.Module):
    """A learned, state-independent std per action dimension, broadcast to the location."""

    def __init__(self, action_dim: int, init: float):
        super().__init__()
        self.log_std = torch.nn.Parameter(torch.full((action_dim,), float(init)))

    def forward(self, loc: torch.Tensor) -> torch.Tensor:
        return self.log_std.clamp(-5.0, 2.0).exp().expand_as(loc)


class PPO(Algorithm):
    """IPPO, or MAPPO with `centralized_value`, for parameter-sharing UAVs."""

    config_class = PPOConfig
    on_policy: ClassVar[bool] = True

    def __init__(self, config: PPOConfig, env_info: EnvInfo, hparams: TrainingHyperparameters,
                 device: torch.device):
        super().__init__(config, env_info, hparams, device)
        sizes, net = env_info.observation_sizes, config.network
        native = env_info.kind == "flocking"
        if not native:
            net = dataclasses.replace(net, egocentric=False)
        task = env_info.task if config.scale_observations else None
        action_dim = env_info.action_spec["agents", "action"].shape[-1]
        deterministic = (make_bcddpg_actor(sizes, net, task, action_dim)
                         if config.actor == "bcddpg" else make_mlp_actor(sizes, net, task,
                                                                         action_dim))
        spec = env_info.action_spec["agents", "action"]
        # without its final tanh: the distribution writes the action (and would find the one
        # stored in a replay sample overwritten otherwise)
        location = TensorDictSequential(*list(deterministic.module)[:-1])
        self.actor = ProbabilisticActor(
            TensorDictSequential(location, TensorDictModule(
                LogStd(action_dim, config.init_log_std), in_keys=[LOC], out_keys=[SCALE])),
            in_keys={"loc": LOC, "scale": SCALE}, out_keys=[ACTION],
            distribution_class=TanhNormal,
            distribution_kwargs={"low": spec.space.low.min().item(),
                                 "high": spec.space.high.max().item()},
            return_log_prob=True, log_prob_key=LOG_PROB).to(device)
        value = (make_central_value(sizes, net, env_info.n_agents, task)
                 if config.centralized_value else make_value(sizes, net, task)).to(device)
        self.loss = ClipPPOLoss(self.actor, value, clip_epsilon=config.clip_epsilon,
                                entropy_coeff=config.entropy_coeff,
                                critic_coeff=config.critic_coeff, loss_critic_type="l2",
                                normalize_advantage=config.normalize_advantage)
        self.loss.set_keys(reward=("agents", "reward"), done=("agents", "done"),
                           terminated=("agents", "terminated"), action=ACTION,
                           sample_log_prob=LOG_PROB, value=("agents", "state_value"),
                           advantage=("agents", "advantage"),
                           value_target=("agents", "value_target"))
        self.loss.loss_mask_key = ACTIVE
        self.gae = GAE(gamma=hparams.gamma, lmbda=config.gae_lambda, value_network=value,
                       average_gae=False)
        self.gae.set_keys(reward=("agents", "reward"), done=("agents", "done"),
                          terminated=("agents", "terminated"), value=("agents", "state_value"),
                          advantage=("agents", "advantage"),
                          value_target=("agents", "value_target"))
        self.optimizer = torch.optim.Adam([
            {"params": list(self.actor.parameters()), "lr": hparams.actor_lr},
            {"params": list(value.parameters()), "lr": hparams.critic_lr}])
        self._value = value
        keys = (OBS_KEYS + (["neighbour_history"] if config.actor == "bcddpg" else [])) \
            if native else ["observation"]
        self._keys = keys + ["status"]

    @property
    def policy(self):
        return self.actor

    @property
    def exploration_policy(self):
        return self.actor

    @torch.no_grad()
    def process_batch(self, batch: TensorDictBase) -> TensorDictBase:
        """GAE over each UAV's steps of the batch `[B, T]`, then steps `[B * T]` (agents kept)."""
        agents = ("agents",)
        keep = batch.select(*[agents + (k,) for k in self._keys + ["action", "action_log_prob"]],
                            *[("next",) + agents + (k,) for k in
                              self._keys + ["reward", "done", "terminated"]])
        keep = scale_reward(keep.detach(), self.config.reward_scale)
        self.gae(keep)
        steps = keep.reshape(-1)
        steps.set(ACTIVE, steps.get(("agents", "status")) == 0)
        return steps

    def update(self, sample: TensorDictBase) -> dict[str, torch.Tensor]:
        losses = self.loss(sample)
        total = losses["loss_objective"] + losses["loss_critic"] + losses.get(
            "loss_entropy", torch.zeros(()))
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        if self.hparams.max_grad_norm is not None:
            params = [p for group in self.optimizer.param_groups for p in group["params"]]
            torch.nn.utils.clip_grad_norm_(params, self.hparams.max_grad_norm)
        self.optimizer.step()
        out = {"loss_actor": losses["loss_objective"].detach(),
               "loss_value": losses["loss_critic"].detach()}
        if "entropy" in losses:
            out["entropy"] = losses["entropy"].detach()
        return out

    def set_learning_rate_scale(self, scale: float) -> None:
        actor, value = self.optimizer.param_groups
        actor["lr"], value["lr"] = self.hparams.actor_lr * scale, self.hparams.critic_lr * scale

    def state_dict(self) -> dict[str, Any]:
        return {"loss": self.loss.state_dict(), "optimizer": self.optimizer.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.loss.load_state_dict(state["loss"])
        self.optimizer.load_state_dict(state["optimizer"])
