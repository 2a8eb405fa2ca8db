"""Generic field targets: pull any field (or some of its elements) toward a target value."""

from __future__ import annotations

import torch

from dmpc.layout import Trajectory
from dmpc.registry import BuildContext, register_reward
from dmpc.rewards._checks import Constant, non_negative, per_element, positive, resolve_columns, smooth_abs


class _FieldTarget:
    name = "field_target"

    def _setup(self, ctx: BuildContext, field: str, elements: list[str | int] | None,
               target: float | list[float]) -> None:
        self.x = resolve_columns(ctx, self.name, field, elements)
        self.target = Constant(per_element(target, self.x.width, term=self.name, param="target"))

    def _err(self, traj: Trajectory) -> torch.Tensor:
        x = self.x.read(traj)
        return x - self.target.like(x)


@register_reward("field_target_l1")
class FieldTargetL1(_FieldTarget):
    """Rewards a field near a target (minus the step-mean L1 error, -(1/L) sum_t ||x_t - target||_1); returns (B,).

    ``smooth`` > 0 replaces |x| by sqrt(x^2 + smooth^2), which has a useful gradient at 0.
    """

    name = "field_target_l1"

    def __init__(
        self,
        ctx: BuildContext,
        *,
        field: str = "q",
        elements: list[str | int] | None = None,
        target: float | list[float] = 0.0,
        smooth: float = 0.0,
    ) -> None:
        self._setup(ctx, field, elements, target)
        self.smooth = non_negative(smooth, term=self.name, param="smooth")

    def __call__(self, traj: Trajectory) -> torch.Tensor:
        return -smooth_abs(self._err(traj), self.smooth).sum(-1).mean(-1)


@register_reward("field_target_l2")
class FieldTargetL2(_FieldTarget):
    """Rewards a field near a target (-(1/L) sum_t ||x_t - target||^2, the step-mean squared error); returns (B,)."""

    name = "field_target_l2"

    def __init__(
        self,
        ctx: BuildContext,
        *,
        field: str = "q",
        elements: list[str | int] | None = None,
        target: float | list[float] = 0.0,
    ) -> None:
        self._setup(ctx, field, elements, target)

    def __call__(self, traj: Trajectory) -> torch.Tensor:
        e = self._err(traj)
        return -(e * e).sum(-1).mean(-1)


@register_reward("field_target_exp")
class FieldTargetExp(_FieldTarget):
    """Rewards a field near a target (step-mean of exp(-||x_t - target||^2 / sigma), in (0, 1]); returns (B,)."""

    name = "field_target_exp"

    def __init__(
        self,
        ctx: BuildContext,
        *,
        field: str = "q",
        elements: list[str | int] | None = None,
        target: float | list[float] = 0.0,
        sigma: float = 0.25,
    ) -> None:
        self._setup(ctx, field, elements, target)
        self.sigma = positive(sigma, term=self.name, param="sigma")

    def __call__(self, traj: Trajectory) -> torch.Tensor:
        e = self._err(traj)
        return torch.exp(-(e * e).sum(-1) / self.sigma).mean(-1)
