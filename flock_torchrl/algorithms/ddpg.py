"""DDPG with independent, parameter-sharing UAVs: BCDDPG (coupled actor) and plain DDPG (MLP).

torchrl's `DDPGLoss` (TD(0) targets, target actor and critic) with `SoftUpdate`, separate Adam
optimizers for actor and critic, and `AdditiveGaussianModule` exploration annealed over frames.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass, field
from typing import Any

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictSequential
from torchrl.modules import AdditiveGaussianModule
from torchrl.objectives import DDPGLoss, SoftUpdate, ValueEstimators

from flock_torchrl.algorithms.common import (Algorithm, AlgorithmConfigError, EnvInfo,
                                             TrainingHyperparameters, flatten_active_agents,
                                             scale_reward, with_own_settings)
from flock_torchrl.dynamics import BEHAVIOURS
from flock_torchrl.models import NetworkConfig, make_bcddpg_actor, make_critic, make_mlp_actor
from flock_torchrl.models.bcddpg import ACTION, OBSTACLE_ENCODERS, STATE_ACTION_VALUE
from flock_torchrl.models.mlp import ACTIVATIONS, recorded_proposals

ACTOR_KINDS = ("bcddpg", "mlp")
OBS_KEYS = ["obs_target", "obs_neighbours", "obs_obstacles", "observation"]
BEHAVIOUR_REWARD = ("agents", "behaviour_reward")
# BCDDPG's sub-actor proposals, in dyn.BEHAVIOURS order
PROPOSALS = (("agents", "a_target"), ("agents", "a_neighbours"), ("agents", "a_obstacles"))


def outside_spared(pre: torch.Tensor, free: float, slow_free: float | None = None) -> torch.Tensor:
    """mean(d^2), d the distance of each pre-activation from the spared range [-free, free];
    with `slow_free`, the range of the first action component (speed) is [-slow_free, free]."""
    if slow_free is None:
        return (pre.abs() - free).clamp(min=0.0).pow(2).mean()
    low = pre.new_full((pre.shape[-1],), free)
    low[0] = slow_free
    return ((pre - free).clamp(min=0.0) + (-low - pre).clamp(min=0.0)).pow(2).mean()


@dataclass
class DDPGConfig:
    """Settings of (BC)DDPG; `conf/algo/bcddpg.yaml` and `ddpg.yaml` comment each."""

    actor: str = "bcddpg"  # "bcddpg": sub-actors + LSTM + coupler; "mlp": plain DDPG
    network: NetworkConfig = field(default_factory=NetworkConfig)
    noise_sigma_init: float = 0.15  # std of the Gaussian action noise at the start
    noise_sigma_end: float = 0.03  # ... after `noise_anneal_fraction` of the frames
    noise_anneal_fraction: float = 0.5
    scale_observations: bool = True  # bring features to order one (models/scaling.py)
    reward_scale: float = 0.1  # rewards are multiplied by this before they reach the critic
    action_penalty: float = 0.01  # weight of the pre-tanh action penalty in the actor loss
    action_penalty_free: float = 0.0  # pre-tanh magnitude the penalty spares (0: all penalized)
    action_penalty_slow_free: float | None = None  # ... on the slow side of the speed action
    proposal_penalty: float = 0.0  # weight of the same penalty on BCDDPG's sub-actor proposals
    policy_average_tau: float = 0.0  # > 0: deploy an exponential average of the actor's weights
    behaviour_critic_weight: float = 0.0  # > 0: each sub-actor's proposal climbs its behaviour's Q
    proposals_detached: bool = False  # the coupler reads the proposals detached (needs the above)

    def __post_init__(self):
        if isinstance(self.network, dict):
            self.network = NetworkConfig(**self.network)

    def validate(self) -> None:
        validate_actor(self.actor, self.network)
        if not 0 <= self.noise_sigma_end <= self.noise_sigma_init:
            raise AlgorithmConfigError(
                f"algo.noise_sigma_end={self.noise_sigma_end} must be in "
                f"[0, noise_sigma_init={self.noise_sigma_init}]")
        if not 0 < self.noise_anneal_fraction <= 1:
            raise AlgorithmConfigError(
                f"algo.noise_anneal_fraction={self.noise_anneal_fraction} must be in (0, 1]")
        if self.action_penalty < 0:
            raise AlgorithmConfigError(f"algo.action_penalty={self.action_penalty} must be >= 0")
        if self.action_penalty_free < 0:
            raise AlgorithmConfigError(
                f"algo.action_penalty_free={self.action_penalty_free} must be >= 0")
        if self.action_penalty_slow_free is not None and self.action_penalty_slow_free < 0:
            raise AlgorithmConfigError(f"algo.action_penalty_slow_free="
                                       f"{self.action_penalty_slow_free} must be >= 0 or null")
        for name in ("proposal_penalty", "behaviour_critic_weight"):  # on the proposals
            value = getattr(self, name)
            if value < 0:
                raise AlgorithmConfigError(f"algo.{name}={value} must be >= 0")
            if value > 0 and (self.actor != "bcddpg" or not self.network.sub_actor_squash):
                raise AlgorithmConfigError(
                    f"algo.{name}={value} needs squashed sub-actor proposals (algo.actor="
                    f"bcddpg, algo.network.sub_actor_squash=true); this actor is "
                    f"{self.actor!r} with sub_actor_squash={self.network.sub_actor_squash}")
        if self.proposals_detached and self.behaviour_critic_weight <= 0:
            raise AlgorithmConfigError(
                f"algo.proposals_detached=true leaves the sub-actors nothing to learn from "
                f"without the behaviour critic; algo.behaviour_critic_weight is "
                f"{self.behaviour_critic_weight}")
        if not 0 <= self.policy_average_tau <= 1:
            raise AlgorithmConfigError(
                f"algo.policy_average_tau={self.policy_average_tau} must be in [0, 1]")
        if self.reward_scale <= 0:
            raise AlgorithmConfigError(f"algo.reward_scale={self.reward_scale} must be > 0")


def validate_actor(actor: str, network: NetworkConfig) -> None:
    """The actor kind and network settings every actor-based algorithm shares."""
    if actor not in ACTOR_KINDS:
        raise AlgorithmConfigError(f"algo.actor={actor!r} is not one of {ACTOR_KINDS}")
    activations = {"activation": network.activation}
    if network.critic_activation is not None:  # None: the critics take `activation`
        activations["critic_activation"] = network.critic_activation
    for name, value in activations.items():
        if not (isinstance(value, str) and value in ACTIVATIONS):
            raise AlgorithmConfigError(f"algo.network.{name}={value!r} is not one of "
                                       f"{sorted(ACTIVATIONS)}")
    if network.lstm_hidden < 1:
        raise AlgorithmConfigError(f"algo.network.lstm_hidden={network.lstm_hidden} must be >= 1")
    if network.obstacle_encoder not in OBSTACLE_ENCODERS:
        raise AlgorithmConfigError(f"algo.network.obstacle_encoder={network.obstacle_encoder!r} "
                                   f"is not one of {OBSTACLE_ENCODERS}")
    for name in ("sub_actor_widths", "coupler_widths", "actor_widths", "critic_widths"):
        widths = getattr(network, name)
        if any(width < 1 for width in widths):
            raise AlgorithmConfigError(f"algo.network.{name}={widths!r}: every width must be >= 1")
    if network.final_layer_init is not None and not network.final_layer_init > 0:
        raise AlgorithmConfigError(f"algo.network.final_layer_init={network.final_layer_init!r} "
                                   f"must be > 0 or null")


class DDPG(Algorithm):
    """BCDDPG or DDPG (by `config.actor`) for parameter-sharing independent UAVs."""

    config_class = DDPGConfig

    def __init__(self, config: DDPGConfig, env_info: EnvInfo, hparams: TrainingHyperparameters,
                 device: torch.device):
        super().__init__(config, env_info, hparams, device)
        sizes, net = env_info.observation_sizes, config.network
        native = env_info.kind == "flocking"
        if not native:  # another env's observation has no heading to turn the vectors by
            net = dataclasses.replace(net, egocentric=False)
        task = env_info.task if config.scale_observations else None
        self.action_dim = env_info.action_spec["agents", "action"].shape[-1]
        actor = (make_bcddpg_actor(sizes, net, task, self.action_dim, config.proposals_detached)
                 if config.actor == "bcddpg"
                 else make_mlp_actor(sizes, net, task, self.action_dim)).to(device)
        critic = self._make_critic(sizes, net, task).to(device)
        self.loss, critic_params = self._make_loss(actor, critic)
        self.loss.set_keys(reward=("agents", "reward"), done=("agents", "done"),
                           terminated=("agents", "terminated"),
                           state_action_value=("agents", "state_action_value"))
        self.loss.make_value_estimator(ValueEstimators.TD0, gamma=hparams.gamma)
        self.target_updater = SoftUpdate(self.loss, tau=hparams.tau)
        self.actor_optimizer = torch.optim.Adam(
            list(self.loss.actor_network_params.flatten_keys().values()), lr=hparams.actor_lr)
        self.critic_optimizer = torch.optim.Adam(list(critic_params.flatten_keys().values()),
                                                 lr=hparams.critic_lr)
        self.noise = AdditiveGaussianModule(
            spec=env_info.action_spec[("agents", "action")], sigma_init=config.noise_sigma_init,
            sigma_end=config.noise_sigma_end, action_key=("agents", "action"),
            annealing_num_steps=max(1, int(hparams.total_frames * config.noise_anneal_fraction)),
            device=device)
        self._actor = actor
        # the deployed policy: the actor's weights averaged over updates (weight averaging
        # damps the policy's swings between updates); the online actor still explores
        self._average_actor = None
        if config.policy_average_tau > 0:
            self._average_actor = copy.deepcopy(actor).requires_grad_(False)
        self._behaviour = None
        if config.behaviour_critic_weight > 0:
            if not native:
                raise AlgorithmConfigError(
                    f"algo.behaviour_critic_weight={config.behaviour_critic_weight} needs the "
                    f"flocking env's behaviour rewards; env.kind is {env_info.kind!r}")
            self._behaviour = BehaviourCritic(
                make_critic(sizes, net, task, self.action_dim, outputs=len(BEHAVIOURS)).to(device),
                hparams)
        self._exploration = TensorDictSequential(actor, self.noise)
        self._observation_keys = (OBS_KEYS + (["neighbour_history"] if config.actor == "bcddpg"
                                              else [])) if native else ["observation"]

    def _make_critic(self, sizes: dict[str, int], net: NetworkConfig, task):
        """Q(s_i, a_i) of one UAV."""
        return make_critic(sizes, net, task, self.action_dim)

    def _make_loss(self, actor, critic):
        """The torchrl loss over `actor` and `critic`, and the critic parameters it trains."""
        loss = DDPGLoss(actor_network=actor, value_network=critic, delay_actor=True,
                        delay_value=True)
        return loss, loss.value_network_params

    @property
    def policy(self):
        return self._actor if self._average_actor is None else self._average_actor

    def extra_eval_policies(self) -> dict:
        return {} if self._average_actor is None else {"online": self._actor}

    @torch.no_grad()
    def _update_average(self) -> None:
        if self._average_actor is not None:
            for average, online in zip(self._average_actor.parameters(), self._actor.parameters()):
                average.lerp_(online, self.config.policy_average_tau)

    @property
    def exploration_policy(self):
        return self._exploration

    def process_batch(self, batch: TensorDictBase) -> TensorDictBase:
        keys = self._observation_keys
        rewards = ["reward"] + ([BEHAVIOUR_REWARD[-1]] if self._behaviour is not None else [])
        flat = flatten_active_agents(batch, keys + ["action"],
                                     keys + rewards + ["done", "terminated"])
        return scale_reward(flat, self.config.reward_scale, tuple(rewards))

    def update(self, sample: TensorDictBase) -> dict[str, torch.Tensor]:
        losses = self.loss(sample)
        total = losses["loss_actor"] + losses["loss_value"]
        out = {"loss_actor": losses["loss_actor"].detach(),
               "loss_value": losses["loss_value"].detach(),
               "q_value": losses["pred_value"].mean().detach()}
        extra, extra_stats = self._actor_extras(sample)
        if extra is not None:
            total = total + extra
        out.update(extra_stats)
        optimizers = [self.actor_optimizer, self.critic_optimizer] + self._behaviour_optimizers()
        for optimizer in optimizers:
            optimizer.zero_grad(set_to_none=True)
        # the actor losses read the critics through detached parameters: every backward pass
        # must run before any optimizer changes parameters in place
        total.backward()
        for optimizer in optimizers:
            self._clip(optimizer)
            optimizer.step()
        self.target_updater.step()
        self._update_targets_and_average()
        return out

    def _actor_extras(self, sample: TensorDictBase) -> tuple[torch.Tensor | None, dict]:
        """What the actor's loss gets beside -Q: the action and proposal penalties and the
        behaviour critic's losses (None when all are off), from one more pass of the online
        actor over the sample, and their figures to log."""
        cfg = self.config
        if not (cfg.action_penalty or cfg.proposal_penalty or self._behaviour is not None):
            return None, {}
        inputs = sample.select(*self._actor.in_keys, strict=False)
        with recorded_proposals(self._actor) as proposals:
            actor_out = self._actor(inputs)
            proposed = proposals()
        total, stats = 0.0, {}
        if cfg.action_penalty or cfg.proposal_penalty:
            total, stats = self._action_penalty(actor_out, proposed)
        if self._behaviour is not None:
            value_loss, proposal_loss = self._behaviour.losses(
                sample, self._next_target_action(sample), actor_out)
            total = total + value_loss + cfg.behaviour_critic_weight * proposal_loss
            stats.update(loss_behaviour_value=value_loss.detach(),
                         loss_behaviour_proposals=proposal_loss.detach())
        return total, stats

    def _behaviour_optimizers(self) -> list[torch.optim.Optimizer]:
        return [] if self._behaviour is None else [self._behaviour.optimizer]

    def _update_targets_and_average(self) -> None:
        """After an actor step: the behaviour critic's target and the averaged actor."""
        if self._behaviour is not None:
            self._behaviour.update_target()
        self._update_average()

    @torch.no_grad()
    def _next_target_action(self, sample: TensorDictBase) -> torch.Tensor:
        """The target actor's action at the next observations (what the TD targets bootstrap on)."""
        actor = self.loss.actor_network
        nxt = sample.get("next").select(*actor.in_keys, strict=False).clone()
        with self.loss.target_actor_network_params.to_module(actor, preserve_module_state=False):
            return actor(nxt).get(ACTION)

    def _action_penalty(self, actor_out: TensorDictBase,
                        proposals: list[torch.Tensor]) -> tuple[torch.Tensor, dict]:
        """`action_penalty` x mean(max(|p| - free, 0)^2) over the pre-tanh actions p, plus
        `proposal_penalty` x the same over the pre-tanh proposals of BCDDPG's sub-actors,
        and the mean squares of p (and of the proposals) to log. The penalty keeps the actor
        off tanh's flat tails, where the gradient vanishes (a sub-actor whose proposal sits
        there is a constant the coupler cannot move); with
        `action_penalty_free` > 0 it spares |p| <= free, so it does not pull actions towards
        the middle of their range (speed towards v_max / 2). `action_penalty_slow_free` sets
        the spared range's slow end for the speed action (action 0 of the heading mode): the
        speed pre-activation is spared in [-slow_free, free], so a smaller slow_free makes
        holding the UAV still cost what flying at full speed does not. `actor_out`: the online
        actor's pass over the sample; `proposals`: the pre-tanh proposals of that pass."""
        cfg = self.config
        pre = actor_out.get(("agents", "action_preactivation"))
        proposed = torch.cat([p.flatten() for p in proposals]) if cfg.proposal_penalty else None
        total = cfg.action_penalty * outside_spared(pre, cfg.action_penalty_free,
                                                    cfg.action_penalty_slow_free)
        stats = {"action_preactivation_sq": pre.detach().pow(2).mean()}
        if proposed is not None:
            total = total + cfg.proposal_penalty * outside_spared(proposed,
                                                                  cfg.action_penalty_free)
            stats["proposal_preactivation_sq"] = proposed.detach().pow(2).mean()
        return total, stats

    def _clip(self, optimizer: torch.optim.Optimizer) -> None:
        if self.hparams.max_grad_norm is not None:
            params = [p for group in optimizer.param_groups for p in group["params"]]
            torch.nn.utils.clip_grad_norm_(params, self.hparams.max_grad_norm)

    def after_collection(self, frames: int) -> None:
        self.noise.step(frames)

    def set_learning_rate_scale(self, scale: float) -> None:
        for optimizer, lr in ((self.actor_optimizer, self.hparams.actor_lr),
                              (self.critic_optimizer, self.hparams.critic_lr)):
            for group in optimizer.param_groups:
                group["lr"] = lr * scale

    def state_dict(self) -> dict[str, Any]:
        state = {"loss": self.loss.state_dict(), "noise": self.noise.state_dict(),
                 "actor_optimizer": self.actor_optimizer.state_dict(),
                 "critic_optimizer": self.critic_optimizer.state_dict()}
        if self._average_actor is not None:
            state["average_actor"] = self._average_actor.state_dict()
        if self._behaviour is not None:
            state["behaviour_critic"] = self._behaviour.state_dict()
        return state

    def init_from_state(self, state: dict[str, Any]) -> None:
        """... and this run's exploration noise schedule; a behaviour critic the other run had
        and this one has not is dropped."""
        state = {**state, "noise": self.noise.state_dict()}
        saved = state.pop("behaviour_critic", None)
        if self._behaviour is not None and saved is not None:
            own = self._behaviour.optimizer.state_dict()
            state["behaviour_critic"] = {**saved, "optimizer": with_own_settings(
                saved["optimizer"], own)}
        super().init_from_state(state)

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.loss.load_state_dict(state["loss"])
        self.noise.load_state_dict(state["noise"])
        self.actor_optimizer.load_state_dict(state["actor_optimizer"])
        self.critic_optimizer.load_state_dict(state["critic_optimizer"])
        if self._average_actor is not None:
            # a run that did not average (init_from) starts the average at its actor
            self._average_actor.load_state_dict(state.get("average_actor",
                                                          self._actor.state_dict()))
        if self._behaviour is not None and "behaviour_critic" in state:
            # a run without one (init_from) leaves this run's new behaviour critic as it is
            self._behaviour.load_state_dict(state["behaviour_critic"])


class BehaviourCritic:
    """Q_b(s_i, a_i) with one head per behaviour of `dyn.BEHAVIOURS`, each the return of its part
    of the reward (`dyn.behaviour_rewards`) under the actor, learnt by TD(0) against a soft-updated
    target copy. Each BCDDPG sub-actor's proposal a_k climbs its own head, Q_b[k](s_i, a_k): the
    target sub-actor proposes the action best for reaching the target, and so on, while the
    coupler still maximizes the full Q."""

    def __init__(self, critic, hparams: TrainingHyperparameters):
        self.critic = critic
        self.target = copy.deepcopy(critic).requires_grad_(False)
        self.optimizer = torch.optim.Adam(critic.parameters(), lr=hparams.critic_lr)
        self.gamma, self.tau = hparams.gamma, hparams.tau
        self._state_keys = [key for key in critic.in_keys if key != ACTION]

    def losses(self, sample: TensorDictBase, next_action: torch.Tensor,
               actor_out: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """The TD(0) loss of the three heads, and the proposals' loss -mean_k Q_b[k](s, a_k)
        with the critic's weights held (its gradient reaches the sub-actors only)."""
        with torch.no_grad():
            nxt = sample.get("next").select(*self._state_keys).set(ACTION, next_action)
            q_next = self.target(nxt).get(STATE_ACTION_VALUE)
            alive = (~sample.get(("next", "agents", "terminated"))).to(q_next.dtype)
            target = sample.get(("next", *BEHAVIOUR_REWARD)) + self.gamma * alive * q_next
        pred = self.critic(sample.select(*self._state_keys, ACTION)).get(STATE_ACTION_VALUE)
        value_loss = F.mse_loss(pred, target)
        state = sample.select(*self._state_keys)
        proposed = torch.stack([state.clone(False).set(ACTION, actor_out.get(key))
                                for key in PROPOSALS])
        with TensorDict.from_module(self.critic).detach().to_module(self.critic):
            q = self.critic(proposed).get(STATE_ACTION_VALUE)  # [behaviour k, sample, head]
        own_head = torch.diagonal(q, dim1=0, dim2=-1)  # [sample, k]: Q_b[k](s, a_k)
        return value_loss, -own_head.mean()

    @torch.no_grad()
    def update_target(self) -> None:
        for target, online in zip(self.target.parameters(), self.critic.parameters()):
            target.lerp_(online, self.tau)

    def state_dict(self) -> dict[str, Any]:
        return {"critic": self.critic.state_dict(), "target": self.target.state_dict(),
                "optimizer": self.optimizer.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.critic.load_state_dict(state["critic"])
        self.target.load_state_dict(state["target"])
        self.optimizer.load_state_dict(state["optimizer"])
