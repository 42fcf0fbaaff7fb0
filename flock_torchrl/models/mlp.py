"""MLP building blocks shared by the actors and critics."""

from __future__ import annotations

from contextlib import contextmanager
from typing import Sequence

import torch
from torch import nn
from torchrl.modules import MLP

ACTIVATIONS: dict[str, type[nn.Module]] = {
    "relu": nn.ReLU, "tanh": nn.Tanh, "sigmoid": nn.Sigmoid, "elu": nn.ELU,
    "leaky_relu": nn.LeakyReLU, "silu": nn.SiLU,
}


def activation_class(name: str) -> type[nn.Module]:
    if name not in ACTIVATIONS:
        raise ValueError(f"activation={name!r} is not one of {sorted(ACTIVATIONS)}")
    return ACTIVATIONS[name]


class ProposalTanh(nn.Tanh):
    """tanh that keeps its last input while `recording` (`recorded_proposals` reads it): the
    squash of BCDDPG's sub-actor proposals, whose pre-tanh values `algo.proposal_penalty`
    keeps off the flat tails."""

    recording = False

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.recording:
            self.recorded = x
        return super().forward(x)


@contextmanager
def recorded_proposals(module: nn.Module):
    """Inside, each forward pass of `module` keeps the input of each of its `ProposalTanh`s;
    yields a function that returns those of the last pass."""
    squashes = [m for m in module.modules() if isinstance(m, ProposalTanh)]
    for squash in squashes:
        squash.recording = True
    try:
        yield lambda: [s.recorded for s in squashes if "recorded" in s.__dict__]
    finally:
        for squash in squashes:
            squash.recording = False
            squash.__dict__.pop("recorded", None)


def make_mlp(in_features: int, out_features: int, widths: Sequence[int], activation: str,
             squash: bool = False, final_init: float | None = None) -> nn.Module:
    """torchrl's MLP with hidden `widths`; `squash` adds a tanh on the output (actions in [-1, 1]).

    `final_init` draws the output layer from U(-final_init, final_init) (DDPG's 3e-3), so a new
    actor starts near the action centre, far from tanh's flat tails.
    """
    mlp = MLP(in_features=in_features, out_features=out_features, num_cells=list(widths),
              activation_class=activation_class(activation))
    if final_init is not None:
        last = [m for m in mlp.modules() if isinstance(m, nn.Linear)][-1]
        nn.init.uniform_(last.weight, -final_init, final_init)
        nn.init.uniform_(last.bias, -final_init, final_init)
    return nn.Sequential(mlp, ProposalTanh()) if squash else mlp


def _input_scale(input_scale: torch.Tensor | None, in_features: int) -> torch.Tensor:
    """`input_scale` as a float `[in_features]` multiplier (ones when None)."""
    scale = torch.ones(in_features) if input_scale is None else input_scale.float()
    if scale.shape != (in_features,):
        raise ValueError(f"input_scale has shape {tuple(scale.shape)}, expected ({in_features},)")
    return scale


class ConcatMLP(nn.Module):
    """An MLP on the concatenation of its inputs along the feature dimension.

    `input_scale` (optional, `[in_features]`) multiplies the concatenated input first. The first
    `detached_inputs` inputs are read detached: no gradient flows back through them.
    """

    def __init__(self, in_features: int, out_features: int, widths: Sequence[int],
                 activation: str, squash: bool = False, input_scale: torch.Tensor | None = None,
                 final_init: float | None = None, detached_inputs: int = 0):
        super().__init__()
        self.mlp = make_mlp(in_features, out_features, widths, activation, squash, final_init)
        self.register_buffer("input_scale", _input_scale(input_scale, in_features))
        self.detached_inputs = detached_inputs

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        if self.detached_inputs:
            inputs = [x.detach() if i < self.detached_inputs else x for i, x in enumerate(inputs)]
        return self.mlp(torch.cat(inputs, dim=-1) * self.input_scale)


class SlotPoolMLP(nn.Module):
    """One MLP shared by every slot of a block `[..., S * slot_size]`, its codes max-pooled over
    the slots whose presence flag (feature `flag_index` of the slot) is set, then a head MLP.

    The code of an obstacle does not depend on the slot it fills, so what is learnt from the
    nearest obstacle serves the second and third; no slot present gives a zero code.
    `widths[0]` is the code size (the encoder: slot -> widths[0] -> widths[0]); the head has
    hidden `widths[1:]`.
    """

    def __init__(self, slot_size: int, n_slots: int, out_features: int, widths: Sequence[int],
                 activation: str, flag_index: int, squash: bool = False,
                 input_scale: torch.Tensor | None = None):
        super().__init__()
        if not widths:
            raise ValueError("SlotPoolMLP needs at least one width (the code size)")
        if not 0 <= flag_index < slot_size:
            raise ValueError(f"flag_index={flag_index} is outside a slot of {slot_size} features")
        code = widths[0]
        self.slot_size, self.n_slots, self.flag_index = slot_size, n_slots, flag_index
        self.encoder = MLP(in_features=slot_size, out_features=code, num_cells=[code],
                           activation_class=activation_class(activation),
                           activate_last_layer=True)
        self.head = make_mlp(code, out_features, widths[1:], activation, squash)
        self.register_buffer("input_scale", _input_scale(input_scale, slot_size * n_slots))

    def forward(self, block: torch.Tensor) -> torch.Tensor:
        slots = (block * self.input_scale).unflatten(-1, (self.n_slots, self.slot_size))
        present = slots[..., self.flag_index:self.flag_index + 1] > 0.5
        codes = self.encoder(slots).masked_fill(~present, float("-inf"))
        pooled = torch.where(present.any(-2), codes.amax(-2), torch.zeros_like(codes[..., 0, :]))
        return self.head(pooled)
