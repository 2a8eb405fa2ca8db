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


class _GravityBase:
    name = "gravity"

    def _setup(self, ctx: BuildContext, field: str, elements: list[str | int] | None, eps: float) -> None:
        self.eps = positive(eps, term=self.name, param="eps")
        self.g: Columns = resolve_columns(ctx, self.name, field, elements)

    def _unit(self, traj: Trajectory) -> torch.Tensor:
        """(B, L, w): the gravity field normalized per step, g_t."""
        return unit(self.g.read(traj), self.eps)


@register_reward("gravity_align")
class GravityAlign(_GravityBase):
    """Rewards a body-frame gravity direction aligned with ``direction`` (-(1/L) sum_t (1 - g_t . d)); returns (B,).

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
        self._setup(ctx, field, elements, eps)
        self._setup_align(direction)

    def _setup_align(self, direction: list[float] | tuple[float, ...]) -> None:
        self.d = Constant(_direction(list(direction), self.g.width, self.name))

    def _align(self, gh: torch.Tensor) -> torch.Tensor:
        """(B,): -(1/L) sum_t (1 - g_t . d) for the normalized field ``gh`` (B, L, w)."""
        return -(1.0 - (gh * self.d.like(gh)).sum(-1)).mean(-1)

    def __call__(self, traj: Trajectory) -> torch.Tensor:
        return self._align(self._unit(traj))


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
        self._setup(ctx, field, elements, eps)
        self._setup_tv(lambda_tv, smooth)

    def _setup_tv(self, lambda_tv: float, smooth: float) -> None:
        self.lambda_tv = non_negative(lambda_tv, term=self.name, param="lambda_tv")
        self.smooth = non_negative(smooth, term=self.name, param="smooth")

    def _tv(self, gh: torch.Tensor) -> torch.Tensor:
        """(B,): -lambda_tv sum_{t>=1} ||g_t - g_{t-1}||_1 for the normalized field ``gh`` (0 for one row)."""
        return -self.lambda_tv * smooth_abs(gh[:, 1:] - gh[:, :-1], self.smooth).sum(dim=(1, 2))

    def __call__(self, traj: Trajectory) -> torch.Tensor:
        return self._tv(self._unit(traj))


@register_reward("balance")
class Balance(GravityAlign, GravityTvL1):
    """Rewards a level, steady base: gravity_align + gravity_tv_l1 on the same gravity field; returns (B,).

    R = -(1/L) sum_t (1 - g_t . d) - lambda_tv sum_{t>=1} ||g_t - g_{t-1}||_1.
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
        self._setup(ctx, field, elements, eps)
        self._setup_align(direction)
        self._setup_tv(lambda_tv, smooth)

    def __call__(self, traj: Trajectory) -> torch.Tensor:
        gh = self._unit(traj)  # normalized once: both parts read it
        return self._align(gh) + self._tv(gh)
