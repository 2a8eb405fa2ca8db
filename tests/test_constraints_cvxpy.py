"""The exact (cvxpy) path: never fails on a feasible set, and is as accurate as its docstring says.

Exact references are independent of cvxpy: closed forms (box, balls, affine), the chain DP (itself
checked against brute force in test_constraints_chain.py), the polished fast path (a KKT check to
1e-9), and for a polytope intersected with a 2-ball a bisection on the ball's multiplier over exact
polytope projections.
"""

from __future__ import annotations

from collections.abc import Callable

import cvxpy as cp
import numpy as np
import pytest
import torch

import dmpc.constraints as C
from dmpc.constraints.base import ConstraintSet
from dmpc.constraints.cvx_projection import ACCURACY, CLARABEL_OPTS, Attempt
from dmpc.errors import DmpcError
from dmpc.layout import Field, Layout
from dmpc.registry import BuildContext, get

H = 12
NAMES = tuple(f"j{i}" for i in range(12))
LAYOUT = Layout((Field("q", 12, "action", NAMES), Field("v", 3, "action")))
CTX = BuildContext(layout=LAYOUT, length=H, dt=0.02)
RNG = np.random.default_rng(3)
POLY_A = RNG.normal(size=(20, 12))
POLY_B = RNG.uniform(0.5, 1.5, size=20)
pytestmark = [pytest.mark.filterwarnings("ignore:Solution may be inaccurate:UserWarning")]



def build(kind: str, **params: object) -> ConstraintSet:
    return get("constraint", kind).bind(CTX, params, f"constraints.{kind}")


def poly_ball() -> C.Intersection:
    return C.Intersection([build("polytope", field="q", A=POLY_A[:8].tolist(), b=POLY_B[:8].tolist(), method="cvxpy"),
                           build("norm_ball", field="q", radius=1.2, center=0.1, method="cvxpy")])


def poly_ball_exact(s: C.Intersection, y: torch.Tensor) -> torch.Tensor:
    """Projection onto P n {||x - c|| <= r} per step: x(mu) = Proj_P((y + mu c) / (1 + mu)), ||x(mu) - c|| = r.

    ||x(mu) - c|| falls as mu grows (the dual function is concave), so bisection on mu finds the
    multiplier; each Proj_P is the polished (KKT-checked) fast path.
    """
    poly, ball = s.sets[0], s.sets[1]
    assert isinstance(ball, C.NormBall) and isinstance(poly, C.Polytope)
    cols = list(ball.sel.cols)
    c = torch.as_tensor(ball.center)

    def at(mu: torch.Tensor) -> torch.Tensor:  # mu (B, H, 1)
        z = y.clone()
        z[..., cols] = (y[..., cols] + mu * c) / (1 + mu)
        return poly.project_fast(z)

    def dist(x: torch.Tensor) -> torch.Tensor:
        return torch.linalg.vector_norm(x[..., cols] - c, dim=-1, keepdim=True)

    x0 = at(torch.zeros(y.shape[0], H, 1, dtype=y.dtype))
    lo = torch.zeros(y.shape[0], H, 1, dtype=y.dtype)
    hi = torch.full_like(lo, 1.0)
    while bool((dist(at(hi)) > ball.radius).any()):
        hi = torch.where(dist(at(hi)) > ball.radius, 4 * hi, hi)
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        over = dist(at(mid)) > ball.radius
        lo, hi = torch.where(over, mid, lo), torch.where(over, hi, mid)
    return torch.where(dist(x0) <= ball.radius, x0, at(hi))


SETS: dict[str, tuple[Callable[[], ConstraintSet], Callable[[ConstraintSet, torch.Tensor], torch.Tensor]]] = {
    "polytope": (lambda: build("polytope", field="q", A=POLY_A.tolist(), b=POLY_B.tolist()),
                 lambda s, y: s.project_fast(y)),  # type: ignore[attr-defined]
    "norm_ball_2": (lambda: build("norm_ball", field="q", radius=1.5, center=0.25), lambda s, y: s.project_fast(y)),  # type: ignore[attr-defined]
    "norm_ball_1": (lambda: build("norm_ball", field="q", radius=2.0, p=1), lambda s, y: s.project_fast(y)),  # type: ignore[attr-defined]
    "norm_ball_inf": (lambda: build("norm_ball", field="v", radius=0.5, p="inf"), lambda s, y: s.project_fast(y)),  # type: ignore[attr-defined]
    "affine_eq": (lambda: build("affine_eq", field="q", A=POLY_A[:3].tolist(), b=POLY_B[:3].tolist()),
                  lambda s, y: s.project_fast(y)),  # type: ignore[attr-defined]
    "box": (lambda: build("box", field="q", low=-0.8, high=0.6), lambda s, y: s.project(y)),
    "rate_limit": (lambda: build("rate_limit", field="q", delta=0.2), lambda s, y: s.project_fast(y)),  # type: ignore[attr-defined]
    "box_and_rate": (lambda: C.Intersection([build("box", field="q", low=-0.8, high=0.8, rate=0.3),
                                             build("rate_limit", field="q", elements=["j0", "j3"], delta=0.1)]),
                     lambda s, y: s.project_fast(y)),  # type: ignore[attr-defined]
    "polytope_and_ball": (poly_ball, poly_ball_exact),  # type: ignore[dict-item]
}


def inputs(s: ConstraintSet, exact: Callable[[ConstraintSet, torch.Tensor], torch.Tensor], B: int,
           seed: int) -> dict[str, torch.Tensor]:
    """Outside (N(0, 2^2)), on the boundary (their exact projections) and inside (halfway to a point of the set)."""
    y = 2.0 * torch.randn(B, H, LAYOUT.dim, dtype=torch.float64, generator=torch.Generator().manual_seed(seed))
    on = exact(s, y)
    inner = exact(s, 0.05 * y)
    return {"outside": y, "boundary": on, "inside": 0.5 * (on + inner)}


@pytest.mark.parametrize("name", list(SETS))
@pytest.mark.parametrize("B", [1, 16])
def test_exact_path_never_fails_and_is_accurate(name: str, B: int) -> None:
    make, exact = SETS[name]
    s = make()
    s.check_feasible()
    for seed in range(2):
        for kind, y in inputs(s, exact, B, seed + 10 * B).items():
            out = s.project_cvxpy(y)  # type: ignore[attr-defined]
            ref = exact(s, y)
            err = float((out - ref).abs().max()) / (1 + float(y.abs().max()))
            assert err <= ACCURACY, (name, B, kind, err)
            if kind != "outside":  # a point of the set is its own projection, bit for bit
                assert torch.equal(out, y) or float(s.violation(y).max()) > 1e-12, (name, kind)


def test_polytope_and_ball_first_calls_at_b1() -> None:
    """Fresh sets, first call each (cold compile), B = 1: 20 of 20 solve."""
    rng = np.random.default_rng(0)
    for i in range(20):
        A, b = rng.normal(size=(8, 12)), rng.uniform(0.5, 1.5, 8)
        s = C.Intersection([build("polytope", field="q", A=A.tolist(), b=b.tolist(), method="cvxpy"),
                            build("norm_ball", field="q", radius=float(rng.uniform(0.6, 2.0)), method="cvxpy")])
        y = 2.0 * torch.randn(1, H, LAYOUT.dim, dtype=torch.float64, generator=torch.Generator().manual_seed(i))
        out = s.project(y)
        assert float(s.violation(out).max()) <= 1e-6


def test_repeated_plans_near_the_boundary() -> None:
    """What a real run does with method: cvxpy: project, nudge the result a little, project again, 20 times."""
    s = poly_ball()
    g = torch.Generator().manual_seed(1)
    y = 2.0 * torch.randn(16, H, LAYOUT.dim, dtype=torch.float64, generator=g)
    for _ in range(20):
        x = s.project(y)
        assert float(s.violation(x).max()) <= 1e-6
        y = x + 1e-3 * torch.randn(x.shape, dtype=x.dtype, generator=g)
        y[:, 0] = x[:, 0]  # the sampler re-imposes step 0
    stats = s.cvxpy_projector().stats  # per solved group: a call solves the barely-outside ones apart
    assert stats["failed"] == 0 and 20 <= sum(stats.values()) <= 40


def test_fallback_chain_takes_over_when_a_solver_gives_up() -> None:
    s = build("polytope", field="q", A=POLY_A.tolist(), b=POLY_B.tolist(), method="cvxpy")
    proj = s.cvxpy_projector()
    proj.attempts = (Attempt("clarabel-1-iter", cp.CLARABEL, {**CLARABEL_OPTS, "max_iter": 1}),) + proj.attempts[1:]
    y = 2.0 * torch.randn(4, H, LAYOUT.dim, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    out = s.project(y)
    assert proj.stats["clarabel-1-iter"] == 0 and proj.stats["osqp"] == 1  # the QP went to OSQP (polished)
    assert float((out - s.project_fast(y)).abs().max()) <= ACCURACY * (1 + float(y.abs().max()))
    ball = build("norm_ball", field="q", radius=1.0, method="cvxpy")  # a cone: OSQP is skipped
    ball.cvxpy_projector().attempts = proj.attempts
    ball.project(y)
    assert ball.cvxpy_projector().stats["clarabel-default"] == 1


def test_all_attempts_failing_is_one_line_naming_the_set() -> None:
    s = build("polytope", field="q", A=POLY_A.tolist(), b=POLY_B.tolist(), method="cvxpy")
    s.name = "constraints.knee_polytope"
    s.cvxpy_projector().attempts = (Attempt("one-iteration", cp.CLARABEL, {"max_iter": 1}),)
    y = 2.0 * torch.randn(2, H, LAYOUT.dim, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    with pytest.raises(DmpcError) as exc:
        s.project(y)
    msg = str(exc.value)
    assert msg.startswith("constraints.knee_polytope: cvxpy projection failed (one-iteration:") and "\n" not in msg
    assert s.cvxpy_projector().stats["failed"] == 1


def test_inside_candidates_are_not_solved() -> None:
    s = build("rate_limit", field="q", delta=0.2, method="cvxpy")
    y = 2.0 * torch.randn(8, H, LAYOUT.dim, dtype=torch.float64, generator=torch.Generator().manual_seed(4))
    inside = s.project_fast(y)  # type: ignore[attr-defined]
    y[:5] = inside[:5]  # five of eight already in the set
    out = s.project(y)
    assert torch.equal(out[:5], y[:5])
    assert float((out - inside).abs().max()) <= ACCURACY * (1 + float(y.abs().max()))
    assert set(s.cvxpy_projector()._problems) == {(4, cp.CLARABEL)}  # 3 to solve, padded to 4
    s.project(inside)
    assert s.cvxpy_projector().stats["inside"] == 1
