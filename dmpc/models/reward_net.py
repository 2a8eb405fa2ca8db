"""The neural reward network f_phi(tau_k, k) -> (B,): the reward of the clean trajectory read off a noisy one.

:class:`RewardNet` works in the trajectory normalizer's space and predicts a standardized label;
:class:`RewardModel` wraps it in physical units (normalize the input, unstandardize the output).
Trained by ``dmpc train-reward`` (:mod:`dmpc.apps.train_reward`), stored by
:mod:`dmpc.io.reward_model`, used as a task reward by the ``neural_reward`` term.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from dmpc.diffusion.denoiser import SinusoidalEmbedding
from dmpc.diffusion.normalizer import Normalizer
from dmpc.errors import DmpcError


class _FiLMBlock(nn.Module):
    """x + conv(mish(gamma * GroupNorm(conv(x)) + beta)): a residual temporal block conditioned on k."""

    def __init__(self, channels: int, kernel_size: int, groups: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv1d(channels, channels, kernel_size, padding=kernel_size // 2)
        self.norm = nn.GroupNorm(groups, channels)
        self.film = nn.Linear(channels, 2 * channels)
        self.conv2 = nn.Conv1d(channels, channels, kernel_size, padding=kernel_size // 2)

    def forward(self, x: torch.Tensor, e: torch.Tensor) -> torch.Tensor:
        gamma, beta = self.film(e).unsqueeze(-1).chunk(2, dim=1)  # (B, C, 1) each
        h = self.norm(self.conv1(x))
        h = nn.functional.mish((1.0 + gamma) * h + beta)
        return x + self.conv2(h)


class RewardNet(nn.Module):
    """(B, L, D) normalized noisy trajectory, (B,) step k -> (B,) standardized label.

    Temporal convolutions over the L steps (D input channels), FiLM-conditioned on an MLP of the
    sinusoidal embedding of k, then the (C, L) feature map is flattened into a small MLP head, so
    the head knows where in the window each feature is.
    """

    def __init__(self, length: int, dim: int, channels: int = 48, depth: int = 2, kernel_size: int = 5,
                 emb_dim: int = 32) -> None:
        super().__init__()
        if length < 1 or dim < 1:
            raise DmpcError(f"reward net needs a positive length and width, got {length} and {dim}")
        self.length, self.dim = int(length), int(dim)
        groups = math.gcd(channels, 8)
        self.step_embed = nn.Sequential(SinusoidalEmbedding(emb_dim), nn.Linear(emb_dim, channels), nn.Mish(),
                                        nn.Linear(channels, channels))
        self.inp = nn.Conv1d(dim, channels, kernel_size, padding=kernel_size // 2)
        self.blocks = nn.ModuleList(_FiLMBlock(channels, kernel_size, groups) for _ in range(depth))
        self.head = nn.Sequential(nn.Mish(), nn.Flatten(), nn.Linear(channels * length, channels), nn.Mish(),
                                  nn.Linear(channels, 1))
        self.build_spec = {"name": "reward_conv", "length": self.length, "dim": self.dim,
                           "kwargs": {"channels": channels, "depth": depth, "kernel_size": kernel_size,
                                      "emb_dim": emb_dim}}

    def forward(self, x: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        if x.ndim != 3 or x.shape[1:] != (self.length, self.dim):
            raise DmpcError(f"reward model expects (B, {self.length}, {self.dim}), got {tuple(x.shape)}")
        e = self.step_embed(k)
        h = self.inp(x.transpose(1, 2))
        for block in self.blocks:
            h = block(h, e)
        return self.head(h).squeeze(-1)


class RewardModel(nn.Module):
    """The physical-units view: ``forward(tau (B, L, D) physical, k (B,) long) -> (B,) label units``.

    ``k`` is clamped to ``0..K`` (a planner trained with more steps than the reward model should not
    be paired with it: train the reward model with ``prior=`` that planner's checkpoint).
    """

    label_mean: torch.Tensor
    label_std: torch.Tensor

    def __init__(self, net: RewardNet, normalizer: Normalizer, label_mean: float, label_std: float,
                 num_train_steps: int, cond_idx: list[int] | None) -> None:
        super().__init__()
        if normalizer.dim != net.dim:
            raise DmpcError(f"normalizer has {normalizer.dim} columns but the reward net expects {net.dim}")
        self.net = net
        self.normalizer = normalizer
        self.register_buffer("label_mean", torch.tensor(float(label_mean)))
        self.register_buffer("label_std", torch.tensor(float(label_std)))
        self.num_train_steps = int(num_train_steps)
        self.cond_idx = cond_idx

    @property
    def length(self) -> int:
        """L: the rows of a trajectory the net reads (H + 1)."""
        return self.net.length

    @property
    def dim(self) -> int:
        return self.net.dim

    def forward(self, tau: torch.Tensor, k: torch.Tensor | None = None) -> torch.Tensor:
        if k is None:
            k = torch.zeros(tau.shape[0], dtype=torch.long, device=tau.device)
        k = k.to(device=tau.device, dtype=torch.long).clamp(0, self.num_train_steps)
        x = self.normalizer.normalize(tau)
        return self.net(x, k) * self.label_std + self.label_mean
