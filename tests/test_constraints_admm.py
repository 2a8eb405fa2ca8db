"""The fast path's machinery: the batched ADMM engine, its polish, and the split into components."""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest
import torch

import dmpc.constraints as C
from dmpc.constraints.admm import AdmmSettings, BallRows, BatchedADMM
from dmpc.constraints.cones import ball_norm, project_ball
from dmpc.errors import NonFiniteError
from dmpc.layout import Field, Layout
from dmpc.registry import BuildContext

LAYOUT = Layout((Field("q", 12, "action", tuple(f"j{i}" for i in range(12))), Field("v", 3, "action")))
CTX = BuildContext(layout=LAYOUT, length=12, dt=0.02)
F64 = torch.float64
pytestmark = [pytest.mark.filterwarnings("ignore:The problem includes expressions:UserWarning"),
              pytest.mark.filterwarnings("ignore:Solution may be inaccurate:UserWarning")]



def reference(A: np.ndarray, y: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Exact projections of the rows of y onto {x : lo <= A x <= hi}, one cvxpy problem."""
    X = cp.Variable(y.shape)
    eq = lo == hi
    upper = np.isfinite(hi) & ~eq
    lower = np.isfinite(lo) & ~eq
    cons = []
    for mask, kind in ((eq, "eq"), (upper, "le"), (lower, "ge")):
        if mask.any():
            rows = X @ A[mask].T
            cons.append(rows == hi[mask] if kind == "eq" else rows <= hi[mask] if kind == "le" else rows >= lo[mask])
    cp.Problem(cp.Minimize(cp.sum_squares(X - y)), cons).solve(
        solver=cp.CLARABEL, tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
    return X.value


def test_engine_with_equalities_and_two_sided_rows_matches_cvxpy() -> None:
    rng = np.random.default_rng(1)
    n, N = 6, 40
    A = rng.normal(size=(9, n))
    A /= np.linalg.norm(A, axis=1, keepdims=True)
    lo = np.r_[np.full(2, 0.3), -rng.uniform(0.5, 1, 7)]  # two equality rows, seven two-sided rows
    hi = np.r_[np.full(2, 0.3), rng.uniform(0.5, 1, 7)]
    hi[-1] = np.inf
    y = 2 * rng.normal(size=(N, n))
    eng = BatchedADMM(A, lo == hi)
    x = eng.solve(torch.tensor(y), torch.tensor(lo).expand(N, -1), torch.tensor(hi).expand(N, -1)).numpy()
    assert np.abs(x - reference(A, y, lo, hi)).max() <= 1e-5
    assert eng.info.polished + eng.info.inside + eng.info.converged == N and eng.info.unfinished == 0
    ax = x @ A.T
    assert (ax >= lo - 1e-8).all() and (ax <= hi + 1e-8).all()


def test_engine_ball_rows_match_cvxpy() -> None:
    rng = np.random.default_rng(2)
    n, N = 4, 24
    A = np.vstack([np.eye(n), rng.normal(size=(3, n))])  # rows 0..3: x itself (in an l1 ball); rows 4..6: halfspaces
    A[4:] /= np.linalg.norm(A[4:], axis=1, keepdims=True)
    lo = np.r_[np.full(n, -np.inf), np.full(3, -np.inf)]
    hi = np.r_[np.full(n, np.inf), np.full(3, 0.4)]
    center = np.r_[np.full(n, 0.1), np.zeros(3)]
    radius = np.r_[np.full(n, 1.0), np.zeros(3)]
    eng = BatchedADMM(A, np.zeros(7, bool), [BallRows(rows=np.arange(n)[None, :], p=1.0)])
    y = 2 * rng.normal(size=(N, n))
    ex = lambda a: torch.tensor(a).expand(N, -1)  # noqa: E731
    x = eng.solve(torch.tensor(y), ex(lo), ex(hi), ex(center), ex(radius)).numpy()
    X = cp.Variable((N, n))
    cp.Problem(cp.Minimize(cp.sum_squares(X - y)), [cp.norm(X - 0.1, 1, axis=1) <= 1.0, X @ A[4:].T <= 0.4]).solve(
        solver=cp.CLARABEL, tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
    assert np.abs(x - X.value).max() <= 1e-5


def test_one_variable_components_are_clamped_in_closed_form() -> None:
    A = np.array([[1.0], [-1.0], [1.0]])  # x <= 2, -x <= 1 (x >= -1), 0.5 <= x
    eng = BatchedADMM(A, np.zeros(3, bool))
    lo = torch.tensor([[-np.inf, -np.inf, 0.5]], dtype=F64).expand(5, -1)
    hi = torch.tensor([[2.0, 1.0, np.inf]], dtype=F64).expand(5, -1)
    y = torch.tensor([[-3.0], [0.0], [0.7], [1.9], [5.0]], dtype=F64)
    assert eng.solve(y, lo, hi).flatten().tolist() == [0.5, 0.5, 0.7, 1.9, 2.0]


def test_points_inside_are_returned_unchanged() -> None:
    s = C.polytope(CTX, field="q", A=[[1.0] * 12, [1.0, -1.0] * 6], b=[1.0, 1.0])
    y = 0.05 * torch.rand(8, 12, 15, dtype=F64)
    out = s.project(y)
    assert torch.equal(out, y)
    assert s.fast_projector().engines[0].info.inside == 8 * 12


def test_polish_makes_the_fast_path_exact() -> None:
    rng = np.random.default_rng(3)
    A, b = rng.normal(size=(20, 12)), rng.uniform(0.5, 1.5, 20)
    s = C.polytope(CTX, field="q", A=A.tolist(), b=b.tolist())
    y = 2 * torch.randn(16, 12, 15, dtype=F64, generator=torch.Generator().manual_seed(0))
    fast = s.project_fast(y)
    info = s.fast_projector().engines[0].info
    assert info.polished > 0.9 * 16 * 12 and info.unfinished == 0
    assert float((fast - s.project_cvxpy(y)).abs().max()) <= 1e-5
    # without the polish the residual test alone also gets there, in more iterations
    s2 = C.polytope(CTX, field="q", A=A.tolist(), b=b.tolist())
    s2.settings = AdmmSettings(polish=False)
    slow = s2.project_fast(y)
    assert s2.fast_projector().engines[0].info.iterations > info.iterations
    assert float((slow - fast).abs().max()) <= 1e-6


def test_components_are_split_and_stacked() -> None:
    poly = C.polytope(CTX, field="q", A=[[1.0] * 12], b=[1.0])
    assert [g.entries.shape for g in poly.fast_projector().groups] == [(12, 12)]  # one problem per step
    rate = C.rate_limit(CTX, field="q", elements=["j1", "j2", "j5"], delta=[0.1, 0.2, 0.3])
    groups = rate.fast_projector().groups
    assert [g.entries.shape for g in groups] == [(3, 12)]  # one time series per element, bounds differ
    assert np.allclose(groups[0].hi[:, 0] * np.sqrt(2), [0.1, 0.2, 0.3])  # rows x_t - x_t-1 have norm sqrt 2
    # a box on a few steps next to a polytope at every step: two kinds of per-step problems
    inter = C.Intersection([poly, C.box(CTX, field="q", low=-1.0, steps=[0, 1])])
    assert sorted(g.entries.shape for g in inter.fast_projector().groups) == [(2, 12), (10, 12)]
    # a box rate limit couples the steps of each element with every other element through the polytope
    inter = C.Intersection([poly, C.box(CTX, field="q", rate=0.1)])
    assert [g.entries.shape for g in inter.fast_projector().groups] == [(1, 144)]


def test_non_finite_input_is_refused() -> None:
    s = C.polytope(CTX, field="q", A=[[1.0] * 12], b=[1.0])
    y = torch.zeros(2, 12, 15, dtype=F64)
    y[1, 3, 0] = float("nan")
    with pytest.raises(NonFiniteError, match="NaN"):
        s.project(y)
    with pytest.raises(NonFiniteError, match="NaN"):
        s.project_cvxpy(y)


@pytest.mark.parametrize("p", [1.0, 2.0, float("inf")])
def test_ball_projections_are_exact(p: float) -> None:
    g = torch.Generator().manual_seed(int(p) if np.isfinite(p) else 9)
    v = 3 * torch.randn(64, 7, dtype=F64, generator=g)
    r = torch.rand(64, dtype=F64, generator=g) + 0.1
    w = project_ball(v, r, p)
    assert (ball_norm(w, p) <= r + 1e-12).all()
    X = cp.Variable((64, 7))
    cp.Problem(cp.Minimize(cp.sum_squares(X - v.numpy())), [cp.norm(X, p, axis=1) <= r.numpy()]).solve(
        solver=cp.CLARABEL, tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
    assert np.abs(w.numpy() - X.value).max() <= 1e-5
    inside = v / (ball_norm(v, p)[:, None] / r[:, None] * 2)  # strictly inside: unchanged
    assert torch.equal(project_ball(inside, r, p), inside)
    assert torch.equal(project_ball(v, torch.zeros(64, dtype=F64), p), torch.zeros_like(v))
