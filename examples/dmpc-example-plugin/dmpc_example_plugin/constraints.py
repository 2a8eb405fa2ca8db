"""Constraint sets of the example plugin package."""

from __future__ import annotations

import torch

from dmpc import BuildContext, DmpcError, register_constraint
from dmpc.constraints.base import ConstraintSet


class _Symmetric(ConstraintSet):
    def __init__(self, cols: list[int], bound: float) -> None:
        self.cols, self.bound = cols, bound

    def project(self, tau: torch.Tensor) -> torch.Tensor:
        out = tau.clone()
        out[..., self.cols] = out[..., self.cols].clamp(-self.bound, self.bound)
        return out

    def violation(self, tau: torch.Tensor) -> torch.Tensor:
        over = (tau[..., self.cols].abs() - self.bound).clamp_min(0)
        return over.flatten(1).amax(1)


@register_constraint("symmetric_box")
def symmetric_box(ctx: BuildContext, *, field: str, bound: float) -> ConstraintSet:
    """Keeps every element of a field inside [-bound, bound]."""
    if bound < 0:
        raise DmpcError(f"symmetric_box: bound must be >= 0, got {bound}")
    return _Symmetric(ctx.layout.index(field), bound)
