"""A small transformer denoiser over time steps (an alternative to the temporal U-Net).

Each step of the trajectory is one token::

    tokens = Linear(D -> width)(x_k) + position embedding + e_k      (B, L, width)
    [e_k token, tokens] -> pre-norm TransformerEncoder (depth layers)  -> drop the e_k token
    LayerNorm -> Linear(width -> D)                                     (B, L, D)

``e_k`` is an MLP over the sinusoidal embedding of the diffusion step; it is both added to every
token and given as an extra token that every step can attend to.
"""

from __future__ import annotations

import torch
from torch import nn

from dmpc.diffusion.denoiser import Denoiser, SinusoidalEmbedding
from dmpc.errors import DmpcError


class TrajectoryTransformer(Denoiser):
    """x0-predicting transformer encoder over (B, horizon, dim) normalized trajectories."""

    def __init__(self, horizon: int, dim: int, width: int = 128, depth: int = 4, heads: int = 4,
                 ff_mult: int = 2, dropout: float = 0.0) -> None:
        super().__init__(horizon, dim)
        if width < 2 or width % 2 or depth < 1 or heads < 1 or width % heads or ff_mult < 1:
            raise DmpcError(f"transformer: need an even width divisible by heads and depth, ff_mult >= 1; got "
                            f"width={width}, heads={heads}, depth={depth}, ff_mult={ff_mult}")
        if not 0.0 <= dropout < 1.0:
            raise DmpcError(f"transformer: dropout must be in [0, 1), got {dropout}")
        self.step_embed = nn.Sequential(SinusoidalEmbedding(width), nn.Linear(width, 2 * width), nn.Mish(),
                                        nn.Linear(2 * width, width))
        self.inp = nn.Linear(dim, width)
        self.pos = nn.Parameter(torch.randn(1, horizon, width) * 0.02)
        layer = nn.TransformerEncoderLayer(width, heads, ff_mult * width, dropout, activation="gelu",
                                           batch_first=True, norm_first=True)
        self.encoder = nn.TransformerEncoder(layer, depth, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(width)
        self.out = nn.Linear(width, dim)

    def forward(self, x_k: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        """(B, L, D) normalized noisy trajectory, (B,) steps -> (B, L, D) normalized x0 prediction."""
        self.check_input(x_k, k)
        e = self.step_embed(k)[:, None, :]  # (B, 1, W)
        h = self.inp(x_k) + self.pos + e
        h = self.encoder(torch.cat([e, h], dim=1))[:, 1:]
        return self.out(self.norm(h))
