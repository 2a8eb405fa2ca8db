"""Joint posture terms: attraction to a target posture and a soft joint-range penalty."""

from __future__ import annotations

import math

import torch

from dmpc.errors import DmpcError
from dmpc.layout import Trajectory
from dmpc.registry import BuildContext, register_reward
from dmpc.rewards._checks import Constant, per_element, resolve_columns
from dmpc.rewards.field_target import FieldTargetL2


@register_reward("joint_posture_l2")
class JointPostureL2(FieldTargetL2):
    """Rewards joint positions near a target posture (minus the step-mean squared L2 error); returns (B,).

    R = -(1/L) sum_t ||q_t - q_tar||^2 over the selected elements of ``field``. ``target`` is one
    number for every element or a list with one value per selected element. The same kernel as
    ``field_target_l2``, under the name a posture task reads best with.
    """

    name = "joint_posture_l2"


@register_reward("joint_range_l2")
class JointRangeL2:
    """Penalizes joint positions outside [low, high] (step-mean squared excess); returns (B,).

    R = -(1/L) sum_t (||[q_t - high]_+||^2 + ||[low - q_t]_+||^2). ``low`` / ``high`` are one number
    or one value per selected element; either side may be left open (its default is infinite), but
    not both, and low > high is refused.
    """

    name = "joint_range_l2"

    def __init__(
        self,
        ctx: BuildContext,
        *,
        field: str = "q",
        elements: list[str | int] | None = None,
        low: float | list[float] = -math.inf,
        high: float | list[float] = math.inf,
    ) -> None:
        self.x = resolve_columns(ctx, self.name, field, elements)
        lo = per_element(low, self.x.width, term=self.name, param="low", finite=False)
        hi = per_element(high, self.x.width, term=self.name, param="high", finite=False)
        if any(v == math.inf for v in lo):
            raise DmpcError(f"{self.name}.low: may not be +inf")
        if any(v == -math.inf for v in hi):
            raise DmpcError(f"{self.name}.high: may not be -inf")
        if all(math.isinf(v) for v in lo + hi):
            raise DmpcError(f"{self.name}.low: give a finite low and/or high bound (both are open)")
        bad = [n for n, a, b in zip(self.x.names, lo, hi, strict=True) if a > b]
        if bad:
            raise DmpcError(f"{self.name}.low: low > high for element(s) {bad}")
        self._has_low = any(math.isfinite(v) for v in lo)
        self._has_high = any(math.isfinite(v) for v in hi)
        self.low = Constant(lo)
        self.high = Constant(hi)

    def __call__(self, traj: Trajectory) -> torch.Tensor:
        q = self.x.read(traj)
        pen = torch.zeros_like(q)
        if self._has_high:
            over = torch.relu(q - self.high.like(q))  # inf bound -> relu(-inf) = 0, no NaN
            pen = pen + over * over
        if self._has_low:
            under = torch.relu(self.low.like(q) - q)
            pen = pen + under * under
        return -pen.sum(-1).mean(-1)
