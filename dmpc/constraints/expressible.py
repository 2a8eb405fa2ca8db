"""The base class of dmpc's built-in convex sets: described as rows for the fast path and to cvxpy.

An :class:`ExpressibleSet` knows which trajectory entries it reads (a :class:`Selection`) and
describes itself twice, independently: as :class:`RowBlock`\\ s (linear rows with interval or
p-norm-ball cones) for the fast projector of :mod:`dmpc.constraints.fast_projection`, and as cvxpy
constraints for the exact path of :mod:`dmpc.constraints.cvx_projection`. That double description
is what lets :class:`~dmpc.constraints.intersection.Intersection` solve one joint problem for
several sets on either path. ``method`` picks the path of :meth:`project`; sets with a closed-form
projection override :meth:`_project_fast`.
"""

from __future__ import annotations

from abc import abstractmethod
from typing import TYPE_CHECKING, Literal

import torch

from dmpc.constraints.admm import AdmmSettings
from dmpc.constraints.base import ConstraintSet, require_finite
from dmpc.constraints.fast_projection import FastProjector, RowBlock
from dmpc.constraints.selection import Selection

if TYPE_CHECKING:  # cvxpy is imported on first use of the exact path (it costs about a second)
    import cvxpy as cp

    from dmpc.constraints.cvx_projection import CvxGrid, CvxpyProjector

Method = Literal["fast", "cvxpy"]


class ExpressibleSet(ConstraintSet):
    """A convex set on some columns (and steps) of a (B, L, D) trajectory with two projection paths."""

    def __init__(self, sel: Selection, method: Method = "fast", settings: AdmmSettings | None = None) -> None:
        if method not in ("fast", "cvxpy"):
            raise sel.fail(f"method must be 'fast' or 'cvxpy', got {method!r}")
        self.sel = sel
        self.name = sel.label
        self.method: Method = method
        self.settings = settings or AdmmSettings()
        self._fast: FastProjector | None = None
        self._cvx: CvxpyProjector | None = None

    # -- description ----------------------------------------------------------------------------
    @property
    def columns(self) -> tuple[int, ...]:
        return self.sel.cols

    @property
    def length(self) -> int:
        """L: the rows of the trajectories the set was built for."""
        return self.sel.length

    @property
    def dim(self) -> int:
        return self.sel.dim

    @abstractmethod
    def blocks(self) -> list[RowBlock]:
        """The set as rows with cones, for the fast path."""

    @abstractmethod
    def cvxpy_constraints(self, Z: cp.Expression, grid: CvxGrid) -> list[cp.Constraint]:
        """The set as cvxpy constraints on the stacked variable (see :class:`CvxGrid`)."""

    # -- projection -----------------------------------------------------------------------------
    def fast_projector(self) -> FastProjector:
        if self._fast is None:
            self._fast = FastProjector(self.blocks(), self.length, self.dim, self.settings)
        return self._fast

    def cvxpy_projector(self) -> CvxpyProjector:
        if self._cvx is None:
            from dmpc.constraints.cvx_projection import CvxpyProjector

            self._cvx = CvxpyProjector([self], self.length, self.name)
        return self._cvx

    def project(self, tau: torch.Tensor) -> torch.Tensor:
        if self.method == "cvxpy":
            return self.project_cvxpy(tau)
        return self.project_fast(tau)

    def project_fast(self, tau: torch.Tensor) -> torch.Tensor:
        """The fast path, whatever ``method`` says: a closed form where the set has one, else the fast projector."""
        self.sel.check_tau(tau)
        require_finite(tau, self.name)
        with torch.no_grad():
            return self._project_fast(tau.detach())

    def _project_fast(self, tau: torch.Tensor) -> torch.Tensor:
        """The fast path on a checked, finite, detached trajectory (subclasses with a closed form override it)."""
        return self.fast_projector().project(tau)

    def project_cvxpy(self, tau: torch.Tensor) -> torch.Tensor:
        """The exact path, whatever ``method`` says (tests and benchmarks compare the two)."""
        self.sel.check_tau(tau)
        require_finite(tau, self.name)
        with torch.no_grad():
            return self.cvxpy_projector().project(tau)

    def check_feasible(self) -> None:
        from dmpc.constraints.cvx_projection import check_nonempty

        check_nonempty([self], self.length, self.name)

    # -- helpers for subclasses -----------------------------------------------------------------
    def _index(self) -> tuple[slice | list[int], slice | list[int] | None]:
        """(columns, steps) as slices where they are contiguous (views, no gather), else lists; steps None
        when every step is selected. Cached: the selection never changes."""
        cached = getattr(self, "_index_cache", None)
        if cached is None:
            cols, steps = list(self.sel.cols), list(self.sel.steps)
            cached = (_as_slice(cols), None if len(steps) == self.length else _as_slice(steps))
            self._index_cache = cached
        return cached

    def _cols(self, tau: torch.Tensor) -> torch.Tensor:
        """(B, S, k): the selected columns at the selected steps (a view of ``tau`` when both are contiguous)."""
        cols, steps = self._index()
        x = tau[..., cols]
        return x if steps is None else x[:, steps]

    def _put(self, tau: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """tau with the selected entries replaced by ``x`` (B, S, k)."""
        out = tau.detach().clone()
        cols, steps = self._index()
        if steps is None:
            out[..., cols] = x.to(tau.dtype)
        elif isinstance(steps, slice) and isinstance(cols, slice):
            out[:, steps, cols] = x.to(tau.dtype)
        else:
            s_idx = torch.as_tensor(list(self.sel.steps), device=tau.device)
            c_idx = torch.as_tensor(list(self.sel.cols), device=tau.device)
            out[:, s_idx[:, None], c_idx[None, :]] = x.to(tau.dtype)
        return out


def _as_slice(idx: list[int]) -> slice | list[int]:
    """``idx`` as a slice when it is a run of consecutive integers, else as it is."""
    if idx and idx == list(range(idx[0], idx[0] + len(idx))):
        return slice(idx[0], idx[0] + len(idx))
    return idx
