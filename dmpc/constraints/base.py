"""The interface every constraint set implements."""

from __future__ import annotations

import math
from abc import ABC, abstractmethod

import torch

from dmpc.errors import NonFiniteError


class ConstraintSet(ABC):
    """A closed convex set C of (B, L, D) trajectories with a projection onto it.

    ``project`` returns the trajectory nearest in the Euclidean norm (exactly, or to the stated
    tolerance of a fast path); ``violation`` returns (B,), the largest amount by which any
    inequality or equality of the set is broken (0 inside C). Every built-in ``project`` refuses a
    trajectory with a NaN/inf entry (:func:`require_finite`) instead of returning it as if valid.
    """

    name: str = "constraint"

    @abstractmethod
    def project(self, tau: torch.Tensor) -> torch.Tensor:
        """(B, L, D) -> (B, L, D): Euclidean projection onto C. Differentiability not required."""

    @abstractmethod
    def violation(self, tau: torch.Tensor) -> torch.Tensor:
        """(B,): max violation of the set's inequalities and equalities, 0 when inside."""

    def check_feasible(self) -> None:
        """Raise DmpcError when C is empty. Called once when the task loads."""

    @property
    def recordable(self) -> bool:
        """True when :meth:`project_recordable` exists, so that a plan can be recorded as one graph
        (:mod:`dmpc.recorded_plan`). Every set has one: by default its :meth:`project` as one opaque
        operator (:mod:`dmpc.constraints.opaque`); a subclass whose projection cannot run at an arbitrary
        point of a replayed graph returns False."""
        from dmpc.constraints import opaque

        return opaque.AVAILABLE

    def project_recordable(self, tau: torch.Tensor) -> torch.Tensor:
        """:meth:`project` as a recorded graph can hold it, with no host-side check that raises: the same
        output for finite input, NaN carried through for the plan's own check. By default one opaque
        operator that calls :meth:`project` at replay time; sets with a fixed sequence of tensor
        operations (boxes) give those instead."""
        from dmpc.constraints.opaque import project_opaque

        return project_opaque(self, tau)


def all_finite(x: torch.Tensor) -> torch.Tensor:
    """0-dim bool tensor: no NaN/inf in ``x`` (no host sync). Same answer as ``torch.isfinite(x).all()``,
    from one min/max reduction (NaN propagates through both, an inf ends up in one) and two comparisons
    (False for NaN): ``torch.isfinite`` is several operators, and on 0-dim tensors each costs a kernel
    launch; on this CPU ~6 + 2 x 8 us at (16, 12, 60), against ~55 us for ``isfinite(x).all()`` and ~40 us
    for ``isfinite`` of the two extremes."""
    if x.numel() == 0 or not x.dtype.is_floating_point:
        return torch.ones((), dtype=torch.bool, device=x.device)
    if x.numel() < 4096:  # tiny (the (B,) rewards): fewer operators wins
        return torch.isfinite(x).all()
    lo, hi = torch.aminmax(x)
    return (lo > -math.inf) & (hi < math.inf)


def finite_on_host(x: torch.Tensor) -> bool:
    """:func:`all_finite` as a Python bool, for callers that wait for the answer anyway: the extremes read on
    the host (``.item()``) instead of compared on the device (~7 us against ~25 us at (16, 12, 60))."""
    if x.numel() == 0 or not x.dtype.is_floating_point:
        return True
    lo, hi = torch.aminmax(x)
    return math.isfinite(lo.item()) and math.isfinite(hi.item())


def require_finite(tau: torch.Tensor, name: str) -> None:
    """Raise :class:`~dmpc.errors.NonFiniteError` naming the constraint when ``tau`` has a NaN/inf entry.

    The sampler turns it into a failed plan. One reduction when the trajectory is finite.
    """
    if finite_on_host(tau):
        return
    bad = (~torch.isfinite(tau)).nonzero()
    b, t, c = (int(i) for i in bad[0][:3]) if bad.shape[1] >= 3 else (int(bad[0][0]), 0, 0)
    raise NonFiniteError(f"{name}: cannot project a trajectory with NaN/inf entries ({bad.shape[0]} of them, "
                         f"the first at candidate {b}, step {t}, column {c})")
