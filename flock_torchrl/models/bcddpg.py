"""BCDDPG's behaviour-coupling actor (paper IV-D, Fig. 4), the DDPG actor and the critic.

Parameters are shared by the N UAVs; each UAV acts on its own observation only. All modules read
and write `("agents", ...)` keys with batch `[..., N]`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torchrl.modules import LSTMModule
from torchrl.modules.tensordict_module.rnn import set_recurrent_mode

from flock_torchrl.dynamics import OBSTACLE_FLAG, OBSTACLE_SLOT_SIZE
from flock_torchrl.models.egocentric import EgocentricObservation
from flock_torchrl.models.mlp import ConcatMLP, SlotPoolMLP, make_mlp
from flock_torchrl.models.scaling import observation_scales
from flock_torchrl.task import TaskConfig

ACTION = ("agents", "action")
ACTION_PREACTIVATION = ("agents", "action_preactivation")
STATE_ACTION_VALUE = ("agents", "state_action_value")
OBSTACLE_ENCODERS = ("flat", "per_obstacle")


@dataclass
class NetworkConfig:
    """Sizes and activation of the actor and critic networks."""

    activation: str = "relu"  # hidden-layer activation (paper: sigmoid)
    critic_activation: str | None = None  # the critics' and values' hidden layers; None: activation
    sub_actor_widths: list[int] = field(default_factory=lambda: [64, 64])  # BCDDPG sub-actors
    lstm_hidden: int = 64  # BCDDPG neighbour LSTM size
    coupler_widths: list[int] = field(default_factory=lambda: [128, 128])  # BCDDPG coupler
    sub_actor_squash: bool = True  # tanh on each BCDDPG sub-actor's proposal; false: linear
    obstacle_encoder: str = "flat"  # BCDDPG obstacle sub-actor: flat MLP | per_obstacle (shared, pooled)
    actor_widths: list[int] = field(default_factory=lambda: [256, 256])  # plain DDPG actor
    critic_widths: list[int] = field(default_factory=lambda: [256, 256])
    egocentric: bool = True  # feed vectors in each UAV's heading frame (models/egocentric.py)
    final_layer_init: float | None = 3e-3  # output layers drawn from U(-x, x); null: default

    @property
    def critic_hidden_activation(self) -> str:
        return self.activation if self.critic_activation is None else self.critic_activation


class WindowLSTM(TensorDictModuleBase):
    """torchrl's `LSTMModule` run in recurrent mode over a fixed window `[..., W, F]`.

    Every call starts from a zero hidden state, so the output (the LSTM output at the window's
    last step, `[..., H]`) depends on the W steps of the window and on nothing earlier.
    """

    def __init__(self, input_size: int, hidden_size: int, in_key, out_key,
                 input_scale: torch.Tensor | None = None):
        super().__init__()
        self.in_keys, self.out_keys = [in_key], [out_key]
        self.lstm = LSTMModule(input_size=input_size, hidden_size=hidden_size,
                               in_key="window", out_key="encoded")
        scale = torch.ones(input_size) if input_scale is None else input_scale.float()
        self.register_buffer("input_scale", scale)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        window = tensordict.get(self.in_keys[0]) * self.input_scale
        *lead, steps, features = window.shape
        flat = window.reshape(-1, steps, features)
        rows = flat.shape[0]
        sequence = TensorDict(
            {"window": flat,
             "is_init": torch.zeros(rows, steps, 1, dtype=torch.bool, device=flat.device)},
            batch_size=[rows, steps])
        with set_recurrent_mode(True):
            encoded = self.lstm(sequence).get("encoded")[:, -1]
        tensordict.set(self.out_keys[0], encoded.reshape(*lead, -1))
        return tensordict


def _scales(task: TaskConfig | None, sizes: dict[str, int]) -> dict[str, torch.Tensor | None]:
    if task is None:
        return {key: None for key in sizes}
    return observation_scales(task)


def _input_keys(net: NetworkConfig, blocks: list[str]) -> dict[str, tuple[str, str]]:
    """Where each network reads each block: the world-frame key or its egocentric twin."""
    return {b: ("agents", f"ego_{b}" if net.egocentric else b) for b in blocks}


def _frame_modules(net: NetworkConfig, blocks: list[str], sizes: dict[str, int]) -> list:
    return [EgocentricObservation(blocks, sizes)] if net.egocentric else []


def make_bcddpg_actor(sizes: dict[str, int], net: NetworkConfig, task: TaskConfig | None = None,
                      action_dim: int = 2, detach_proposals: bool = False) -> TensorDictSequential:
    """Sub-actors for target (s_f), neighbours (LSTM over the window of past s_c in
    `("agents", "neighbour_history")`) and obstacles (s_o), each proposing an action, and a
    coupler on [a_f, a_c, a_o, s] -> a in [-1, 1]. With `detach_proposals` the coupler reads the
    proposals detached: a loss on the action trains the coupler alone.

    `sizes` maps `obs_target`, `obs_neighbours`, `obs_obstacles`, `observation` to feature sizes;
    with `task`, inputs are brought to order one by `observation_scales(task)`.
    """
    scale = _scales(task, sizes)
    keys = _input_keys(net, ["obs_target", "neighbour_history", "obs_obstacles", "observation"])
    no_scale = torch.ones(3 * action_dim)
    coupler_scale = (None if scale["observation"] is None
                     else torch.cat((no_scale, scale["observation"])))
    a_f, a_c, a_o = (("agents", "a_target"), ("agents", "a_neighbours"), ("agents", "a_obstacles"))
    encoded = ("agents", "neighbour_encoding")
    modules = _frame_modules(net, list(keys), sizes) + [
        TensorDictModule(ConcatMLP(sizes["obs_target"], action_dim, net.sub_actor_widths,
                                   net.activation, squash=net.sub_actor_squash,
                                   input_scale=scale["obs_target"]),
                         in_keys=[keys["obs_target"]], out_keys=[a_f]),
        *_neighbour_sub_actor(sizes, net, keys["neighbour_history"], encoded, a_c, action_dim,
                              scale["obs_neighbours"]),
        TensorDictModule(_obstacle_sub_actor(sizes, net, action_dim, scale["obs_obstacles"]),
                         in_keys=[keys["obs_obstacles"]], out_keys=[a_o]),
        TensorDictModule(ConcatMLP(3 * action_dim + sizes["observation"], action_dim,
                                   net.coupler_widths, net.activation,
                                   input_scale=coupler_scale, final_init=net.final_layer_init,
                                   detached_inputs=3 if detach_proposals else 0),
                         in_keys=[a_f, a_c, a_o, keys["observation"]],
                         out_keys=[ACTION_PREACTIVATION]),
        _squash(),
    ]
    return TensorDictSequential(*modules)


def _neighbour_sub_actor(sizes, net, history_key, encoded, out_key, action_dim, scale) -> list:
    """LSTM over the neighbour window, then an MLP; a single UAV (no neighbour slots) gets 0."""
    if sizes["obs_neighbours"] == 0:
        return [TensorDictModule(_NoNeighbours(action_dim), in_keys=[("agents", "obs_target")],
                                 out_keys=[out_key])]
    return [WindowLSTM(sizes["obs_neighbours"], net.lstm_hidden, history_key, encoded,
                       input_scale=scale),
            TensorDictModule(make_mlp(net.lstm_hidden, action_dim, net.sub_actor_widths,
                                      net.activation, squash=net.sub_actor_squash),
                             in_keys=[encoded], out_keys=[out_key])]


def _obstacle_sub_actor(sizes, net, action_dim, scale) -> torch.nn.Module:
    """s_o -> a_o: one MLP on the whole block (the paper's), or one per obstacle, pooled."""
    if net.obstacle_encoder == "per_obstacle":
        return SlotPoolMLP(OBSTACLE_SLOT_SIZE, sizes["obs_obstacles"] // OBSTACLE_SLOT_SIZE,
                           action_dim, net.sub_actor_widths, net.activation, OBSTACLE_FLAG,
                           squash=net.sub_actor_squash, input_scale=scale)
    if net.obstacle_encoder != "flat":
        raise ValueError(f"obstacle_encoder={net.obstacle_encoder!r} is not one of "
                         f"{OBSTACLE_ENCODERS}")
    return ConcatMLP(sizes["obs_obstacles"], action_dim, net.sub_actor_widths, net.activation,
                     squash=net.sub_actor_squash, input_scale=scale)


class _NoNeighbours(torch.nn.Module):
    def __init__(self, action_dim: int):
        super().__init__()
        self.action_dim = action_dim

    def forward(self, reference: torch.Tensor) -> torch.Tensor:
        return reference.new_zeros((*reference.shape[:-1], self.action_dim))


def _squash() -> TensorDictModule:
    """tanh of the actor's pre-activation into the action in [-1, 1]."""
    return TensorDictModule(torch.nn.Tanh(), in_keys=[ACTION_PREACTIVATION], out_keys=[ACTION])


def make_mlp_actor(sizes: dict[str, int], net: NetworkConfig, task: TaskConfig | None = None,
                   action_dim: int = 2) -> TensorDictModule:
    """Plain DDPG: one MLP on the full observation s -> a in [-1, 1]."""
    scale = _scales(task, sizes)["observation"]
    keys = _input_keys(net, ["observation"])
    mlp = TensorDictModule(ConcatMLP(sizes["observation"], action_dim, net.actor_widths,
                                     net.activation, input_scale=scale,
                                     final_init=net.final_layer_init),
                           in_keys=[keys["observation"]], out_keys=[ACTION_PREACTIVATION])
    return TensorDictSequential(*_frame_modules(net, ["observation"], sizes), mlp, _squash())


def make_critic(sizes: dict[str, int], net: NetworkConfig, task: TaskConfig | None = None,
                action_dim: int = 2, outputs: int = 1) -> TensorDictModule:
    """Q(s_i, a_i): an MLP on the UAV's own observation and action (`outputs` values, one per
    part of the reward it estimates)."""
    scale = _scales(task, sizes)["observation"]
    if scale is not None:
        scale = torch.cat((scale, torch.ones(action_dim)))
    keys = _input_keys(net, ["observation"])
    q = TensorDictModule(ConcatMLP(sizes["observation"] + action_dim, outputs, net.critic_widths,
                                   net.critic_hidden_activation, input_scale=scale,
                                   final_init=net.final_layer_init),
                         in_keys=[keys["observation"], ACTION], out_keys=[STATE_ACTION_VALUE])
    return TensorDictSequential(*_frame_modules(net, ["observation"], sizes), q)


def make_value(sizes: dict[str, int], net: NetworkConfig,
               task: TaskConfig | None = None) -> TensorDictSequential:
    """V(s_i) for PPO: an MLP on the UAV's own observation (critic widths)."""
    keys = _input_keys(net, ["observation"])
    v = TensorDictModule(ConcatMLP(sizes["observation"], 1, net.critic_widths,
                                   net.critic_hidden_activation,
                                   input_scale=_scales(task, sizes)["observation"]),
                         in_keys=[keys["observation"]], out_keys=[("agents", "state_value")])
    return TensorDictSequential(*_frame_modules(net, ["observation"], sizes), v)
