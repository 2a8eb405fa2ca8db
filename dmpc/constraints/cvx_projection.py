"""The exact path: one cvxpy problem projects all B candidates at once; plus cvxpy emptiness checks.

The problem is ``minimize ||D||_F^2 subject to <every member's constraints on Y + D>``, where Y is a
cvxpy Parameter holding the columns the members read, for all candidates and steps stacked as
(B * H, k) rows (row ``b * H + t`` is step t of candidate b), and the projection is ``Y + D``.
Solving for the displacement D rather than the point keeps the objective at the size of the squared
distance (Clarabel's gap tolerance is relative to it), which measurably tightens the solution. The
problem is DPP, so it is compiled once per batch size B and cached; each call writes Y and solves
once with Clarabel (interior point; gap tolerance 1e-14, feasibility 1e-12, at most 50 iterations,
"almost solved" accepted). Measured against exact solutions, the result is usually within 1e-7 of
the true projection, and within about 5e-5 in degenerate problems (e.g. a rate-limited chain with
every limit active, whose cost is nearly flat along one direction: an interior-point gap of g leaves
an error of about sqrt(g)). Members say what they require through ``cvxpy_constraints``, reading the
trajectory expression through a :class:`CvxGrid`.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import cvxpy as cp
import numpy as np
import torch

from dmpc.errors import DmpcError

CLARABEL_OPTS: dict[str, Any] = {"tol_gap_abs": 1e-14, "tol_gap_rel": 1e-14, "tol_feas": 1e-12,
                                 "tol_ktratio": 1e-10, "max_iter": 50}
SOLVED = (cp.OPTIMAL, cp.OPTIMAL_INACCURATE)
EMPTY = (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE)


@dataclass(frozen=True)
class CvxGrid:
    """How the stacked (B * H, k) variable maps to candidates, steps and layout columns."""

    batch: int
    horizon: int
    cols: tuple[int, ...]  # layout column of each variable column

    def rows(self, steps: Sequence[int]) -> np.ndarray:
        """Row indices of ``steps`` for every candidate, candidate-major."""
        return (np.arange(self.batch)[:, None] * self.horizon + np.asarray(steps)[None, :]).ravel()

    def take(self, Z: cp.Expression, steps: Sequence[int], cols: Sequence[int]) -> cp.Expression:
        """(B * len(steps), len(cols)): the given layout columns at the given steps."""
        pos = [self.cols.index(c) for c in cols]
        rows = self.rows(steps)
        out = Z if len(rows) == Z.shape[0] else Z[rows, :]
        if pos == list(range(len(self.cols))):
            return out
        if pos == list(range(pos[0], pos[0] + len(pos))):
            return out[:, pos[0]:pos[0] + len(pos)]
        return out[:, pos]


class CvxExpressible(Protocol):
    """What the cvxpy path needs from a set: its label, the columns it reads, and its constraints."""

    name: str

    @property
    def columns(self) -> tuple[int, ...]: ...

    def cvxpy_constraints(self, Z: cp.Expression, grid: CvxGrid) -> list[cp.Constraint]: ...


def union_columns(members: Sequence[CvxExpressible]) -> tuple[int, ...]:
    return tuple(sorted({c for m in members for c in m.columns}))


class CvxpyProjector:
    """Exact Euclidean projection onto the intersection of ``members`` (one stacked solve per call)."""

    def __init__(self, members: Sequence[CvxExpressible], horizon: int, label: str) -> None:
        self.members = list(members)
        self.horizon = horizon
        self.label = label
        self.cols = union_columns(self.members)
        self._problems: dict[int, tuple[cp.Problem, cp.Parameter, cp.Variable]] = {}
        self.last_objective: float = float("nan")  # squared distance moved, summed over the batch

    def problem(self, batch: int) -> tuple[cp.Problem, cp.Parameter, cp.Variable]:
        """(problem, Y, D) for ``batch`` candidates, built and compiled on first use."""
        if batch not in self._problems:
            grid = CvxGrid(batch, self.horizon, self.cols)
            shape = (batch * self.horizon, len(self.cols))
            D = cp.Variable(shape)
            Y = cp.Parameter(shape)
            Z = Y + D
            cons = [c for m in self.members for c in m.cvxpy_constraints(Z, grid)]
            prob = cp.Problem(cp.Minimize(cp.sum_squares(D)), cons)
            assert prob.is_dpp(), "projection problem must be DPP"
            self._problems[batch] = (prob, Y, D)
        return self._problems[batch]

    def project(self, tau: torch.Tensor) -> torch.Tensor:
        B, H, _ = tau.shape
        prob, Y, D = self.problem(B)
        cols = list(self.cols)
        y = tau.detach()[..., cols].to(torch.float64).cpu().numpy().reshape(B * H, len(cols))
        if not np.isfinite(y).all():
            raise ValueError(f"{self.label}: cannot project a trajectory with NaN/inf entries")
        Y.value = y
        with warnings.catch_warnings():  # "solution may be inaccurate": AlmostSolved at 1e-12 is fine
            warnings.simplefilter("ignore", UserWarning)
            try:
                prob.solve(solver=cp.CLARABEL, **CLARABEL_OPTS)
            except cp.SolverError as exc:
                raise DmpcError(f"{self.label}: cvxpy projection failed: {exc}") from None
        if prob.status not in SOLVED or D.value is None:
            raise DmpcError(f"{self.label}: cvxpy projection failed (status {prob.status})")
        self.last_objective = float(prob.value)
        out = tau.detach().clone()
        z = torch.as_tensor((y + D.value).reshape(B, H, len(cols)), dtype=tau.dtype, device=tau.device)
        out[..., cols] = z
        return out


def check_nonempty(members: Sequence[CvxExpressible], horizon: int, label: str,
                   empty: str = "the constraint set is empty (no trajectory satisfies it)") -> None:
    """Raise DmpcError naming ``label`` when the members have no common trajectory (cvxpy feasibility)."""
    if not members:
        return
    cols = union_columns(members)
    grid = CvxGrid(1, horizon, cols)
    Z = cp.Variable((horizon, len(cols)))
    cons = [c for m in members for c in m.cvxpy_constraints(Z, grid)]
    prob = cp.Problem(cp.Minimize(0), cons)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            prob.solve(solver=cp.CLARABEL)
    except cp.SolverError as exc:
        raise DmpcError(f"{label}: could not decide whether the set is empty: {exc}") from None
    if prob.status in EMPTY:
        raise DmpcError(f"{label}: {empty}")
    if prob.status not in SOLVED:
        raise DmpcError(f"{label}: could not decide whether the set is empty (cvxpy status {prob.status})")
