"""The multilayer perceptron every network here is made of: the field's tiny MLPs and the PPO
agent's actor and critic."""

from __future__ import annotations

import math
from typing import Optional

from torch import nn


def mlp(in_dim: int, hidden: int, n_hidden: int, out_dim: int, out_gain: Optional[float] = None) -> nn.Sequential:
    """``n_hidden`` layers of ``hidden`` units with ReLU, then a linear head: Linear, ReLU, ..., Linear.

    With ``out_gain`` every layer gets CleanRL's initialisation: orthogonal weights (gain sqrt(2) on
    the hidden layers, ``out_gain`` on the head) and zero biases, so that a small head gain starts a
    policy near its bias. Without it, PyTorch's default initialisation (what the field uses).
    """

    def linear(d_in: int, d_out: int, gain: float) -> nn.Linear:
        lin = nn.Linear(d_in, d_out)
        if out_gain is not None:
            nn.init.orthogonal_(lin.weight, gain)
            nn.init.zeros_(lin.bias)
        return lin

    layers: list[nn.Module] = []
    d = in_dim
    for _ in range(n_hidden):
        layers += [linear(d, hidden, math.sqrt(2)), nn.ReLU(inplace=True)]
        d = hidden
    layers.append(linear(d, out_dim, out_gain if out_gain is not None else 1.0))
    return nn.Sequential(*layers)
