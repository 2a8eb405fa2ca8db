"""The exact path: one cvxpy problem projects the candidates at once; plus cvxpy emptiness checks.

The problem is ``minimize ||D||_F^2 subject to <every member's constraints on Y + S D>``, where Y is
a cvxpy Parameter holding the columns the members read, for the candidates and steps stacked as
(b * L, k) rows (row ``i * L + t`` is step t of the i-th candidate solved), S is a scalar scale and
the projection is ``Y + S D``. With S = 1 for candidates well outside the set and S = their largest
violation for those barely outside it (a boundary point nudged by the sampler), each is solved at
the size of its own displacement rather than at the solvers' absolute tolerance: an interior-point
gap g otherwise leaves an error of about sqrt(g) (measured: 1e-4 for a candidate 2e-11 outside a
polytope-and-ball set, 4e-12 zoomed). The problem is DPP, compiled once per batch size and solver
and cached. Members say what they require through ``cvxpy_constraints``, reading the trajectory
expression through a :class:`CvxGrid`.

Each call:

1. returns the candidates that already satisfy every member (violation <= :data:`INSIDE_TOL`
   (1 + max |y|)) as they are: they are their own projection, and a point on the boundary is exactly
   the degenerate problem interior-point solvers stall on ("InsufficientProgress");
2. solves the others in two groups, those violating by at most :data:`NEAR` (1 + max |y|) and the
   rest, each padded by repeating one of its candidates to the next power of two (so at most
   log2(B) + 1 problem sizes are ever compiled), trying in turn :data:`ATTEMPTS`: Clarabel with
   tight tolerances (gap 1e-14, feasibility 1e-12, 50 iterations), OSQP with polishing (an exact
   active-set solve; only for problems without second-order cones), Clarabel with its default
   tolerances and 500 iterations, SCS at 1e-9. The first that reports a solution is taken;
   ``stats`` counts which attempt solved each group (``stats["inside"]`` the calls with nothing to
   solve, ``stats["failed"]`` the groups no attempt solved, which raise :class:`DmpcError`).

Measured over outside, boundary and inside points against exact references (closed forms, the
chain DP of :mod:`dmpc.constraints.chain`, KKT-checked polished solves, a multiplier bisection for
polytope and ball; ``tests/test_constraints_cvxpy.py`` enforces both): no failure on a feasible set,
and within :data:`ACCURACY` (relative to 1 + max |y|) of the true projection, typically 1e-7 (the
worst seen, 1e-6 relative, on a polytope-and-ball set far outside).
"""

from __future__ import annotations

import warnings
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import cvxpy as cp
import numpy as np
import torch

from dmpc.errors import DmpcError, NonFiniteError

CLARABEL_OPTS: dict[str, Any] = {"tol_gap_abs": 1e-14, "tol_gap_rel": 1e-14, "tol_feas": 1e-12,
                                 "tol_ktratio": 1e-10, "max_iter": 50}
SOLVED = (cp.OPTIMAL, cp.OPTIMAL_INACCURATE)
EMPTY = (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE)
ACCURACY = 1e-5  # max |cvxpy - exact| / (1 + max |y|), measured (see the module docstring)
INSIDE_TOL = 1e-12  # a candidate violating no constraint by more than this (x (1 + max |y|)) is returned as is
NEAR = 1e-3  # candidates violating by at most this (x (1 + max |y|)) are solved apart, zoomed in


@dataclass(frozen=True)
class Attempt:
    """One solver configuration of the fallback chain."""

    label: str
    solver: str
    options: dict[str, Any] = field(default_factory=dict)
    qp_only: bool = False  # skip problems with cones OSQP cannot take


Compiled = tuple[cp.Problem, cp.Parameter, cp.Parameter, cp.Variable]  # (problem, Y, S, D)
ATTEMPTS: tuple[Attempt, ...] = (
    Attempt("clarabel", cp.CLARABEL, CLARABEL_OPTS),
    Attempt("osqp", cp.OSQP, {"eps_abs": 1e-10, "eps_rel": 1e-10, "polishing": True, "max_iter": 200_000},
            qp_only=True),
    Attempt("clarabel-default", cp.CLARABEL, {"max_iter": 500}),
    Attempt("scs", cp.SCS, {"eps_abs": 1e-9, "eps_rel": 1e-9, "max_iters": 200_000}),
)


@dataclass(frozen=True)
class CvxGrid:
    """How the stacked (B * L, k) variable maps to candidates, steps and layout columns."""

    batch: int
    length: int
    cols: tuple[int, ...]  # layout column of each variable column

    def rows(self, steps: Sequence[int]) -> np.ndarray:
        """Row indices of ``steps`` for every candidate, candidate-major."""
        return (np.arange(self.batch)[:, None] * self.length + np.asarray(steps)[None, :]).ravel()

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

    def __init__(self, members: Sequence[CvxExpressible], length: int, label: str,
                 attempts: Sequence[Attempt] = ATTEMPTS) -> None:
        self.members = list(members)
        self.length = length
        self.label = label
        self.attempts = tuple(attempts)
        self.cols = union_columns(self.members)
        self._problems: dict[tuple[int, str], Compiled] = {}
        self.last_objective: float = float("nan")  # squared distance moved, summed over the batch
        self.stats: Counter[str] = Counter()  # which attempt solved each group; "inside", "failed"

    def problem(self, batch: int, solver: str = cp.CLARABEL) -> Compiled:
        """(problem, Y, S, D) for ``batch`` candidates; one instance per solver keeps each one's compiled cache."""
        key = (batch, solver)
        if key not in self._problems:
            grid = CvxGrid(batch, self.length, self.cols)
            shape = (batch * self.length, len(self.cols))
            D = cp.Variable(shape)  # the displacement in units of the scale S
            Y = cp.Parameter(shape)
            S = cp.Parameter(nonneg=True)
            Z = Y + S * D
            cons = [c for m in self.members for c in m.cvxpy_constraints(Z, grid)]
            prob = cp.Problem(cp.Minimize(cp.sum_squares(D)), cons)
            assert prob.is_dpp(), "projection problem must be DPP"
            self._problems[key] = (prob, Y, S, D)
        return self._problems[key]

    def project(self, tau: torch.Tensor) -> torch.Tensor:
        B, L, _ = tau.shape
        cols = list(self.cols)
        tau = tau.detach()
        if not bool(torch.isfinite(tau).all()):
            raise NonFiniteError(f"{self.label}: cannot project a trajectory with NaN/inf entries")
        y = tau[..., cols].to(torch.float64).cpu().numpy()  # (B, L, k)
        out = tau.clone()
        viol = torch.stack([m.violation(tau) for m in self.members], 0).amax(0)  # type: ignore[attr-defined]
        viol_np = viol.cpu().numpy()
        y_scale = 1.0 + float(np.abs(y).max())
        todo = np.flatnonzero(viol_np > INSIDE_TOL * y_scale)
        if todo.size == 0:
            self.stats["inside"] += 1
            self.last_objective = 0.0
            return out
        solved = out[torch.as_tensor(todo, device=tau.device)]
        self.last_objective = 0.0
        near = viol_np[todo] <= NEAR * y_scale
        for group in (todo[near], todo[~near]):  # barely outside, and the rest
            if group.size == 0:
                continue
            size = min(B, 1 << int(np.ceil(np.log2(group.size))))
            rows = np.concatenate([group, np.full(size - group.size, group[0])])
            scale = min(1.0, float(viol_np[group].max()))
            d = self._solve(size, y[rows].reshape(size * L, len(cols)), scale).reshape(size, L, len(cols))
            d = d[:group.size]
            self.last_objective += float((d ** 2).sum())
            pos = torch.as_tensor(np.searchsorted(todo, group), device=tau.device)
            part = solved[pos]
            part[..., cols] = torch.as_tensor(y[group] + d, dtype=tau.dtype, device=tau.device)
            solved[pos] = part
        out[torch.as_tensor(todo, device=tau.device)] = solved
        return out

    def _solve(self, size: int, y: np.ndarray, scale: float) -> np.ndarray:
        """The displacement of the stacked points ``y``: the first attempt of the chain that reports a solution."""
        errors = []
        for att in self.attempts:
            prob, Y, S, D = self.problem(size, att.solver)
            if att.qp_only and not prob.is_qp():
                continue
            Y.value, S.value = y, scale
            with warnings.catch_warnings():  # "solution may be inaccurate" is judged by the status below
                warnings.simplefilter("ignore", UserWarning)
                try:
                    prob.solve(solver=att.solver, **att.options)
                except (cp.SolverError, ValueError, ArithmeticError) as exc:
                    errors.append(f"{att.label}: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}")
                    continue
            if prob.status in SOLVED and D.value is not None and np.isfinite(D.value).all():
                self.stats[att.label] += 1
                return scale * np.asarray(D.value)
            errors.append(f"{att.label}: status {prob.status}")
        self.stats["failed"] += 1
        raise DmpcError(f"{self.label}: cvxpy projection failed ({'; '.join(errors)})")


def check_nonempty(members: Sequence[CvxExpressible], length: int, label: str,
                   empty: str = "the constraint set is empty (no trajectory satisfies it)") -> None:
    """Raise DmpcError naming ``label`` when the members have no common trajectory (cvxpy feasibility)."""
    if not members:
        return
    cols = union_columns(members)
    grid = CvxGrid(1, length, cols)
    Z = cp.Variable((length, len(cols)))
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
