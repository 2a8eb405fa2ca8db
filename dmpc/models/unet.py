"""A temporal U-Net denoiser (Janner et al.'s Diffuser architecture, conditioned by FiLM).

The network convolves over time only: a trajectory (B, L, D) is read as D channels of length L
(L = H + 1, the current step plus the planned ones). Structure::

    x (B, L, D) -> (B, D, L) -> pad L up to a multiple of 2**(levels - 1)
    down:  per level  ResBlock(c_in -> c), ResBlock(c -> c), keep a skip, Downsample (all but the last level)
    mid:   ResBlock(c_max), ResBlock(c_max)
    up:    per level  Upsample, concatenate the skip, ResBlock(c_deep + c -> c), ResBlock(c)
    out:   Conv-GroupNorm-Mish, 1x1 conv to D -> crop to L -> (B, L, D)

Each residual block is ``conv -> GroupNorm -> FiLM(e_k) -> Mish -> conv -> GroupNorm -> Mish``
plus a (1x1-projected) skip; ``e_k`` is an MLP over the sinusoidal embedding of the diffusion
step k, and FiLM maps it to a per-channel scale and shift: ``gamma * h + beta``. One Linear
produces the (gamma, beta) of every block at once (its gamma biases start at 1).

Short trajectories: with the default three levels (two down-samplings, factor 4) a 12-step window is
already a multiple; other lengths are padded at the end (replicate by default) and the output
is cropped back, so any L >= 1 works.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from dmpc.diffusion.denoiser import Denoiser, SinusoidalEmbedding
from dmpc.errors import DmpcError

PAD_MODES = ("replicate", "zeros", "reflect")


class ConvBlock(nn.Module):
    """Conv1d -> GroupNorm -> Mish, length preserving (odd kernel)."""

    def __init__(self, c_in: int, c_out: int, kernel_size: int, groups: int) -> None:
        super().__init__()
        self.conv = nn.Conv1d(c_in, c_out, kernel_size, padding=kernel_size // 2)
        self.norm = nn.GroupNorm(groups, c_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.mish(self.norm(self.conv(x)))


class ResidualTemporalBlock(nn.Module):
    """(B, c_in, L) -> (B, c_out, L): two conv blocks, FiLM after the first norm, residual skip.

    The FiLM parameters ``gamma, beta`` (B, c_out, 1) come from the network's shared step projection
    (one Linear for all blocks, computed once per forward): ``h <- gamma * GroupNorm(conv(x)) + beta``.
    """

    def __init__(self, c_in: int, c_out: int, kernel_size: int, groups: int) -> None:
        super().__init__()
        self.c_out = c_out
        self.conv1 = nn.Conv1d(c_in, c_out, kernel_size, padding=kernel_size // 2)
        self.norm1 = nn.GroupNorm(groups, c_out)
        self.block2 = ConvBlock(c_out, c_out, kernel_size, groups)
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, gamma: torch.Tensor, beta: torch.Tensor) -> torch.Tensor:
        h = torch.addcmul(beta, self.norm1(self.conv1(x)), gamma)
        return self.block2(F.mish(h)) + self.skip(x)


class TemporalUNet(Denoiser):
    """x0-predicting temporal U-Net over (B, length, dim) trajectories in normalized space.

    Args:
        length: trajectory length L the model sees (the planner's H plus the current step).
        dim: D, the per-step vector width.
        channels: width of the first level; level i has ``channels * channel_mults[i]``.
        channel_mults: one multiplier per level; ``len - 1`` down-samplings by 2.
        kernel_size: odd temporal kernel of every conv.
        emb_dim: width of the diffusion-step embedding (even).
        groups: GroupNorm groups; must divide every level's width.
        pad_mode: how the time axis is padded to a multiple of the down-sampling factor.
    """

    def __init__(
        self,
        length: int,
        dim: int,
        channels: int = 32,
        channel_mults: Sequence[int] = (1, 2, 4),
        kernel_size: int = 5,
        emb_dim: int = 32,
        groups: int = 8,
        pad_mode: str = "replicate",
    ) -> None:
        super().__init__(length, dim)
        mults = tuple(int(m) for m in channel_mults)
        if channels < 1 or not mults or any(m < 1 for m in mults):
            raise DmpcError(f"unet: channels and channel_mults must be positive, got {channels} and {list(mults)}")
        if kernel_size < 1 or kernel_size % 2 == 0:
            raise DmpcError(f"unet: kernel_size must be odd and positive, got {kernel_size}")
        if emb_dim < 2 or emb_dim % 2:
            raise DmpcError(f"unet: emb_dim must be even and >= 2, got {emb_dim}")
        widths = [channels * m for m in mults]
        if groups < 1 or any(w % groups for w in widths):
            raise DmpcError(f"unet: groups={groups} must divide every level width {widths}")
        if pad_mode not in PAD_MODES:
            raise DmpcError(f"unet: pad_mode must be one of {', '.join(PAD_MODES)}, got {pad_mode!r}")
        self.pad_mode = pad_mode
        self.factor = 2 ** (len(widths) - 1)

        self.step_embed = nn.Sequential(
            SinusoidalEmbedding(emb_dim), nn.Linear(emb_dim, 4 * emb_dim), nn.Mish(), nn.Linear(4 * emb_dim, emb_dim)
        )

        blocks: list[ResidualTemporalBlock] = []

        def res(c_in: int, c_out: int) -> ResidualTemporalBlock:
            blocks.append(ResidualTemporalBlock(c_in, c_out, kernel_size, groups))
            return blocks[-1]

        ins = [dim, *widths[:-1]]
        self.downs = nn.ModuleList()
        for i, (c_in, c_out) in enumerate(zip(ins, widths, strict=True)):
            last = i == len(widths) - 1
            self.downs.append(nn.ModuleList([
                res(c_in, c_out),
                res(c_out, c_out),
                nn.Conv1d(c_out, c_out, 3, stride=2, padding=1) if not last else nn.Identity(),
            ]))
        c_mid = widths[-1]
        self.mid1 = res(c_mid, c_mid)
        self.mid2 = res(c_mid, c_mid)
        # Up level i (deepest but one first): upsample widths[i+1], concatenate the level-i skip, two blocks.
        self.ups = nn.ModuleList()
        for i in reversed(range(len(widths) - 1)):
            c_deep, c_out = widths[i + 1], widths[i]
            self.ups.append(nn.ModuleList([
                nn.ConvTranspose1d(c_deep, c_deep, 4, stride=2, padding=1),
                res(c_deep + c_out, c_out),
                res(c_out, c_out),
            ]))
        self.final = nn.Sequential(ConvBlock(widths[0], widths[0], kernel_size, groups), nn.Conv1d(widths[0], dim, 1))
        # FiLM of every block from one projection of mish(e_k): [gamma_1, beta_1, gamma_2, beta_2, ...];
        # the gamma biases start at 1 so that an untrained FiLM is close to the identity.
        self._film_sizes = [n for b in blocks for n in (b.c_out, b.c_out)]
        self.film = nn.Linear(emb_dim, sum(self._film_sizes))
        with torch.no_grad():
            start = 0
            for n in self._film_sizes[::2]:
                self.film.bias[start:start + n] += 1.0
                start += 2 * n

    def _pad(self, x: torch.Tensor) -> torch.Tensor:
        extra = (-x.shape[-1]) % self.factor
        if extra == 0:
            return x
        if self.pad_mode == "zeros":
            return F.pad(x, (0, extra))
        if self.pad_mode == "reflect" and x.shape[-1] <= extra:  # reflect needs a longer input
            return F.pad(x, (0, extra), mode="replicate")
        return F.pad(x, (0, extra), mode=self.pad_mode)

    def forward(self, x_k: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        """(B, L, D) normalized noisy trajectory, (B,) steps -> (B, L, D) normalized x0 prediction."""
        self.check_input(x_k, k)
        film = iter(self.film(F.mish(self.step_embed(k))).unsqueeze(-1).split(self._film_sizes, dim=1))
        h = self._pad(x_k.transpose(1, 2))  # (B, D, L_pad)
        skips: list[torch.Tensor] = []
        for block1, block2, down in self.downs:
            h = block1(h, next(film), next(film))
            h = block2(h, next(film), next(film))
            skips.append(h)
            h = down(h)
        skips.pop()  # the deepest level has no down-sampling, so no skip either
        h = self.mid1(h, next(film), next(film))
        h = self.mid2(h, next(film), next(film))
        for up, block1, block2 in self.ups:
            h = torch.cat([up(h), skips.pop()], dim=1)
            h = block1(h, next(film), next(film))
            h = block2(h, next(film), next(film))
        out = self.final(h)  # (B, D, L_pad)
        return out[..., : self.length].transpose(1, 2).contiguous()
