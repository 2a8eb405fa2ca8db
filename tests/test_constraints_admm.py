"""The fast path's machinery: the batched ADMM and its polish, the polytope solver, the split into components."""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest
import torch

import dmpc.constraints as C
from dmpc.constraints.admm import AdmmSettings, BallRows, BatchedADMM
from dmpc.constraints.cones import ball_norm, project_ball
from dmpc.constraints.fast_projection import FastProjector
from dmpc.constraints.polytope_qp import PolytopeQP, PolytopeSettings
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


def admm_only(s: C.Polytope, settings: AdmmSettings | None = None) -> FastProjector:
    """The set's rows with every component through the batched ADMM (a polytope's fast path uses PolytopeQP)."""
    return FastProjector(s.blocks(), s.length, s.dim, settings, structured=False)


def test_points_inside_are_returned_unchanged() -> None:
    s = C.polytope(CTX, field="q", A=[[1.0] * 12, [1.0, -1.0] * 6], b=[1.0, 1.0])
    y = 0.05 * torch.rand(8, 12, 15, dtype=F64)
    assert torch.equal(s.project(y), y)
    assert s.fast_projector().polytopes[0].info.inside == 8 * 12
    admm = admm_only(s)
    assert torch.equal(admm.project(y), y)
    assert admm.engines[0].info.inside == 8 * 12


def test_polish_makes_the_fast_path_exact() -> None:
    rng = np.random.default_rng(3)
    A, b = rng.normal(size=(20, 12)), rng.uniform(0.5, 1.5, 20)
    s = C.polytope(CTX, field="q", A=A.tolist(), b=b.tolist())
    y = 2 * torch.randn(16, 12, 15, dtype=F64, generator=torch.Generator().manual_seed(0))
    admm = admm_only(s)
    fast = admm.project(y)
    info = admm.engines[0].info
    assert info.polished > 0.9 * 16 * 12 and info.unfinished == 0
    assert float((fast - s.project_cvxpy(y)).abs().max()) <= 1e-5
    # without the polish the residual test alone also gets there, in more iterations
    admm2 = admm_only(s, AdmmSettings(polish=False))
    slow = admm2.project(y)
    assert admm2.engines[0].info.iterations > info.iterations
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


# -- the polytope solver: interior-point guess, exact active-set solve, certificate --------------
def unit_rows(A: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    norms = np.linalg.norm(A, axis=1)
    return A / norms[:, None], b / norms


def qp_solve(A: np.ndarray, b: np.ndarray, y: np.ndarray, settings: PolytopeSettings | None = None
             ) -> tuple[np.ndarray, np.ndarray, PolytopeQP]:
    qp = PolytopeQP(A, settings)
    x, ok = qp.solve(torch.tensor(y), torch.tensor(b).expand(y.shape[0], -1))
    return x.numpy(), ok.numpy(), qp


COMPILED = [True, False]  # the CPU's compiled active-set method first, or the torch programme alone


@pytest.mark.parametrize("compiled", COMPILED)
@pytest.mark.parametrize(("m", "n", "seed"), [(30, 12, 0), (8, 3, 1), (40, 6, 2)])
def test_polytope_qp_matches_cvxpy_on_random_polytopes(m: int, n: int, seed: int, compiled: bool) -> None:
    rng = np.random.default_rng(seed)
    A, b = unit_rows(rng.normal(size=(m, n)), rng.uniform(0.2, 1.5, m))  # b > 0: the origin is inside
    outside = 2 * rng.normal(size=(48, n))
    inside = 0.01 * rng.normal(size=(8, n))
    on = reference(A, outside[:8], np.full(m, -np.inf), b)  # points on the boundary
    y = np.vstack([outside, inside, on])
    x, ok, qp = qp_solve(A, b, y, PolytopeSettings(compiled=compiled))
    assert ok.all() and qp.info.uncertified == 0
    assert len(qp.info.certified) == 1 if compiled else qp.info.certified  # compiled: one pass certifies all
    assert qp.info.inside >= 8 and sum(qp.info.certified) == y.shape[0] - qp.info.inside
    ref = reference(A, y, np.full(m, -np.inf), b)
    assert np.abs(x - ref).max() <= 1e-5  # the reference's own accuracy (cvx_projection.ACCURACY)
    # feasible, and at least as near to y as the reference's point (to round-off): the projection
    assert (x @ A.T - b).max() <= 1e-9
    assert (np.linalg.norm(x - y, axis=1) <= np.linalg.norm(ref - y, axis=1) + 1e-9).all()
    assert np.array_equal(x[48:56], inside)  # inside: returned unchanged


def test_compiled_polytope_equals_the_torch_programme() -> None:
    """Random polytopes of every size up to 40 x 13, some with duplicated and opposite rows: the compiled
    active-set method certifies every point and agrees with the torch programme within the certificate."""
    rng = np.random.default_rng(12)
    for trial in range(30):
        m, n = int(rng.integers(1, 41)), int(rng.integers(1, 14))
        A = rng.normal(size=(m, n))
        if trial % 3 == 0 and m > 3:
            A[1], A[2] = A[0], -A[0]
        A, b = unit_rows(A, rng.uniform(0.2, 1.5, m))
        y = 10 ** rng.uniform(-1, 1) * rng.normal(size=(32, n))
        x, ok, qp = qp_solve(A, b, y)
        assert ok.all() and len(qp.info.certified) == 1, trial  # certified by the compiled pass alone
        ref, ok_ref, _ = qp_solve(A, b, y, PolytopeSettings(compiled=False))
        tol = 1e-8 * (1 + np.abs(y).max())
        assert np.abs(x[ok_ref] - ref[ok_ref]).max(initial=0.0) <= tol, trial
        assert (x @ A.T - b).max() <= tol


@pytest.mark.parametrize("compiled", COMPILED)
def test_polytope_qp_degenerate_active_sets(compiled: bool) -> None:
    def qp_solve(A: np.ndarray, b: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, PolytopeQP]:
        return globals()["qp_solve"](A, b, y, PolytopeSettings(compiled=compiled))

    # three rows through the vertex (1, 1) in 2-D: more active rows than dimensions, multipliers not unique
    A, b = unit_rows(np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]), np.array([1.0, 1.0, 2.0]))
    y = np.array([[3.0, 3.0], [3.0, 1.5], [5.0, 1.0], [2.0, 2.0 + 1e-7], [0.5, 0.5]])
    x, ok, _ = qp_solve(A, b, y)
    assert ok.all()
    assert np.abs(x - [[1, 1], [1, 1], [1, 1], [1, 1], [0.5, 0.5]]).max() <= 1e-10
    # duplicated rows and a multiple of a row (the same after unit scaling) with the same bound
    A, b = unit_rows(np.array([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0], [2.0, 0.0]]), np.array([1.0, 1.0, 1.0, 2.0]))
    x, ok, _ = qp_solve(A, b, np.array([[3.0, 3.0], [3.0, 0.0], [0.0, -4.0]]))
    assert ok.all()
    assert np.abs(x - [[1, 1], [1, 0], [0, -4]]).max() <= 1e-10
    # a pyramid: four faces through the apex (0, 0, 1) in 3-D
    A, b = unit_rows(np.array([[1.0, 0, 1], [-1, 0, 1], [0, 1, 1], [0, -1, 1]]), np.ones(4))
    y = np.array([[0.0, 0.0, 5.0], [0.1, 0.0, 3.0], [0.0, 0.0, 1.0 + 1e-7], [3.0, 0.0, 0.0], [0.3, -0.2, 4.0]])
    x, ok, _ = qp_solve(A, b, y)
    assert ok.all()
    assert np.abs(x - reference(A, y, np.full(4, -np.inf), b)).max() <= 1e-5
    assert np.abs(x[:3] - [0, 0, 1]).max() <= 1e-10 and np.abs(x[3] - [2, 0, -1]).max() <= 1e-10


@pytest.mark.parametrize("compiled", COMPILED)
def test_polytope_qp_reports_what_it_cannot_certify(compiled: bool) -> None:
    rng = np.random.default_rng(4)
    A, b = unit_rows(rng.normal(size=(30, 12)), rng.uniform(0.5, 1.5, 30))
    y = 2 * rng.normal(size=(64, 12))
    # three interior-point steps: a poor guess; three active-set steps: too few for ~9 active rows
    x, ok, qp = qp_solve(A, b, y, PolytopeSettings(schedule=(3,), rounds=1, compiled=compiled, max_steps=3))
    assert 0 < qp.info.uncertified == int((~ok).sum())
    assert sum(qp.info.certified) == int(ok.sum()) - qp.info.inside
    assert len(qp.info.certified) == 2 if compiled else 1  # compiled, then the torch programme for the rest
    assert np.array_equal(x[~ok], y[~ok])  # uncertified: returned as they came
    assert np.abs(x[ok] - reference(A, y[ok], np.full(30, -np.inf), b)).max() <= 1e-5


def test_uncertified_polytope_instances_fall_back_to_the_admm() -> None:
    rng = np.random.default_rng(5)
    A, b = rng.normal(size=(30, 12)), rng.uniform(0.5, 1.5, 30)
    s = C.polytope(CTX, field="q", A=A.tolist(), b=b.tolist())
    proj = s.fast_projector()
    proj.polytopes[0].settings = PolytopeSettings(schedule=(1,), rounds=1, max_steps=2)
    y = 2 * torch.randn(4, 12, 15, dtype=F64, generator=torch.Generator().manual_seed(1))
    fast = s.project_fast(y)
    qp_info, admm_info = proj.polytopes[0].info, proj.engines[0].info
    assert qp_info.uncertified > 0
    assert admm_info.polished + admm_info.converged + admm_info.inside == qp_info.uncertified
    assert float((fast - s.project_cvxpy(y)).abs().max()) <= 1e-5
    assert float(s.violation(fast).max()) <= 1e-9


def test_polytope_fast_path_handles_duplicate_and_degenerate_rows() -> None:
    # on j0..j2: a pyramid whose four faces meet at the apex (0, 0, 1), a duplicate of a face, a multiple of it
    # with a looser bound, and a floor; points above the apex project onto it (four rows active, three entries)
    A = [[1.0, 0.0, 1.0], [-1.0, 0.0, 1.0], [0.0, 1.0, 1.0], [0.0, -1.0, 1.0], [1.0, 0.0, 1.0], [3.0, 0.0, 3.0],
         [0.0, 0.0, -1.0]]
    b = [1.0, 1.0, 1.0, 1.0, 1.0, 3.6, 2.0]
    s = C.polytope(CTX, field="q", elements=["j0", "j1", "j2"], A=A, b=b)
    assert [qp.m for qp in s.fast_projector().polytopes] == [5]  # the duplicate and the multiple merged
    g = torch.Generator().manual_seed(2)
    y = 2 * torch.randn(8, 12, 15, dtype=F64, generator=g)
    y[:4, :, 2] = 3.0 + torch.rand(4, 12, dtype=F64, generator=g)  # above the apex
    y[:4, :, :2] *= 0.1
    fast = s.project_fast(y)
    assert s.fast_projector().polytopes[0].info.uncertified == 0
    assert float((fast - s.project_cvxpy(y)).abs().max()) <= 1e-5
    assert float(s.violation(fast).max()) <= 1e-10
    # in the apex's normal cone {|u| + |v| <= w - 1}: exactly the apex
    at_apex = y[..., 0].abs() + y[..., 1].abs() <= y[..., 2] - 1.0
    assert int(at_apex.sum()) >= 40
    apex = torch.tensor([0.0, 0.0, 1.0], dtype=F64)
    assert float((fast[..., :3][at_apex] - apex).abs().max()) <= 1e-10
    assert torch.equal(fast[..., 3:], y[..., 3:])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("device", ["cpu"] + (["cuda"] if torch.cuda.is_available() else []))
def test_polytope_fast_path_keeps_dtype_and_device(dtype: torch.dtype, device: str) -> None:
    rng = np.random.default_rng(6)
    A, b = rng.normal(size=(30, 12)), rng.uniform(0.5, 1.5, 30)
    s = C.polytope(BuildContext(layout=LAYOUT, length=12, dt=0.02, device=device), field="q", A=A.tolist(),
                   b=b.tolist())
    y = (2 * torch.randn(4, 12, 15, dtype=F64, generator=torch.Generator().manual_seed(3))).to(device, dtype)
    out = s.project(y)
    assert out.dtype == dtype and out.device == y.device
    assert torch.equal(out, s.project(y.double()).to(dtype))  # computed in float64 either way
    assert float((out.double().cpu() - s.project_cvxpy(y.double().cpu())).abs().max()) <= 1e-5


# -- a polytope and a 2-ball on the same entries: the polytope's projection along the ball's multiplier --
def clarabel_ball(A: np.ndarray, b: np.ndarray, c: np.ndarray, R: float, y: np.ndarray) -> np.ndarray:
    X = cp.Variable(y.shape)
    cons = [b[None, :] >= X @ A.T, cp.norm(X - c[None, :], 2, axis=1) <= R]
    prob = cp.Problem(cp.Minimize(cp.sum_squares(X - y)), cons)
    try:
        prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
    except cp.SolverError:  # the tight tolerances fail on some instances: Clarabel's defaults
        prob.solve(solver=cp.CLARABEL)
    return X.value


@pytest.mark.filterwarnings("ignore:Solution may be inaccurate:UserWarning")
def test_polytope_and_ball_match_clarabel() -> None:
    """Random polytopes up to 30 x 12 with a ball of random radius: every point certified, feasible to 1e-9,
    within 1e-5 of Clarabel and no farther from y than Clarabel's point (to round-off)."""
    rng = np.random.default_rng(31)
    for trial in range(12):
        m, n = int(rng.integers(1, 31)), int(rng.integers(2, 13))
        A, b = unit_rows(rng.normal(size=(m, n)), rng.uniform(0.2, 1.5, m))
        c, R = 0.05 * rng.normal(size=n), float(rng.uniform(0.3, 2.0))
        y = np.vstack([10 ** rng.uniform(-0.5, 1) * rng.normal(size=(20, n)), 0.01 * rng.normal(size=(2, n))])
        qp = PolytopeQP(A)
        x, ok = qp.solve_ball(*(torch.tensor(a) for a in (y, np.tile(b, (22, 1)), np.tile(c, (22, 1)),
                                                          np.full((22, 1), R))))
        x = x.numpy()
        assert ok.all(), trial
        assert (x @ A.T - b).max() <= 1e-9 and (np.linalg.norm(x - c, axis=1) - R).max() <= 1e-9
        ref = clarabel_ball(A, b, c, R, y)
        assert np.abs(x - ref).max() <= 1e-4, trial  # Clarabel reports itself inaccurate on a few of these
        assert (np.linalg.norm(x - y, axis=1) <= np.linalg.norm(ref - y, axis=1) + 1e-9).all(), trial
        assert np.array_equal(x[20:], y[20:])  # inside both: unchanged


def test_polytope_and_ball_special_cases() -> None:
    # the ball inactive (the polytope's projection is inside it), the polytope inactive (the ball's
    # projection is in the polytope), both active at a vertex of the two
    A, b = unit_rows(np.array([[1.0, 0.0], [0.0, 1.0]]), np.array([1.0, 1.0]))
    qp = PolytopeQP(A)
    y = np.array([[3.0, 0.0], [-3.0, -4.0], [3.0, 3.0], [0.5, 0.5]])
    x, ok = qp.solve_ball(torch.tensor(y), torch.tensor(np.tile(b, (4, 1))), torch.zeros(4, 2, dtype=F64),
                          torch.full((4, 1), 2.0, dtype=F64))
    assert ok.all()
    expect = [[1.0, 0.0], [-1.2, -1.6], [1.0, 1.0], [0.5, 0.5]]
    assert np.abs(x.numpy() - expect).max() <= 1e-12
    # not on the CPU's compiled path: everything uncertified, for the caller's ADMM
    args = (torch.tensor(y), torch.tensor(np.tile(b, (4, 1))), torch.zeros(4, 2, dtype=F64),
            torch.full((4, 1), 2.0, dtype=F64))
    x, ok = PolytopeQP(A, PolytopeSettings(compiled=False)).solve_ball(*args)
    assert not ok.any() and torch.equal(x, torch.tensor(y))


def test_fast_projector_takes_the_polytope_ball_solver_only_for_a_ball_on_all_entries() -> None:
    from dmpc.constraints.fast_projection import _AdmmGroup, _PolytopeBallGroup

    rng = np.random.default_rng(8)
    A, b = rng.normal(size=(20, 12)), rng.uniform(0.5, 1.5, 20)
    poly = C.polytope(CTX, field="q", A=A.tolist(), b=b.tolist())
    full = C.Intersection([poly, C.norm_ball(CTX, field="q", radius=1.2, center=0.05)])
    part = C.Intersection([poly, C.norm_ball(CTX, field="q", elements=["j0", "j1", "j2"], radius=0.5)])
    y = 2 * torch.randn(3, 12, 15, dtype=F64, generator=torch.Generator().manual_seed(4))
    for s, kind in ((full, _PolytopeBallGroup), (part, _AdmmGroup)):
        groups = s.fast_projector().groups
        assert [type(g) for g in groups] == [kind]
        fast = s.project_fast(y)
        assert float((fast - s.project_cvxpy(y)).abs().max()) <= 2e-5
        assert float(s.violation(fast).max()) <= 1e-8 * (1 + float(y.abs().max()))  # rows of norm ~3.5
    # uncertified instances (a step budget too small) go to the ADMM and still come out exact
    qp = full.fast_projector().groups[0].qp
    qp.settings = PolytopeSettings(max_steps=1)
    fast = full.project_fast(y)
    assert qp.info.uncertified > 0
    assert float((fast - full.project_cvxpy(y)).abs().max()) <= 2e-5


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("ball", [False, True])
def test_polytope_kernels_on_trajectories_equal_the_gathered_path(dtype: torch.dtype, ball: bool) -> None:
    """The compiled kernels that read the entries from the trajectories and write the projections back
    (``project_into``) give the bits of the path that gathers the entries in torch, casts, solves and
    scatters; a non-contiguous batch too; a point they cannot certify sends the group to that path."""
    from dmpc.constraints.fast_projection import _PolytopeGroup

    rng = np.random.default_rng(9)
    A, b = rng.normal(size=(30, 12)), rng.uniform(0.5, 1.5, 30)
    s: C.ConstraintSet = C.polytope(CTX, field="q", A=A.tolist(), b=b.tolist())
    if ball:
        s = C.Intersection([s, C.norm_ball(CTX, field="q", radius=1.2, center=0.05)])
    proj = s.fast_projector()
    (group,) = proj.groups
    assert isinstance(group, _PolytopeGroup)
    y = (2 * torch.randn(6, 12, 15, dtype=F64, generator=torch.Generator().manual_seed(5))).to(dtype)
    y[0] = s.project(y[0:1])[0]  # one candidate already in the set
    taken: list[bool] = []
    into = type(group).project_into

    def spy(self: _PolytopeGroup, flat: torch.Tensor, out: torch.Tensor) -> bool:
        taken.append(into(self, flat, out))
        return taken[-1]

    def gathered(self: _PolytopeGroup, flat: torch.Tensor, out: torch.Tensor) -> bool:
        return False

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(type(group), "project_into", spy)
        fused = proj.project(y)
        strided = proj.project(y.transpose(0, 1).contiguous().transpose(0, 1)[::2])
        mp.setattr(type(group), "project_into", gathered)
        ref = proj.project(y)
        ref_strided = proj.project(y[::2])
    assert taken == [True, True]
    assert fused.dtype == dtype and torch.equal(fused, ref) and torch.equal(strided, ref_strided)
    assert proj.polytopes[0].info.uncertified == 0
    if dtype == F64:
        assert float((fused - s.project_cvxpy(y)).abs().max()) <= 2e-5
    # a step budget too small to certify: the gathered path (and its ADMM fallback) takes the group
    proj.polytopes[0].settings = PolytopeSettings(max_steps=1)
    with pytest.MonkeyPatch.context() as mp:
        taken.clear()
        mp.setattr(type(group), "project_into", spy)
        fused = proj.project(y)
        proj.engines[0]._warm.clear()  # the ADMM starts from its last call's iterates: the same start for both
        mp.setattr(type(group), "project_into", gathered)
        ref = proj.project(y)
    assert taken == [False] and torch.equal(fused, ref)
    info = proj.polytopes[0].info
    assert info.inside + info.certified[0] < 6 * 12  # the compiled kernel left points to the fallbacks
