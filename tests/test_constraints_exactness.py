"""Every shipped constraint set's fast projection: exact against the cvxpy projection, and a projection.

The sets are the shipped snippets on the Go2 layout and the intersections the shipped tasks
compose, plus one of every other built-in type. For each, on points outside, exactly on the
boundary and inside the set, the fast path must agree with the exact (cvxpy) path within ``TOL``
(relative to 1 + max |y|; the exact path itself is within 1e-5, see cvx_projection.ACCURACY), and
must behave as a Euclidean projection: feasible output, idempotent, non-expansive, and no farther
from y than any other point of the set (checked against sampled feasible points).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

import dmpc.constraints as C
from dmpc.constraints.base import ConstraintSet
from dmpc.constraints.cvx_projection import ACCURACY
from dmpc.registry import BuildContext, get
from dmpc.robots.go2.constants import layout

REPO = Path(__file__).resolve().parent.parent
H = 12
LAYOUT = layout()
CTX = BuildContext(layout=LAYOUT, length=H, dt=0.02)
RNG = np.random.default_rng(5)
POLY_A, POLY_B = RNG.normal(size=(30, 12)), RNG.uniform(0.5, 1.5, 30)
FEAS = 1e-8  # violation of a fast output, relative to 1 + max |y|
pytestmark = [pytest.mark.filterwarnings("ignore:Solution may be inaccurate:UserWarning")]



def snippet(name: str) -> ConstraintSet:
    spec = yaml.safe_load((REPO / "constraints" / f"{name}.yaml").read_text())
    s = get("constraint", spec["type"]).bind(CTX, spec["params"], f"constraints.{name}")
    s.name = name
    return s


def build(kind: str, **params: object) -> ConstraintSet:
    return get("constraint", kind).bind(CTX, params, f"constraints.{kind}")


def poly() -> ConstraintSet:
    return build("polytope", field="action", A=POLY_A.tolist(), b=POLY_B.tolist())


# name -> (builder, tolerance of |fast - exact| / (1 + max |y|)): exact methods (polytopes: certified
# active-set solves) are held to the exact path's own accuracy; the ADMM (polished when it can be, else
# stopped at residual 1e-9) to 2x that
SETS: dict[str, tuple[Callable[[], ConstraintSet], float]] = {
    "joint_limits": (lambda: snippet("joint_limits"), ACCURACY),
    "action_rate": (lambda: snippet("action_rate"), ACCURACY),
    "qdot_limit": (lambda: snippet("qdot_limit"), ACCURACY),
    "joint_limits + action_rate": (lambda: C.Intersection([snippet("joint_limits"), snippet("action_rate")]), ACCURACY),
    "joint_limits + rear_calf_box_neg": (lambda: C.Intersection([snippet("joint_limits"),
                                                                 snippet("rear_calf_box_neg")]), ACCURACY),
    "joint_limits + rear_calf_box_pos": (lambda: C.Intersection([snippet("joint_limits"),
                                                                 snippet("rear_calf_box_pos")]), ACCURACY),
    "joint_limits + qdot_limit": (lambda: C.Intersection([snippet("joint_limits"), snippet("qdot_limit")]), ACCURACY),
    "box with rate (exact)": (lambda: C.Intersection([build("box", field="action", low=-1.0, high=1.5, rate=0.2)]),
                              ACCURACY),
    "box and rate_limit, same columns": (lambda: C.Intersection([build("box", field="action", low=-0.5, high=0.5),
                                                                 snippet("action_rate")]), ACCURACY),
    "polytope 30x12": (poly, ACCURACY),
    "polytope 30x12 + box": (lambda: C.Intersection([poly(), build("box", field="action", low=-0.6, high=0.6)]),
                             ACCURACY),
    "norm_ball p=2": (lambda: build("norm_ball", field="action", radius=1.5, center=0.1), ACCURACY),
    "norm_ball p=1": (lambda: build("norm_ball", field="action", radius=2.0, p=1), ACCURACY),
    "norm_ball p=inf": (lambda: build("norm_ball", field="action", radius=0.5, p="inf"), ACCURACY),
    "affine_eq 3x12": (lambda: build("affine_eq", field="action", A=POLY_A[:3].tolist(), b=POLY_B[:3].tolist()),
                       ACCURACY),
    "polytope + 2-ball": (lambda: C.Intersection([poly(), build("norm_ball", field="action", radius=1.2)]),
                          2 * ACCURACY),
}


def fast(s: ConstraintSet, y: torch.Tensor) -> torch.Tensor:
    return s.project_fast(y) if hasattr(s, "project_fast") else s.project(y)


def points(s: ConstraintSet, B: int, seed: int, scale: float) -> dict[str, torch.Tensor]:
    y = scale * torch.randn(B, H, LAYOUT.dim, dtype=torch.float64, generator=torch.Generator().manual_seed(seed))
    on = fast(s, y)
    return {"outside": y, "boundary": on, "inside": 0.5 * (on + fast(s, 0.05 * y))}


@pytest.fixture(scope="module")
def cases() -> dict[str, tuple[ConstraintSet, float, dict[str, torch.Tensor]]]:
    out = {}
    for i, (name, (make, tol)) in enumerate(SETS.items()):
        s = make()
        s.check_feasible()
        out[name] = (s, tol, points(s, 8, seed=i, scale=8.0 if "qdot" in name else 2.0))
    return out


@pytest.mark.parametrize("name", list(SETS))
def test_fast_agrees_with_the_exact_path(cases: dict, name: str) -> None:
    s, tol, pts = cases[name]
    assert float(s.violation(pts["outside"]).max()) > 1e-2, "the outside points should violate the set"
    for kind, y in pts.items():
        f = fast(s, y)
        e = s.project_cvxpy(y)
        scale = 1 + float(y.abs().max())
        assert float((f - e).abs().max()) <= tol * scale, (name, kind)
        assert float(s.violation(f).max()) <= FEAS * scale, (name, kind)


@pytest.mark.parametrize("name", list(SETS))
def test_projection_properties(cases: dict, name: str) -> None:
    s, _, pts = cases[name]
    y, other = pts["outside"], 2.0 * torch.randn_like(pts["outside"])
    scale = 1 + float(torch.maximum(y.abs().max(), other.abs().max()))
    p, q = fast(s, y), fast(s, other)
    # idempotent: a projection is its own projection (bit for bit where the closed form or the
    # inside test returns it unchanged, else within round-off)
    assert float((fast(s, p) - p).abs().max()) <= 1e-9 * scale
    # non-expansive, candidate by candidate
    d_in = (y - other).flatten(1).norm(dim=1)
    d_out = (p - q).flatten(1).norm(dim=1)
    assert bool((d_out <= d_in + 1e-7 * scale).all())
    # nearer to y than any other point of the set: projections of other points and mixtures of them
    feasible = [q, pts["inside"], 0.5 * (p + q), 0.9 * p + 0.1 * pts["inside"]]
    dist = (p - y).flatten(1).norm(dim=1)
    for f in feasible:
        assert float(s.violation(f).max()) <= 1e-7 * scale
        assert bool((dist <= (f - y).flatten(1).norm(dim=1) + 1e-7 * scale).all())
