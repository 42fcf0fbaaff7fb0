"""TD3 with independent, parameter-sharing UAVs, the BCDDPG or the MLP actor.

torchrl's `TD3Loss`: twin critics (the smaller target Q), target-policy smoothing (clipped
Gaussian noise on the target actor's action) and actor plus target updates delayed to every
`policy_delay`-th critic update. Exploration, replay and observation handling are DDPG's.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.objectives import TD3Loss

from flock_torchrl.algorithms.common import AlgorithmConfigError
from flock_torchrl.algorithms.ddpg import DDPG, DDPGConfig


@dataclass
class TD3Config(DDPGConfig):
    """DDPG's settings plus TD3's; `conf/algo/td3.yaml` comments each."""

    num_critics: int = 2  # twin critics; the target is the smallest of their estimates
    policy_noise: float = 0.2  # std of the noise added to the target actor's action
    noise_clip: float = 0.5  # that noise is clipped to [-noise_clip, noise_clip]
    policy_delay: int = 2  # actor and target networks update every policy_delay critic updates

    def validate(self) -> None:
        super().validate()
        if self.num_critics < 1:
            raise AlgorithmConfigError(f"algo.num_critics={self.num_critics} must be >= 1")
        if self.policy_noise < 0:
            raise AlgorithmConfigError(f"algo.policy_noise={self.policy_noise} must be >= 0")
        if self.noise_clip < 0:
            raise AlgorithmConfigError(f"algo.noise_clip={self.noise_clip} must be >= 0")
        if self.policy_delay < 1:
            raise AlgorithmConfigError(f"algo.policy_delay={self.policy_delay} must be >= 1")


class TD3(DDPG):
    """TD3 (by `config.actor`: the BCDDPG actor or an MLP) for parameter-sharing UAVs."""

    config_class = TD3Config

    def _make_loss(self, actor, critic):
        spec = self.env_info.action_spec[("agents", "action")]
        loss = TD3Loss(actor_network=actor, qvalue_network=critic,
                       bounds=(float(spec.space.low.min()), float(spec.space.high.max())),
                       num_qvalue_nets=self.config.num_critics,
                       policy_noise=self.config.policy_noise, noise_clip=self.config.noise_clip,
                       loss_function="l2", delay_actor=True, delay_qvalue=True)
        loss.set_keys(action=("agents", "action"))
        self.critic_updates = 0
        return loss, loss.qvalue_network_params

    def update(self, sample: TensorDictBase) -> dict[str, torch.Tensor]:
        self.critic_updates += 1
        loss_value, value_info = self.loss.value_loss(sample)
        total = loss_value
        out = {"loss_value": loss_value.detach(), "q_value": value_info["pred_value"].mean()}
        update_actor = self.critic_updates % self.config.policy_delay == 0
        if update_actor:
            loss_actor, _ = self.loss.actor_loss(sample)
            total = total + loss_actor
            out["loss_actor"] = loss_actor.detach()
            extra, extra_stats = self._actor_extras(sample)
            if extra is not None:
                total = total + extra
            out.update(extra_stats)
        actor_side = [self.actor_optimizer] + self._behaviour_optimizers()
        for optimizer in [self.critic_optimizer] + actor_side:
            optimizer.zero_grad(set_to_none=True)
        total.backward()
        self._clip(self.critic_optimizer)
        self.critic_optimizer.step()
        if update_actor:  # the behaviour critic learns at the actor's pace
            for optimizer in actor_side:
                self._clip(optimizer)
                optimizer.step()
            self.target_updater.step()
            self._update_targets_and_average()
        return out

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "critic_updates": self.critic_updates}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.critic_updates = state["critic_updates"]
