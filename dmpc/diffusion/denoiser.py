"""The denoiser interface, its physical-units wrapper, and a small MLP denoiser for toys.

A denoiser is an ``nn.Module`` that predicts the clean trajectory from a noisy one, entirely in
normalized space; it never sees an environment, a reward or a scheduler:

    forward(x_k: (B, L, D) normalized, k: (B,) long in 1..K) -> x0_pred: (B, L, D) normalized

with L = H + 1 the rows of a trajectory (the current step plus the planner horizon H) and D the
per-step width. Every denoiser exposes ``length`` (L) and ``dim`` (D). :class:`DenoiserWrapper` pairs one with
its :class:`~dmpc.diffusion.normalizer.Normalizer` so that callers work in physical units.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from dmpc.diffusion.normalizer import Normalizer
from dmpc.errors import DmpcError


class Denoiser(nn.Module):
    """Base class of x0-predicting denoisers; subclasses set ``length``/``dim`` and implement forward."""

    length: int
    dim: int

    def __init__(self, length: int, dim: int) -> None:
        super().__init__()
        if length < 1 or dim < 1:
            raise DmpcError(f"denoiser length and dim must be positive, got {length} and {dim}")
        self.length = int(length)
        self.dim = int(dim)

    def check_input(self, x_k: torch.Tensor, k: torch.Tensor) -> None:
        """Raise DmpcError unless x_k is (B, L, D) and k is (B,)."""
        if x_k.ndim != 3 or x_k.shape[1:] != (self.length, self.dim):
            raise DmpcError(f"denoiser expects (B, {self.length}, {self.dim}), got {tuple(x_k.shape)}")
        if k.ndim != 1 or k.shape[0] != x_k.shape[0]:
            raise DmpcError(f"denoiser expects k of shape ({x_k.shape[0]},), got {tuple(k.shape)}")

    def forward(self, x_k: torch.Tensor, k: torch.Tensor) -> torch.Tensor:  # pragma: no cover - interface
        raise NotImplementedError


class SinusoidalEmbedding(nn.Module):
    """(B,) step indices -> (B, dim) sin/cos features at geometrically spaced frequencies."""

    def __init__(self, dim: int, max_period: float = 10_000.0) -> None:
        super().__init__()
        if dim < 2 or dim % 2:
            raise DmpcError(f"sinusoidal embedding width must be even and >= 2, got {dim}")
        half = dim // 2
        # on the CPU explicitly: under build_model's meta-device probe an arange would run torch's Python
        # decomposition, whose first use imports torch._dynamo (1-2 s of every CLI start)
        freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32, device="cpu") / half)
        self.register_buffer("freqs", freqs, persistent=False)

    def forward(self, k: torch.Tensor) -> torch.Tensor:
        args = k.to(self.freqs.dtype)[:, None] * self.freqs[None, :]
        return torch.cat([torch.sin(args), torch.cos(args)], dim=-1)


class _ResBlock(nn.Module):
    """h + W2 silu(W1 LN(h) + E e): a residual MLP block conditioned on the step embedding e."""

    def __init__(self, width: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(width)
        self.fc1 = nn.Linear(width, width)
        self.emb = nn.Linear(width, width)
        self.fc2 = nn.Linear(width, width)

    def forward(self, h: torch.Tensor, e: torch.Tensor) -> torch.Tensor:
        return h + self.fc2(nn.functional.silu(self.fc1(self.norm(h)) + self.emb(e)))


class MLPDenoiser(Denoiser):
    """Flatten (L, D) -> residual MLP conditioned on a sinusoidal step embedding -> (L, D).

    For toys and tests; the temporal U-Net for real robots implements the same interface.
    """

    def __init__(self, length: int, dim: int, hidden: int = 256, depth: int = 3, emb_dim: int = 64) -> None:
        super().__init__(length, dim)
        if hidden < 1 or depth < 0:
            raise DmpcError(f"MLPDenoiser needs hidden >= 1 and depth >= 0, got {hidden} and {depth}")
        flat = length * dim
        self.step_embed = nn.Sequential(SinusoidalEmbedding(emb_dim), nn.Linear(emb_dim, hidden), nn.SiLU(),
                                        nn.Linear(hidden, hidden))
        self.inp = nn.Linear(flat, hidden)
        self.blocks = nn.ModuleList(_ResBlock(hidden) for _ in range(depth))
        self.out = nn.Sequential(nn.LayerNorm(hidden), nn.SiLU(), nn.Linear(hidden, flat))

    def forward(self, x_k: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        """(B, L, D), (B,) -> (B, L, D) x0 prediction."""
        self.check_input(x_k, k)
        e = self.step_embed(k)
        h = self.inp(x_k.reshape(x_k.shape[0], -1)) + e
        for block in self.blocks:
            h = block(h, e)
        return self.out(h).view_as(x_k)


class DenoiserWrapper(nn.Module):
    """A denoiser plus its normalizer: the physical-units view of the model.

    ``forward(tau_phys, k) -> x0_phys``. The sampler, which owns the scheduler, uses
    ``normalize`` / ``model`` / ``unnormalize`` around each scheduler step (the scheduler's math
    lives in normalized space), and ``scale`` to map normalized covariances to physical units.
    """

    def __init__(self, model: Denoiser, normalizer: Normalizer) -> None:
        super().__init__()
        if not hasattr(model, "length") or not hasattr(model, "dim"):
            raise DmpcError("the denoiser must expose `length` (L, the rows of a trajectory) and `dim` attributes")
        if normalizer.dim != model.dim:
            raise DmpcError(f"normalizer has {normalizer.dim} columns but the denoiser expects {model.dim}")
        self.model = model
        self.normalizer = normalizer

    @property
    def length(self) -> int:
        """L: the rows of a trajectory the model reads (the planner's H plus the current step)."""
        return int(self.model.length)

    @property
    def dim(self) -> int:
        return int(self.model.dim)

    @property
    def scale(self) -> torch.Tensor:
        """(D,) physical units per normalized unit."""
        return self.normalizer.scale

    @property
    def device(self) -> torch.device:
        return self.normalizer.offset.device

    @property
    def dtype(self) -> torch.dtype:
        return self.normalizer.offset.dtype

    def normalize(self, tau: torch.Tensor) -> torch.Tensor:
        return self.normalizer.normalize(tau)

    def unnormalize(self, x: torch.Tensor) -> torch.Tensor:
        return self.normalizer.unnormalize(x)

    def forward(self, tau_k: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        """(B, L, D) noisy trajectory in physical units, (B,) steps -> (B, L, D) x0 prediction, physical."""
        return self.unnormalize(self.model(self.normalize(tau_k), k))
