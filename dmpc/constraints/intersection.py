"""Intersections of constraint sets: one joint projection, not a sequence of member projections.

:class:`Intersection` is what the task loader builds when a task lists several constraints.

* ``method="cvxpy"``: one joint cvxpy problem with every member's constraints (all members must be
  dmpc's built-in, cvxpy-expressible sets), solved for all candidates at once.
* ``method="fast"``: the rows of every built-in member (boxes included, their rate limits as exact
  rows) go into one :class:`~dmpc.constraints.fast_projection.FastProjector`, which splits them into
  independent components and solves each stack of alike components exactly: a clamp for bounds on
  one entry (several boxes), the chain programme for rate limits with or without bounds on the same
  element, a joint ADMM for the rest. That gives the exact Euclidean projection onto the
  intersection. Members of other types (plugins) are combined with that joint set by Dykstra's
  alternating projection, which converges to the projection onto the intersection when every
  member's ``project`` is a Euclidean projection.

The default method is ``"cvxpy"`` when some built-in member asked for ``method: cvxpy``, else
``"fast"``. :meth:`Intersection.check_feasible` checks every member, then solves one cvxpy
feasibility problem over all built-in members, so an empty intersection of individually feasible
sets is refused when the task loads.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Literal

import torch

from dmpc.constraints.admm import AdmmSettings
from dmpc.constraints.base import ConstraintSet, require_finite
from dmpc.constraints.expressible import ExpressibleSet
from dmpc.constraints.fast_projection import FastProjector
from dmpc.errors import DmpcError

if TYPE_CHECKING:
    from dmpc.constraints.cvx_projection import CvxpyProjector


class Intersection(ConstraintSet):
    """The intersection of ``sets``, projected jointly (see the module docstring)."""

    def __init__(self, sets: Sequence[ConstraintSet], method: Literal["fast", "cvxpy"] | None = None, *,
                 dykstra_iters: int = 500, dykstra_tol: float = 1e-9,
                 settings: AdmmSettings | None = None) -> None:
        flat: list[ConstraintSet] = []
        for s in sets:
            flat.extend(s.sets if isinstance(s, Intersection) else [s])
        if not flat:
            raise DmpcError("intersection: needs at least one constraint set")
        self.sets = flat
        self.name = "intersection of " + ", ".join(s.name for s in flat)
        self.members = [s for s in flat if isinstance(s, ExpressibleSet)]
        self.others = [s for s in flat if not isinstance(s, ExpressibleSet)]
        if method is None:
            method = "cvxpy" if any(s.method == "cvxpy" for s in self.members) else "fast"
        if method not in ("fast", "cvxpy"):
            raise DmpcError(f"{self.name}: method must be 'fast' or 'cvxpy', got {method!r}")
        if method == "cvxpy" and self.others:
            raise DmpcError(f"{self.name}: method 'cvxpy' needs every member to be a built-in convex set; "
                            f"'{self.others[0].name}' is not")
        shapes = {(s.length, s.dim) for s in self.members}
        if len(shapes) > 1:
            raise DmpcError(f"{self.name}: members were built for different trajectory lengths or layouts: "
                            f"{sorted(shapes)}")
        self.length, self.dim = shapes.pop() if shapes else (0, 0)
        self.method: Literal["fast", "cvxpy"] = method
        self.settings = settings or AdmmSettings()
        self.dykstra_iters = dykstra_iters
        self.dykstra_tol = dykstra_tol
        self.dykstra_last_iters = 0
        self._fast: FastProjector | None = None
        self._cvx: CvxpyProjector | None = None

    # -- projection -----------------------------------------------------------------------------
    def fast_projector(self) -> FastProjector:
        """The joint ADMM over every built-in member's rows."""
        if self._fast is None:
            blocks = [b for s in self.members for b in s.blocks()]
            self._fast = FastProjector(blocks, self.length, self.dim, self.settings)
        return self._fast

    def cvxpy_projector(self) -> CvxpyProjector:
        if self.others:
            raise DmpcError(f"{self.name}: the cvxpy path needs every member to be a built-in convex set; "
                            f"'{self.others[0].name}' is not")
        if self._cvx is None:
            from dmpc.constraints.cvx_projection import CvxpyProjector

            self._cvx = CvxpyProjector(self.members, self.length, self.name)
        return self._cvx

    def project(self, tau: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            if self.method == "cvxpy":
                return self.project_cvxpy(tau)
            return self.project_fast(tau)

    def project_cvxpy(self, tau: torch.Tensor) -> torch.Tensor:
        self._check(tau)
        with torch.no_grad():
            return self.cvxpy_projector().project(tau)

    def project_fast(self, tau: torch.Tensor) -> torch.Tensor:
        self._check(tau)
        with torch.no_grad():
            if not self.others:
                return self.fast_projector().project(tau)
            return self._dykstra(tau)

    def _dykstra(self, tau: torch.Tensor) -> torch.Tensor:
        """Dykstra's alternating projection over [joint built-in set] + other members, in float64."""
        parts: list[ConstraintSet | FastProjector] = ([self.fast_projector()] if self.members else []) + self.others
        x = tau.detach().to(torch.float64)
        incr = [torch.zeros_like(x) for _ in parts]
        it = 0
        for it in range(1, self.dykstra_iters + 1):  # noqa: B007 (the count is reported)
            x_old = x
            for i, part in enumerate(parts):
                v = x + incr[i]
                x = part.project(v).to(torch.float64)
                incr[i] = v - x
            if float((x - x_old).abs().max()) <= self.dykstra_tol * (1.0 + float(x.abs().max())):
                break
        self.dykstra_last_iters = it
        return x.to(tau.dtype)

    @property
    def _boxes_only(self) -> bool:
        from dmpc.constraints.box import Box

        return not self.others and self.method == "fast" and all(isinstance(s, Box) and s.rate is None
                                                                 for s in self.members)

    @property
    def recordable(self) -> bool:
        return self._boxes_only or super().recordable

    def project_recordable(self, tau: torch.Tensor) -> torch.Tensor:
        """Boxes without rate limits: the members' clamps one after the other (clamps onto nested
        intervals, what the fast path's clamp component computes), as tensor operations; any other
        intersection: its :meth:`project` as one opaque operator (:mod:`dmpc.constraints.opaque`)."""
        if self._boxes_only:
            for s in self.members:
                tau = s.project_recordable(tau)
            return tau
        return super().project_recordable(tau)

    def violation(self, tau: torch.Tensor) -> torch.Tensor:
        return torch.stack([s.violation(tau) for s in self.sets], 0).amax(0)

    def check_feasible(self) -> None:
        for s in self.sets:
            s.check_feasible()
        if len(self.members) >= 2:
            from dmpc.constraints.cvx_projection import check_nonempty

            check_nonempty(self.members, self.length, self.name,
                           empty="the sets are each feasible but have no trajectory in common")

    def _check(self, tau: torch.Tensor) -> None:
        if self.members:
            self.members[0].sel.check_tau(tau)
        require_finite(tau, self.name)
