"""The original NeRF MLP (Mildenhall et al. 2020): positional encoding, 8x256 with a skip at layer 5."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch
from torch import nn

from ppo_nerf.encodings.frequency import frequency_encode
from ppo_nerf.space import SceneSpace


@dataclass
class NeRFFieldConfig:
    """The original NeRF's MLP (Mildenhall et al. 2020): positional encoding, depth, width, skip."""

    pos_freqs: int = 10
    """Positional-encoding frequencies L of the position (the paper's L=10)."""
    dir_freqs: int = 4
    """Positional-encoding frequencies of the viewing direction (L=4)."""
    width: int = 256
    """Hidden width of the trunk."""
    depth: int = 8
    """Hidden layers of the trunk."""
    skip_layer: int = 4
    """0-based index of the layer whose input is re-concatenated with the encoded position
    (the fifth layer, as in the paper)."""


class NeRFField(nn.Module):
    """The original NeRF's field: positional encoding of the point, an 8x256 ReLU trunk with a skip
    connection, a density head, and a colour head that also reads the encoded view direction."""

    def __init__(self, cfg: NeRFFieldConfig, space: SceneSpace):
        super().__init__()
        self.cfg = cfg
        self.space = space  # the model's (models.Model); bounded: an unbounded scene trains it in its box
        pos_dim = 3 * (1 + 2 * cfg.pos_freqs)
        dir_dim = 3 * (1 + 2 * cfg.dir_freqs)
        layers = []
        d = pos_dim
        for i in range(cfg.depth):
            if i == cfg.skip_layer:
                d += pos_dim
            layers.append(nn.Linear(d, cfg.width))
            d = cfg.width
        self.trunk = nn.ModuleList(layers)
        self.sigma_head = nn.Linear(cfg.width, 1)
        self.feature = nn.Linear(cfg.width, cfg.width)
        self.rgb_head = nn.Sequential(nn.Linear(cfg.width + dir_dim, cfg.width // 2), nn.ReLU(inplace=True),
                                      nn.Linear(cfg.width // 2, 3))

    def _trunk(self, x: torch.Tensor) -> torch.Tensor:
        # In units of the box, so the encoding's frequencies mean the same on any scene.
        enc = frequency_encode(self.space.normalize(x), self.cfg.pos_freqs)
        h = enc
        for i, layer in enumerate(self.trunk):
            if i == self.cfg.skip_layer:
                h = torch.cat([h, enc], -1)
            h = torch.relu(layer(h))
        return h

    def density(self, x: torch.Tensor) -> torch.Tensor:
        return self._density(self._trunk(x))

    def _density(self, h: torch.Tensor) -> torch.Tensor:
        # Softplus instead of the paper's ReLU (as mip-NeRF does): a ReLU density head can die in the
        # first steps (measured: stuck at the background on lego within a 300 s CPU budget).
        return torch.nn.functional.softplus(self.sigma_head(h)[:, 0] - 1.0)

    def forward(self, x: torch.Tensor, d: torch.Tensor, ray_indices: Optional[torch.Tensor] = None,
                camera_indices: Optional[torch.Tensor] = None) -> tuple[torch.Tensor, torch.Tensor]:
        """As NGPField.forward: with ray_indices, d is one direction per ray. ``camera_indices`` is
        accepted and unused: this field has no appearance embedding."""
        h = self._trunk(x)
        sigma = self._density(h)
        enc = frequency_encode(d, self.cfg.dir_freqs)
        if ray_indices is not None:
            enc = enc[ray_indices]
        rgb = torch.sigmoid(self.rgb_head(torch.cat([self.feature(h), enc], -1)))
        return sigma, rgb
