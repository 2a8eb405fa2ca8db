"""Balance terms on the body-frame gravity direction: alignment with a desired direction and smoothness."""

from __future__ import annotations

import math

import torch

from dmpc.errors import DmpcError
from dmpc.layout import Trajectory
from dmpc.registry import BuildContext, register_reward
from dmpc.rewards._checks import Columns, Constant, non_negative, positive, resolve_columns, smooth_abs

DOWN = (0.0, 0.0, -1.0)


def unit(g: torch.Tensor, eps: float) -> torch.Tensor:
    """g / ||g|| along the last dim, with the norm guarded as sqrt(||g||^2 + eps^2) (smooth, never 0)."""
    return g * torch.rsqrt((g * g).sum(-1, keepdim=True) + eps * eps)


def _direction(direction: list[float], width: int, term: str) -> list[float]:
    d = [float(v) for v in direction]
    if len(d) != width:
        raise DmpcError(f"{term}.direction: {len(d)} component(s) for a {width}-wide gravity selection")
    norm = math.sqrt(sum(v * v for v in d))
    if not math.isfinite(norm) or norm < 1e-9:
        raise DmpcError(f"{term}.direction: must be a finite non-zero vector, got {d}")
    return [v / norm for v in d]


def _align(gh: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
    """(B,): -(1/H) sum_t (1 - g_t . d)."""
    return -(1.0 - (gh * d).sum(-1)).mean(-1)


def _tv(gh: torch.Tensor, smooth: float) -> torch.Tensor:
    """(B,): sum_{t>=1} ||g_t - g_{t-1}||_1 (0 for a one-step trajectory)."""
    return smooth_abs(gh[:, 1:] - gh[:, :-1], smooth).sum(dim=(1, 2))


class _GravityBase:
    name = "gravity"

    def _setup(self, ctx: BuildContext, field: str, elements: list[str | int] | None, eps: float) -> Columns:
        self.eps = positive(eps, term=self.name, param="eps")
        return resolve_columns(ctx, self.name, field, elements)


@register_reward("gravity_align")
class GravityAlign(_GravityBase):
    """Rewards a body-frame gravity direction aligned with ``direction`` (-(1/H) sum_t (1 - g_t . d)); returns (B,).

    g_t is the gravity field normalized per step, d the normalized ``direction`` (default
    straight down, i.e. a level base). The value lies in [-2, 0].
    """

    name = "gravity_align"

    def __init__(
        self,
        ctx: BuildContext,
        *,
        field: str = "gravity",
        elements: list[str | int] | None = None,
        direction: list[float] | tuple[float, ...] = DOWN,
        eps: float = 1e-6,
    ) -> None:
        self.g = self._setup(ctx, field, elements, eps)
        self.d = Constant(_direction(list(direction), self.g.width, self.name))

    def __call__(self, traj: Trajectory) -> torch.Tensor:
        gh = unit(self.g.read(traj), self.eps)
        return _align(gh, self.d.like(gh))


@register_reward("gravity_tv_l1")
class GravityTvL1(_GravityBase):
    """Penalizes changes of the gravity direction (-lambda_tv sum_{t>=1} ||g_t - g_{t-1}||_1); returns (B,).

    g_t is the gravity field normalized per step. ``smooth`` > 0 replaces |x| by sqrt(x^2 + smooth^2).
    """

    name = "gravity_tv_l1"

    def __init__(
        self,
        ctx: BuildContext,
        *,
        field: str = "gravity",
        elements: list[str | int] | None = None,
        lambda_tv: float = 1.0,
        smooth: float = 0.0,
        eps: float = 1e-6,
    ) -> None:
        self.g = self._setup(ctx, field, elements, eps)
        self.lambda_tv = non_negative(lambda_tv, term=self.name, param="lambda_tv")
        self.smooth = non_negative(smooth, term=self.name, param="smooth")

    def __call__(self, traj: Trajectory) -> torch.Tensor:
        gh = unit(self.g.read(traj), self.eps)
        return -self.lambda_tv * _tv(gh, self.smooth)


@register_reward("balance")
class Balance(_GravityBase):
    """Rewards a level, steady base: gravity_align + gravity_tv_l1 on the same gravity field; returns (B,).

    R = -(1/H) sum_t (1 - g_t . d) - lambda_tv sum_{t>=1} ||g_t - g_{t-1}||_1.
    """

    name = "balance"

    def __init__(
        self,
        ctx: BuildContext,
        *,
        field: str = "gravity",
        elements: list[str | int] | None = None,
        direction: list[float] | tuple[float, ...] = DOWN,
        lambda_tv: float = 1.0,
        smooth: float = 0.0,
        eps: float = 1e-6,
    ) -> None:
        self.g = self._setup(ctx, field, elements, eps)
        self.d = Constant(_direction(list(direction), self.g.width, self.name))
        self.lambda_tv = non_negative(lambda_tv, term=self.name, param="lambda_tv")
        self.smooth = non_negative(smooth, term=self.name, param="smooth")

    def __call__(self, traj: Trajectory) -> torch.Tensor:
        gh = unit(self.g.read(traj), self.eps)
        return _align(gh, self.d.like(gh)) - self.lambda_tv * _tv(gh, self.smooth)
