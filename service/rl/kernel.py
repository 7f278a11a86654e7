"""The actor-critic MLP forward pass, batched over networks: one kernel for the cohort, the scorers and
the cohort engine's buffer phase.

A layer is ``(weight, bias)`` in torch's ``nn.Linear`` layout: ``weight (out, in)`` and ``bias (out,)``
for one network, or ``weight (R, out, in)`` and ``bias (R, out)`` for R networks stacked on axis 0 (the
PPO cohort's runs, the scorers' candidates). Inputs are ``(B, in)`` for one network or shared by all R
(one ``(B, in) x (in, R * out)`` product instead of R small ones), or ``(R, B, in)``, one batch per
network. Each shape takes one fixed sequence of torch operations (``F.linear``, the shared product,
``baddbmm``), so a caller gets the same bits every time, with or without autograd.

The behaviour copy that answers control steps (:mod:`service.rl.behaviour`) keeps its own paths: SB3's
own operations, bit-identical to ``policy.forward`` (lockstep), and a numpy copy for the service.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

import torch
from torch.nn import functional as F

Layer = tuple[torch.Tensor, torch.Tensor]


def linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """One layer for one network or R stacked ones (see the module docstring for the shapes)."""
    if weight.dim() == 2:
        return F.linear(x, weight, bias)
    if x.dim() == 2:
        networks, n_out, n_in = weight.shape
        flat = weight.permute(2, 0, 1).reshape(n_in, networks * n_out)
        return (x @ flat).reshape(-1, networks, n_out).transpose(0, 1) + bias.unsqueeze(1)
    return torch.baddbmm(bias.unsqueeze(1), x, weight.transpose(1, 2))


def forward(
    layers: Sequence[Layer],
    x: torch.Tensor,
    activation: Callable[[torch.Tensor], torch.Tensor] = torch.tanh,
    activate_last: bool = False,
) -> torch.Tensor:
    """``x`` through the layers, ``activation`` between them (and after the last with ``activate_last``)."""
    last = len(layers) - 1
    for k, (weight, bias) in enumerate(layers):
        x = linear(x, weight, bias)
        if k < last or activate_last:
            x = activation(x)
    return x


def layers_of(state: Mapping[str, torch.Tensor], names: Sequence[str]) -> list[Layer]:
    """The ``(weight, bias)`` of each named layer of an SB3 policy state dict (or of stacked ones)."""
    return [(state[f"{name}.weight"], state[f"{name}.bias"]) for name in names]
