"""A plain MLP on map-scaled inputs, for the baselines' networks that SAC's do not cover.

SAC's :class:`early.sac.Actor` (a squashed Gaussian) serves BC and GAIL's generator as is;
DDPG's deterministic actor and single critic and GAIL's discriminator are this::

    critic = ScaledMLP(in_scale=np.r_[1 / obs_high, np.ones(2)], out_dim=1, hidden=256)
    q = critic(obs, action).squeeze(-1)      # inputs are concatenated, then scaled
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn


class ScaledMLP(nn.Module):
    """``Linear -> ReLU`` x ``layers`` then ``Linear``, on inputs multiplied by ``in_scale``.

    Scaling positions by the map size keeps inputs in [0, 1], as SAC's networks do.
    """

    def __init__(
        self,
        in_scale: np.ndarray,
        out_dim: int,
        hidden: int = 256,
        layers: int = 2,
        layer_norm: bool = False,
    ):
        super().__init__()
        self.register_buffer("in_scale", torch.as_tensor(in_scale, dtype=torch.float32))
        blocks: list[nn.Module] = []
        width = len(in_scale)
        for _ in range(layers):
            blocks.append(nn.Linear(width, hidden))
            if layer_norm:
                blocks.append(nn.LayerNorm(hidden, elementwise_affine=False))
            blocks.append(nn.ReLU())
            width = hidden
        blocks.append(nn.Linear(width, out_dim))
        self.net = nn.Sequential(*blocks)

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat(inputs, dim=-1) * self.in_scale)
