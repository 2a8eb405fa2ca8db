"""A small transformer denoiser over time steps (an alternative to the temporal U-Net).

Each step of the trajectory is one token::

    tokens = Linear(D -> width)(x_k) + position embedding + e_k      (B, L, width)
    [e_k token, tokens] -> pre-norm TransformerEncoder (depth layers)  -> drop the e_k token
    LayerNorm -> Linear(width -> D)                                     (B, L, D)

``e_k`` is an MLP over the sinusoidal embedding of the diffusion step; it is both added to every
token and given as an extra token that every step can attend to.

Speed. The encoder layers are ``nn.TransformerEncoderLayer`` modules (so checkpoints hold their
usual parameter names), but without dropout the forward pass runs them through :func:`_layer`,
which pads the attention's keys and values to a multiple of 16 and masks the padding out: PyTorch's
CPU softmax is ~10x slower over 13 keys than over 16, and that made up a quarter of a 16-candidate
forward pass (``python benchmarks/bench_model.py``). Only the keys are padded: the linear layers,
norms and queries run on the L+1 real tokens (padding the whole sequence spent 3/16 of every GEMM
on padding; 0.92x the time at B = 16 and 128 in eager mode, the same output bit for bit). The
output is the same as the modules' own forward to float precision (tests/test_unet.py).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from dmpc.diffusion.denoiser import Denoiser, SinusoidalEmbedding
from dmpc.errors import DmpcError


class TrajectoryTransformer(Denoiser):
    """x0-predicting transformer encoder over (B, length, dim) normalized trajectories (length L = H + 1)."""

    def __init__(self, length: int, dim: int, width: int = 128, depth: int = 4, heads: int = 4,
                 ff_mult: int = 2, dropout: float = 0.0) -> None:
        super().__init__(length, dim)
        if width < 2 or width % 2 or depth < 1 or heads < 1 or width % heads or ff_mult < 1:
            raise DmpcError(f"transformer: need an even width divisible by heads and depth, ff_mult >= 1; got "
                            f"width={width}, heads={heads}, depth={depth}, ff_mult={ff_mult}")
        if not 0.0 <= dropout < 1.0:
            raise DmpcError(f"transformer: dropout must be in [0, 1), got {dropout}")
        self.step_embed = nn.Sequential(SinusoidalEmbedding(width), nn.Linear(width, 2 * width), nn.Mish(),
                                        nn.Linear(2 * width, width))
        self.inp = nn.Linear(dim, width)
        # drawn on the CPU even under build_model's meta-device probe: a scalar multiply of a meta tensor runs
        # torch's Python decomposition, whose first use imports torch._dynamo (1-2 s of every CLI start)
        self.pos = nn.Parameter(torch.randn(1, length, width, device="cpu") * 0.02)
        layer = nn.TransformerEncoderLayer(width, heads, ff_mult * width, dropout, activation="gelu",
                                           batch_first=True, norm_first=True)
        self.encoder = nn.TransformerEncoder(layer, depth, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(width)
        self.out = nn.Linear(width, dim)

    def forward(self, x_k: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        """(B, L, D) normalized noisy trajectory, (B,) steps -> (B, L, D) normalized x0 prediction."""
        self.check_input(x_k, k)
        e = self.step_embed(k)[:, None, :]  # (B, 1, W)
        h = torch.cat([e, self.inp(x_k) + self.pos + e], dim=1)  # (B, L+1, W)
        if self.training and self.encoder.layers[0].dropout.p > 0:
            h = self.encoder(h)
        else:
            n = h.shape[1]
            padded = -(-n // PAD_TOKENS) * PAD_TOKENS
            mask = h.new_zeros(1, 1, padded)  # additive attention bias over the keys: -inf on padding
            mask[..., n:] = float("-inf")
            for layer in self.encoder.layers:
                h = _layer(layer, h, mask)
        return self.out(self.norm(h[:, 1:]))


PAD_TOKENS = 16


def _layer(layer: nn.TransformerEncoderLayer, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """One pre-norm encoder layer without dropout, from the module's own parameters; (B, T, W) -> (B, T, W).

    ``mask`` (1, 1, P) with P >= T is added to the attention logits of every query: 0 for the T real
    keys, -inf for the P - T zero keys (and values) appended so that the softmax runs over P.
    """
    B, T, W = x.shape
    P = mask.shape[-1]
    attn = layer.self_attn
    heads = attn.num_heads
    y = F.layer_norm(x, (W,), layer.norm1.weight, layer.norm1.bias, layer.norm1.eps)
    qkv = F.linear(y, attn.in_proj_weight, attn.in_proj_bias).view(B, T, 3, heads, W // heads)
    qkv = qkv.permute(2, 0, 3, 1, 4).reshape(3, B * heads, T, W // heads)  # q, k, v, each (B*heads, T, W/heads)
    kv = F.pad(qkv[1:], (0, 0, 0, P - T))  # k, v with P - T zero keys appended: (2, B*heads, P, W/heads)
    logits = torch.baddbmm(mask, qkv[0], kv[0].transpose(1, 2), alpha=1.0 / math.sqrt(W // heads))
    o = torch.bmm(torch.softmax(logits, dim=-1), kv[1]).view(B, heads, T, -1).transpose(1, 2).reshape(B, T, W)
    x = x + F.linear(o, attn.out_proj.weight, attn.out_proj.bias)
    y = F.layer_norm(x, (W,), layer.norm2.weight, layer.norm2.bias, layer.norm2.eps)
    return x + layer.linear2(F.gelu(layer.linear1(y)))
