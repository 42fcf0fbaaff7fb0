"""Centralized critics with parameters shared by the UAVs (each UAV's own inputs first, the
others' after, in index order): MADDPG's Q_i(s_i, a_i, {s_j, a_j}_{j != i}) and MAPPO's
V_i(s_i, {s_j}_{j != i})."""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn

from flock_torchrl.models.bcddpg import (ACTION, STATE_ACTION_VALUE, NetworkConfig,
                                         _frame_modules, _input_keys, _scales)
from flock_torchrl.models.mlp import make_mlp

STATUS = ("agents", "status")


class CentralQ(nn.Module):
    """Per-UAV Q from its own (observation, action) and every other UAV's (observation,
    action, flying flag); UAVs no longer flying enter as zeros with flag 0."""

    def __init__(self, n_agents: int, obs_size: int, action_dim: int, widths, activation: str,
                 own_scale: torch.Tensor, other_scale: torch.Tensor,
                 final_init: float | None = None):
        super().__init__()
        if n_agents < 1:
            raise ValueError(f"n_agents={n_agents} must be >= 1")
        others = torch.tensor([[j for j in range(n_agents) if j != i] for i in range(n_agents)],
                              dtype=torch.long).reshape(n_agents, n_agents - 1)
        self.register_buffer("others", others)
        self.register_buffer("own_scale", own_scale.float())
        self.register_buffer("other_scale", other_scale.float())
        other_size = obs_size + action_dim + 1
        self.mlp = make_mlp(obs_size + action_dim + (n_agents - 1) * other_size, 1, widths,
                            activation, final_init=final_init)

    def forward(self, own_obs: torch.Tensor, world_obs: torch.Tensor, action: torch.Tensor,
                status: torch.Tensor) -> torch.Tensor:
        flying = (status == 0).unsqueeze(-1).to(action.dtype)
        per_uav = torch.cat((world_obs * self.other_scale, action, flying), dim=-1) * flying
        others = per_uav[..., self.others, :].flatten(-2)  # [..., N, (N - 1) * other_size]
        return self.mlp(torch.cat((own_obs * self.own_scale, action, others), dim=-1))


def make_central_critic(sizes: dict[str, int], net: NetworkConfig, n_agents: int,
                        task=None, action_dim: int = 2) -> TensorDictSequential:
    """The centralized critic over `("agents", ...)` keys with batch `[..., N]`."""
    scale = _scales(task, sizes)["observation"]
    if scale is None:
        scale = torch.ones(sizes["observation"])
    keys = _input_keys(net, ["observation"])
    q = TensorDictModule(
        CentralQ(n_agents, sizes["observation"], action_dim, net.critic_widths,
                 net.critic_hidden_activation,
                 own_scale=scale, other_scale=scale, final_init=net.final_layer_init),
        in_keys=[keys["observation"], ("agents", "observation"), ACTION, STATUS],
        out_keys=[STATE_ACTION_VALUE])
    return TensorDictSequential(*_frame_modules(net, ["observation"], sizes), q)


class CentralValue(CentralQ):
    """`CentralQ` without actions: V_i from its own observation and the others' (observation,
    flying flag)."""

    def __init__(self, n_agents: int, obs_size: int, widths, activation: str,
                 own_scale: torch.Tensor, other_scale: torch.Tensor):
        super().__init__(n_agents, obs_size, 0, widths, activation, own_scale, other_scale)

    def forward(self, own_obs: torch.Tensor, world_obs: torch.Tensor,
                status: torch.Tensor) -> torch.Tensor:
        return super().forward(own_obs, world_obs, own_obs.new_zeros((*own_obs.shape[:-1], 0)),
                               status)


def make_central_value(sizes: dict[str, int], net: NetworkConfig, n_agents: int,
                       task=None) -> TensorDictSequential:
    """MAPPO's centralized value over `("agents", ...)` keys with batch `[..., N]`."""
    scale = _scales(task, sizes)["observation"]
    if scale is None:
        scale = torch.ones(sizes["observation"])
    keys = _input_keys(net, ["observation"])
    v = TensorDictModule(
        CentralValue(n_agents, sizes["observation"], net.critic_widths,
                     net.critic_hidden_activation,
                     own_scale=scale, other_scale=scale),
        in_keys=[keys["observation"], ("agents", "observation"), STATUS],
        out_keys=[("agents", "state_value")])
    return TensorDictSequential(*_frame_modules(net, ["observation"], sizes), v)


__all__ = ["CentralQ", "CentralValue", "make_central_critic", "make_central_value"]
