"""General convex sets: polytope, norm_ball, affine_eq and rate_limit, each with a fast and a cvxpy path.

Every set reads the selected elements ``x_t`` (k of them) of one field at the selected steps t.

=============  =========================================  ===========================================
builder        set                                        fast path (``method="fast"``)
=============  =========================================  ===========================================
``polytope``   ``A x_t <= b`` at every selected step      certified active-set solve, else ADMM (exact)
``norm_ball``  ``||x_t - center||_p <= radius``, p 1/2/inf  closed form (l1: sort-based, exact)
``affine_eq``  ``A x_t = b`` at every selected step       closed form ``x - A^+ (A x - b)``
``rate_limit`` ``|x_t - x_{t-1}| <= delta`` elementwise,  exact dynamic programme over t, one chain per
               i.e. ``||x_t - x_{t-1}||_inf <= delta``     element (:mod:`dmpc.constraints.chain`)
=============  =========================================  ===========================================

``method="cvxpy"`` solves the exact projection of all candidates in one stacked cvxpy problem
(see :mod:`dmpc.constraints.cvx_projection`, within ``ACCURACY`` = 1e-5 of the true projection,
relative to 1 + max |y|). Both paths return the Euclidean projection: the closed forms, the chain
programme, the polytope's certified active-set solves (:mod:`dmpc.constraints.polytope_qp`) and the
polished ADMM instances are exact to round-off, ADMM instances that stop on the residual test are
within about 1e-8; tests/test_constraints_exactness.py holds every fast path to the exact path's
accuracy.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Literal, TypeVar

import numpy as np
import torch

from dmpc.constraints.cones import ball_norm, project_ball
from dmpc.constraints.expressible import ExpressibleSet, Method
from dmpc.constraints.fast_projection import RowBlock, difference_rows, per_step_rows
from dmpc.constraints.selection import Selection, check_matrix, select
from dmpc.errors import DmpcError
from dmpc.registry import BuildContext, register_constraint

if TYPE_CHECKING:
    import cvxpy as cp

    from dmpc.constraints.cvx_projection import CvxGrid


def _const(a: np.ndarray, like: torch.Tensor) -> torch.Tensor:
    return torch.as_tensor(a, dtype=like.dtype, device=like.device)


class Polytope(ExpressibleSet):
    """{tau : A x_t <= b for every selected step t}."""

    def __init__(self, sel: Selection, A: np.ndarray, b: np.ndarray, method: Method = "fast") -> None:
        super().__init__(sel, method)
        self.A, self.b = A, b

    def blocks(self) -> list[RowBlock]:
        row, step, col, val = per_step_rows(self.A, self.sel.cols, self.sel.steps)
        S, m = len(self.sel.steps), self.A.shape[0]
        return [RowBlock(n_rows=S * m, row=row, step=step, col=col, val=val,
                         lo=np.full(S * m, -np.inf), hi=np.tile(self.b, S))]

    def cvxpy_constraints(self, Z: cp.Expression, grid: CvxGrid) -> list[cp.Constraint]:
        return [grid.take(Z, self.sel.steps, self.sel.cols) @ self.A.T <= self.b[None, :]]

    def violation(self, tau: torch.Tensor) -> torch.Tensor:
        x = self._cols(tau)
        return (x @ _const(self.A, x).T - _const(self.b, x)).clamp_min(0.0).flatten(1).amax(-1)


class NormBall(ExpressibleSet):
    """{tau : ||x_t - center||_p <= radius for every selected step t}, p in {1, 2, inf}."""

    def __init__(self, sel: Selection, center: np.ndarray, radius: float, p: float, method: Method = "fast") -> None:
        super().__init__(sel, method)
        self.center, self.radius, self.p = center, float(radius), float(p)

    def _project_fast(self, tau: torch.Tensor) -> torch.Tensor:
        x = self._cols(tau).to(torch.float64)
        c = _const(self.center, x)
        return self._put(tau, project_ball(x - c, torch.tensor(self.radius, dtype=x.dtype, device=x.device),
                                           self.p) + c)

    def blocks(self) -> list[RowBlock]:
        S, k = len(self.sel.steps), self.sel.width
        row = np.arange(S * k)
        step = np.repeat(np.asarray(self.sel.steps, dtype=np.int64), k)
        col = np.tile(np.asarray(self.sel.cols, dtype=np.int64), S)
        val = np.ones(S * k)
        center = np.tile(self.center, S)
        if math.isinf(self.p) or k == 1:  # the inf-ball (and any 1-D ball) is a box: interval rows
            return [RowBlock(n_rows=S * k, row=row, step=step, col=col, val=val,
                             lo=center - self.radius, hi=center + self.radius)]
        return [RowBlock(n_rows=S * k, row=row, step=step, col=col, val=val, cone="ball", p=self.p,
                         ball_size=k, center=center, radius=np.full(S, self.radius))]

    def cvxpy_constraints(self, Z: cp.Expression, grid: CvxGrid) -> list[cp.Constraint]:
        d = grid.take(Z, self.sel.steps, self.sel.cols) - self.center[None, :]
        if math.isinf(self.p):
            return [d <= self.radius, d >= -self.radius]
        import cvxpy as cp

        return [cp.norm(d, int(self.p), axis=1) <= self.radius]

    def violation(self, tau: torch.Tensor) -> torch.Tensor:
        x = self._cols(tau)
        return (ball_norm(x - _const(self.center, x), self.p) - self.radius).clamp_min(0.0).amax(-1)

    def check_feasible(self) -> None:
        """Never empty: the radius is checked to be >= 0 when the set is built."""


class AffineEq(ExpressibleSet):
    """{tau : A x_t = b for every selected step t}."""

    def __init__(self, sel: Selection, A: np.ndarray, b: np.ndarray, method: Method = "fast") -> None:
        super().__init__(sel, method)
        self.A, self.b = A, b
        self.pinv = np.linalg.pinv(A)  # (k, m)

    def _project_fast(self, tau: torch.Tensor) -> torch.Tensor:
        x = self._cols(tau).to(torch.float64)
        r = x @ _const(self.A, x).T - _const(self.b, x)
        return self._put(tau, x - r @ _const(self.pinv, x).T)

    def blocks(self) -> list[RowBlock]:
        row, step, col, val = per_step_rows(self.A, self.sel.cols, self.sel.steps)
        S = len(self.sel.steps)
        b = np.tile(self.b, S)
        return [RowBlock(n_rows=b.size, row=row, step=step, col=col, val=val, lo=b, hi=b.copy())]

    def cvxpy_constraints(self, Z: cp.Expression, grid: CvxGrid) -> list[cp.Constraint]:
        return [grid.take(Z, self.sel.steps, self.sel.cols) @ self.A.T == self.b[None, :]]

    def violation(self, tau: torch.Tensor) -> torch.Tensor:
        x = self._cols(tau)
        return (x @ _const(self.A, x).T - _const(self.b, x)).abs().flatten(1).amax(-1)

    def check_feasible(self) -> None:
        """Empty exactly when b is not in the range of A (least-squares residual test)."""
        resid = self.A @ (self.pinv @ self.b) - self.b
        if np.abs(resid).max() > 1e-9 * (1.0 + np.abs(self.b).max()):
            raise DmpcError(f"{self.name}: the constraint set is empty (A x = b has no solution; "
                            f"largest residual {np.abs(resid).max():.3g})")


class RateLimit(ExpressibleSet):
    """{tau : |x_t - x_{t-1}| <= delta elementwise for every selected step t >= 1}."""

    def __init__(self, sel: Selection, delta: np.ndarray, method: Method = "fast") -> None:
        super().__init__(sel, method)
        self.delta = delta
        self.prev = tuple(t - 1 for t in sel.steps)

    def blocks(self) -> list[RowBlock]:
        row, step, col, val = difference_rows(self.sel.cols, self.sel.steps)
        d = np.tile(self.delta, len(self.sel.steps))
        return [RowBlock(n_rows=d.size, row=row, step=step, col=col, val=val, lo=-d, hi=d.copy())]

    def cvxpy_constraints(self, Z: cp.Expression, grid: CvxGrid) -> list[cp.Constraint]:
        diff = grid.take(Z, self.sel.steps, self.sel.cols) - grid.take(Z, self.prev, self.sel.cols)
        return [diff <= self.delta[None, :], diff >= -self.delta[None, :]]

    def violation(self, tau: torch.Tensor) -> torch.Tensor:
        x = tau[..., list(self.sel.cols)]
        diff = x[:, list(self.sel.steps)] - x[:, list(self.prev)]
        return (diff.abs() - _const(self.delta, x)).clamp_min(0.0).flatten(1).amax(-1)

    def check_feasible(self) -> None:
        """Never empty: delta is checked to be >= 0 when the set is built (constant trajectories fit)."""


# -- builders ------------------------------------------------------------------------------------
Elements = list[str | int] | None
_L = TypeVar("_L", "Polytope", "AffineEq")


def _linear(cls: type[_L], sel: Selection, A: list[list[float]], b: list[float], method: Method) -> _L:
    """A set of linear rows (A, b) on a selection, the matrix checked against it."""
    A_arr, b_arr = check_matrix(sel, A, b)
    return cls(sel, A_arr, b_arr, method)


@register_constraint("polytope")
def polytope(ctx: BuildContext, *, field: str, A: list[list[float]], b: list[float], elements: Elements = None,
             steps: list[int] | None = None, method: Literal["fast", "cvxpy"] = "fast") -> Polytope:
    """Linear inequalities A x <= b on the selected elements of a field, at each selected step."""
    return _linear(Polytope, select(ctx, "polytope", field, elements, steps), A, b, method)


@register_constraint("norm_ball")
def norm_ball(ctx: BuildContext, *, field: str, radius: float, center: float | list[float] = 0.0,
              p: float = 2.0, elements: Elements = None, steps: list[int] | None = None,
              method: Literal["fast", "cvxpy"] = "fast") -> NormBall:
    """||x - center||_p <= radius (p = 1, 2 or inf) on the selected elements of a field, at each selected step."""
    sel = select(ctx, "norm_ball", field, elements, steps)
    if p not in (1.0, 2.0) and not (math.isinf(p) and p > 0):
        raise sel.fail(f"p must be 1, 2 or inf, got {p}")
    if not math.isfinite(radius) or radius < 0:
        raise sel.fail(f"radius must be a finite number >= 0, got {radius}")
    c = sel.per_element("center", center)
    assert c is not None
    return NormBall(sel, c, radius, p, method)


@register_constraint("affine_eq")
def affine_eq(ctx: BuildContext, *, field: str, A: list[list[float]], b: list[float], elements: Elements = None,
              steps: list[int] | None = None, method: Literal["fast", "cvxpy"] = "fast") -> AffineEq:
    """Linear equalities A x = b on the selected elements of a field, at each selected step."""
    return _linear(AffineEq, select(ctx, "affine_eq", field, elements, steps), A, b, method)


@register_constraint("rate_limit")
def rate_limit(ctx: BuildContext, *, field: str, delta: float | list[float], elements: Elements = None,
               steps: list[int] | None = None, method: Literal["fast", "cvxpy"] = "fast") -> RateLimit:
    """|x_t - x_{t-1}| <= delta per element (exact projection); steps are the t >= 1 it limits (default all)."""
    if ctx.length < 2:
        raise DmpcError(f"rate_limit '{field}': needs trajectories of at least 2 rows (planner.horizon >= 1), "
                        f"got {ctx.length}")
    sel = select(ctx, "rate_limit", field, elements, steps, first_step=1)
    d = sel.per_element("delta", delta)
    assert d is not None
    if (d < 0).any():
        j = int(np.flatnonzero(d < 0)[0])
        raise sel.fail(f"delta must be >= 0, got {d[j]} at element {sel.names[j]}")
    return RateLimit(sel, d, method)
