"""Constraint sets: box (closed form), convex sets (fast vs cvxpy), intersections, refusals."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
import torch

import dmpc.constraints as C
from dmpc import registry
from dmpc.constraints.base import ConstraintSet
from dmpc.errors import DmpcError, NonFiniteError
from dmpc.layout import Field, Layout
from dmpc.registry import BuildContext, all_terms, get

B, H = 32, 12
NAMES = tuple(f"j{i}" for i in range(12))
LAYOUT = Layout((Field("q", 12, "action", NAMES), Field("v", 3, "action")))  # D = 15; v has no element names
# (action fields: every step is constrained; on state fields step 0, the measured state, is left out)
CTX = BuildContext(layout=LAYOUT, length=H, dt=0.02)
RNG = np.random.default_rng(7)
POLY_A = RNG.normal(size=(20, 12))
POLY_B = RNG.uniform(0.5, 1.5, size=20)  # contains a ball around 0, so it is never empty



def batch(seed: int = 0, scale: float = 2.0, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return (scale * torch.randn(B, H, LAYOUT.dim, generator=g, dtype=torch.float64)).to(dtype)


def build(kind: str, **params: Any) -> ConstraintSet:
    """Through the registry, as the task loader does (pydantic validation included)."""
    return get("constraint", kind).bind(CTX, params, f"constraints.{kind}")


CONVEX: dict[str, Callable[[], C.ExpressibleSet]] = {
    "polytope": lambda: build("polytope", field="q", A=POLY_A.tolist(), b=POLY_B.tolist()),
    "polytope_subset": lambda: build("polytope", field="q", elements=["j1", "j4", "j7"], A=POLY_A[:6, :3].tolist(),
                                     b=(POLY_B[:6] * 0.3).tolist(), steps=[1, 2, 3, -1]),
    "norm_ball_2": lambda: build("norm_ball", field="q", radius=1.5, center=0.25, p=2),
    "norm_ball_1": lambda: build("norm_ball", field="q", radius=2.0, p=1, center=[0.1 * i for i in range(12)]),
    "norm_ball_inf": lambda: build("norm_ball", field="v", radius=0.5, p="inf", steps=[0, 5, 6]),
    "affine_eq": lambda: build("affine_eq", field="q", A=POLY_A[:3].tolist(), b=POLY_B[:3].tolist()),
    "rate_limit": lambda: build("rate_limit", field="q", delta=[0.05 + 0.02 * i for i in range(12)]),
    "rate_limit_subset": lambda: build("rate_limit", field="v", elements=[0, 2], delta=0.1, steps=[2, 3, 4, 9]),
    "box_exact": lambda: build("box", field="q", low=-0.8, high=[0.5 + 0.05 * i for i in range(12)]),
}


@pytest.fixture(scope="module")
def solved() -> dict[str, tuple[C.ExpressibleSet, torch.Tensor, torch.Tensor, torch.Tensor, float]]:
    """Per convex set: (set, input, fast projection, cvxpy projection, cvxpy's squared distance)."""
    out = {}
    for i, (name, make) in enumerate(CONVEX.items()):
        s = make()
        s.check_feasible()
        y = batch(seed=i)
        fast = s.project_fast(y)
        exact = s.project_cvxpy(y)
        out[name] = (s, y, fast, exact, s.cvxpy_projector().last_objective)
    return out


def test_builtins_registered() -> None:
    names = set(all_terms("constraint"))
    assert {"box", "polytope", "norm_ball", "affine_eq", "rate_limit"} <= names
    assert all_terms("constraint")["polytope"].doc.startswith("Linear inequalities")


# -- box -----------------------------------------------------------------------------------------
def test_box_projection_is_feasible_idempotent_and_clamps() -> None:
    s = build("box", field="q", elements=["j0", "j5", "j11"], low=[-1.0, -0.5, 0.0], high=1.0, steps=[0, 3, 4])
    y = batch()
    x = s.project(y)
    assert float(s.violation(y).max()) > 0.5
    assert float(s.violation(x).max()) == 0.0
    assert torch.equal(s.project(x), x)
    cols = LAYOUT.index("q", ["j0", "j5", "j11"])
    lo, hi = torch.tensor([-1.0, -0.5, 0.0], dtype=y.dtype), torch.ones(3, dtype=y.dtype)
    assert torch.equal(x[:, [0, 3, 4]][..., cols], torch.clamp(y[:, [0, 3, 4]][..., cols], lo, hi))
    touched = torch.zeros_like(y, dtype=torch.bool)
    touched[:, [0, 3, 4], :] = True
    touched[..., [c for c in range(LAYOUT.dim) if c not in cols]] = False
    untouched = ~touched
    assert torch.equal(x[untouched], y[untouched])


def test_box_one_sided_limits() -> None:
    s = build("box", field="v", high=0.25)
    x = s.project(batch())
    assert float(x[..., LAYOUT.slice("v")].max()) <= 0.25
    assert float(x[..., LAYOUT.slice("v")].min()) < -1.0  # no lower limit
    assert float(s.violation(x).max()) == 0.0


def test_box_rate_sequential_clamp_is_feasible_and_idempotent() -> None:
    s = build("box", field="q", low=-1.0, high=1.0, rate=0.1)
    assert isinstance(s, C.Box) and not s.exact
    y = batch()
    x = s.project(y)
    assert float(s.violation(x).max()) <= 1e-12
    assert torch.allclose(s.project(x), x, atol=1e-12, rtol=0)
    q = x[..., LAYOUT.slice("q")]
    assert float((q[:, 1:] - q[:, :-1]).abs().max()) <= 0.1 + 1e-12
    # step 0 is only clamped (it holds the current state): the forward pass moves later steps
    assert torch.equal(q[:, 0], y[..., LAYOUT.slice("q")][:, 0].clamp(-1.0, 1.0))


def test_box_rate_only_between_selected_consecutive_steps() -> None:
    s = build("box", field="v", rate=0.05, steps=[2, 3, 4, 8, 9])
    assert s.pair_steps == (3, 4, 9)
    x = s.project(batch())
    v = x[..., LAYOUT.slice("v")]
    for t in (3, 4, 9):
        assert float((v[:, t] - v[:, t - 1]).abs().max()) <= 0.05 + 1e-12
    assert float((v[:, 8] - v[:, 4]).abs().max()) > 0.05  # not a pair: unconstrained


def test_box_rate_exact_projection_via_intersection_matches_cvxpy() -> None:
    s = build("box", field="q", low=-1.0, high=1.0, rate=0.2)
    y = batch(seed=3)
    exact = C.Intersection([s])
    fast = exact.project_fast(y)
    ref = exact.project_cvxpy(y)
    assert float((fast - ref).abs().max()) <= 1e-4
    assert float(s.violation(fast).max()) <= 1e-8
    # the sequential clamp is feasible but farther away than the Euclidean projection
    seq = s.project(y)
    assert float(((seq - y) ** 2).sum()) > float(((fast - y) ** 2).sum())


@pytest.mark.parametrize(("params", "message"), [
    ({"low": 1.0, "high": [2.0] * 3 + [0.5] + [2.0] * 8}, "box 'q': low > high at element j3"),
    ({"elements": ["j1", "j13"], "low": 0.0}, "unknown element of field 'q' 'j13'"),
    ({"elements": ["j1", "j1"], "low": 0.0}, "twice"),
    ({"low": [0.0, 1.0]}, "low has 2 values for 12 elements"),
    ({"rate": -0.1}, "rate must be >= 0"),
    ({}, "give at least one of low, high, rate"),
    ({"low": 0.0, "steps": [12]}, "steps entry 12 is out of range"),
    ({"low": float("inf")}, "the set would be empty"),
])
def test_box_refuses_bad_params(params: dict[str, Any], message: str) -> None:
    with pytest.raises(DmpcError, match="box 'q'") as exc:
        build("box", field="q", **params)
    assert message in str(exc.value)
    assert "\n" not in str(exc.value)


def test_unknown_field_and_unnamed_elements() -> None:
    with pytest.raises(DmpcError, match="unknown layout field 'qq'"):
        build("box", field="qq", low=0.0)
    with pytest.raises(DmpcError, match="has no element names"):
        build("box", field="v", elements=["x"], low=0.0)
    with pytest.raises(DmpcError, match="unknown parameter of 'box'"):
        build("box", field="q", lo=0.0)


# -- convex sets: fast vs cvxpy -------------------------------------------------------------------
@pytest.mark.parametrize("name", list(CONVEX))
def test_fast_agrees_with_cvxpy(solved: dict, name: str) -> None:
    s, y, fast, exact, _ = solved[name]
    assert float(s.violation(y).max()) > 1e-2, "the test input should violate the set"
    assert float((fast - exact).abs().max()) <= 1e-4
    assert float(s.violation(fast).max()) <= 1e-4
    assert float(s.violation(exact).max()) <= 1e-4


@pytest.mark.parametrize("name", list(CONVEX))
def test_projection_is_the_nearest_point(solved: dict, name: str) -> None:
    s, y, fast, exact, objective = solved[name]
    d_fast = float(((fast - y) ** 2).sum())
    d_exact = float(((exact - y) ** 2).sum())
    assert abs(d_exact - objective) <= 1e-6 * (1.0 + objective)  # the cvxpy objective is the distance moved
    assert d_fast <= objective * (1.0 + 1e-6) + 1e-8  # no feasible point is nearer than cvxpy's optimum
    assert d_fast >= objective * (1.0 - 1e-5) - 1e-8


@pytest.mark.parametrize("name", list(CONVEX))
def test_projection_of_feasible_point_is_identity(solved: dict, name: str) -> None:
    s, _, fast, _, _ = solved[name]
    again = s.project_fast(fast)
    assert float((again - fast).abs().max()) <= 1e-7
    # a strictly interior point (halfway to a point of the set's interior) does not move either
    inner = {"polytope": 0.0, "polytope_subset": 0.0, "rate_limit": 0.0, "rate_limit_subset": 0.0,
             "norm_ball_2": 0.25, "norm_ball_inf": 0.0, "box_exact": 0.0}
    if name in inner:
        mid = 0.5 * (fast + inner[name])
        mid = torch.where(_selected_mask(s), mid, fast)
        assert float((s.project_fast(mid) - mid).abs().max()) <= 1e-9


def _selected_mask(s: C.ExpressibleSet) -> torch.Tensor:
    mask = torch.zeros(1, H, LAYOUT.dim, dtype=torch.bool)
    steps = list(s.sel.steps)
    if isinstance(s, C.RateLimit):
        steps = sorted(set(steps) | {t - 1 for t in steps})
    for t in steps:
        mask[0, t, list(s.sel.cols)] = True
    return mask


@pytest.mark.parametrize("name", list(CONVEX))
def test_untouched_entries_are_unchanged(solved: dict, name: str) -> None:
    s, y, fast, exact, _ = solved[name]
    mask = _selected_mask(s).expand_as(y)
    assert torch.equal(fast[~mask], y[~mask])
    assert torch.equal(exact[~mask], y[~mask])


@pytest.mark.parametrize("name", ["polytope", "norm_ball_1", "affine_eq", "rate_limit", "box_exact"])
def test_dtype_and_device_are_preserved(solved: dict, name: str) -> None:
    s, y, _, exact, _ = solved[name]
    y32 = y.to(torch.float32)
    for out in (s.project(y32), s.project_cvxpy(y32)):
        assert out.dtype == torch.float32 and out.device == y32.device and out.shape == y32.shape
        assert float((out.double() - exact).abs().max()) <= 1e-4 * (1 + float(y.abs().max()))
    assert s.violation(y32).dtype == torch.float32 and s.violation(y32).shape == (B,)


def test_method_cvxpy_uses_the_exact_path() -> None:
    s = build("polytope", field="q", A=POLY_A.tolist(), b=POLY_B.tolist(), method="cvxpy")
    y = batch(seed=11)
    out = s.project(y)
    assert s._cvx is not None and s._fast is None
    assert float(s.violation(out).max()) <= 1e-6


def test_warm_start_across_calls_gives_the_same_projection() -> None:
    s = build("polytope", field="q", A=POLY_A.tolist(), b=POLY_B.tolist())
    y1, y2 = batch(seed=20), batch(seed=21)
    a = s.project(y2)
    s.project(y1)  # leaves a warm start from another input behind
    b = s.project(y2)
    assert float((a - b).abs().max()) <= 1e-8


# -- refusals -------------------------------------------------------------------------------------
def test_infeasible_polytope_refused_at_check_feasible() -> None:
    s = build("polytope", field="q", elements=["j2"], A=[[1.0], [-1.0]], b=[-1.0, -1.0])  # x <= -1 and x >= 1
    s.name = "rear_calf_limits"  # the task loader names a set after its YAML key
    with pytest.raises(DmpcError, match="rear_calf_limits: the constraint set is empty"):
        s.check_feasible()


def test_inconsistent_affine_eq_refused() -> None:
    s = build("affine_eq", field="q", elements=["j0", "j1"], A=[[1.0, 1.0], [2.0, 2.0]], b=[1.0, 3.0])
    with pytest.raises(DmpcError, match="affine_eq 'q': the constraint set is empty"):
        s.check_feasible()
    build("affine_eq", field="q", elements=["j0", "j1"], A=[[1.0, 1.0], [2.0, 2.0]], b=[1.0, 2.0]).check_feasible()


@pytest.mark.parametrize(("kind", "params", "message"), [
    ("norm_ball", {"radius": -1.0}, "radius must be a finite number >= 0"),
    ("norm_ball", {"radius": 1.0, "p": 3}, "p must be 1, 2 or inf"),
    ("norm_ball", {"radius": 1.0, "center": [0.0, 1.0]}, "center has 2 values for 12 elements"),
    ("polytope", {"A": [[1.0] * 11], "b": [1.0]}, "row 0 of A has 11 entries for 12 elements"),
    ("polytope", {"A": [[0.0] * 12], "b": [1.0]}, "row 0 of A is all zeros"),
    ("polytope", {"A": [[1.0] * 12], "b": [1.0, 2.0]}, "b has 2 entries for 1 rows of A"),
    ("affine_eq", {"A": [[float("nan")] * 12], "b": [1.0]}, "A must be finite numbers"),
    ("rate_limit", {"delta": -0.5}, "delta must be >= 0"),
    ("rate_limit", {"delta": 0.5, "steps": [0, 1]}, "steps entry 0 is out of range"),
    ("rate_limit", {"delta": 0.5, "steps": [3, -9]}, "steps lists a time step twice"),
])
def test_convex_sets_refuse_bad_params(kind: str, params: dict[str, Any], message: str) -> None:
    with pytest.raises(DmpcError, match=f"{kind} 'q'") as exc:
        build(kind, field="q", **params)
    assert message in str(exc.value)


# -- intersections --------------------------------------------------------------------------------
class HalfSpace(ConstraintSet):
    """A plugin-style set that is not one of dmpc's built-ins: a . x_t <= c for one element, every step."""

    def __init__(self, col: int, c: float) -> None:
        self.col, self.c, self.name = col, c, "halfspace"

    def project(self, tau: torch.Tensor) -> torch.Tensor:
        out = tau.clone()
        out[..., self.col] = out[..., self.col].clamp(max=self.c)
        return out

    def violation(self, tau: torch.Tensor) -> torch.Tensor:
        return (tau[..., self.col] - self.c).clamp_min(0).amax(-1)


@pytest.mark.parametrize("members", [
    ["polytope", "box_rate", "rate_limit"],
    ["norm_ball_2", "polytope", "box_v"],
])
def test_intersection_fast_agrees_with_joint_cvxpy(members: list[str]) -> None:
    make = {
        "polytope": lambda: build("polytope", field="q", A=POLY_A[:8].tolist(), b=POLY_B[:8].tolist()),
        "box_rate": lambda: build("box", field="q", low=-0.8, high=0.8, rate=0.4),
        "rate_limit": lambda: build("rate_limit", field="q", elements=["j0", "j3"], delta=0.1),
        "norm_ball_2": lambda: build("norm_ball", field="q", radius=1.2),
        "box_v": lambda: build("box", field="v", low=[-1.0, -0.5, 0.0], high=1.0),
    }
    sets = [make[m]() for m in members]
    inter = C.Intersection(sets)
    inter.check_feasible()
    y = batch(seed=5)
    fast = inter.project_fast(y)
    exact = inter.project_cvxpy(y)
    assert float((fast - exact).abs().max()) <= 1e-4
    assert float(inter.violation(fast).max()) <= 1e-4
    assert float(inter.violation(exact).max()) <= 1e-4
    for s in sets:
        assert float(s.violation(fast).max()) <= 1e-4
    objective = inter.cvxpy_projector().last_objective
    assert float(((fast - y) ** 2).sum()) <= objective * (1 + 1e-6) + 1e-8
    # not the same as projecting onto the members one after the other
    seq = y
    for s in sets:
        seq = s.project(seq)
    assert float(inter.violation(seq).max()) > 1e-3 or float((seq - exact).abs().max()) > 1e-3


def test_intersection_with_a_plugin_set_uses_dykstra() -> None:
    q3 = LAYOUT.index("q", ["j3"])[0]
    poly = build("polytope", field="q", A=POLY_A[:8].tolist(), b=POLY_B[:8].tolist())
    inter = C.Intersection([poly, HalfSpace(q3, -0.2)])
    same = C.Intersection([poly, build("box", field="q", elements=["j3"], high=-0.2)])
    y = batch(seed=9)
    fast = inter.project(y)
    assert inter.dykstra_last_iters > 1
    assert float(inter.violation(fast).max()) <= 1e-6
    assert float((fast - same.project_cvxpy(y)).abs().max()) <= 1e-4
    with pytest.raises(DmpcError, match="'halfspace' is not"):
        C.Intersection([poly, HalfSpace(q3, 0.0)], method="cvxpy")


def test_empty_intersection_of_feasible_sets_refused() -> None:
    high = build("box", field="q", elements=["j0", "j1"], low=1.0, high=2.0)
    poly = build("polytope", field="q", elements=["j0", "j1"], A=[[1.0, 1.0]], b=[1.5])  # j0 + j1 <= 1.5
    high.check_feasible()
    poly.check_feasible()
    inter = C.Intersection([high, poly])
    with pytest.raises(DmpcError, match="intersection of box 'q', polytope 'q': the sets are each feasible"):
        inter.check_feasible()
    C.Intersection([high, build("polytope", field="q", elements=["j0"], A=[[1.0]], b=[1.5])]).check_feasible()


def test_intersection_method_follows_members_and_flattens() -> None:
    a = build("polytope", field="q", A=POLY_A[:4].tolist(), b=POLY_B[:4].tolist(), method="cvxpy")
    b = build("box", field="q", low=-1.0, high=1.0)
    assert C.Intersection([a, b]).method == "cvxpy"
    assert C.Intersection([b]).method == "fast"
    nested = C.Intersection([C.Intersection([a, b]), b])
    assert len(nested.sets) == 3


def test_state_field_leaves_the_measured_step_alone() -> None:
    """On a state field the default steps start at 1: step 0 is s0, which the sampler re-imposes."""
    layout = Layout((Field("q", 2, "state", ("a", "b")), Field("u", 2, "action")))
    ctx = BuildContext(layout=layout, length=5, dt=0.1)
    s = registry.get("constraint", "box").bind(ctx, {"field": "q", "low": -1.0, "high": 1.0}, where="c")
    tau = torch.full((3, 5, 4), 5.0)
    out = s.project(tau)
    assert torch.all(out[:, 0, :2] == 5.0) and torch.all(out[:, 1:, :2] == 1.0)
    assert float(s.violation(out).max()) == 0.0
    all_steps = registry.get("constraint", "box").bind(
        ctx, {"field": "q", "low": -1.0, "high": 1.0, "steps": [0, 1, 2, 3, 4]}, where="c")
    assert torch.all(all_steps.project(tau)[:, :, :2] == 1.0)


# -- non-finite input -----------------------------------------------------------------------------
NON_FINITE_SETS: dict[str, Callable[[], ConstraintSet]] = {
    **CONVEX,
    "box_rate": lambda: build("box", field="q", low=-1.0, high=1.0, rate=0.1),
    "box_v_one_sided": lambda: build("box", field="v", high=0.25),
    "intersection_fast": lambda: C.Intersection([build("box", field="q", low=-1.0, high=1.0),
                                                 build("rate_limit", field="q", delta=0.2)]),
    "intersection_cvxpy": lambda: C.Intersection([build("box", field="q", low=-1.0, high=1.0),
                                                  build("rate_limit", field="q", delta=0.2)], method="cvxpy"),
}


@pytest.mark.parametrize("name", list(NON_FINITE_SETS))
@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_input_raises_naming_the_constraint(name: str, bad: float) -> None:
    """NaN/inf in, never NaN out as if valid: a one-line NonFiniteError (a DmpcError) that names the set."""
    s = NON_FINITE_SETS[name]()
    s.name = f"constraints.{name}"
    y = batch(seed=4)
    y[5, 3, 2] = bad
    paths = [s.project] + [getattr(s, p) for p in ("project_fast", "project_cvxpy") if hasattr(s, p)]
    if name == "intersection_cvxpy":
        paths = [s.project, s.project_cvxpy]
    for project in paths:
        with pytest.raises(NonFiniteError) as exc:
            project(y)
        msg = str(exc.value)
        assert msg.startswith(f"constraints.{name}: ") and "NaN/inf" in msg and "\n" not in msg
        assert "candidate 5, step 3, column 2" in msg
    assert isinstance(exc.value, DmpcError)



def test_nan_plan_through_a_builtin_projection_is_a_failed_plan() -> None:
    """The sampler turns the projection's NonFiniteError on a NaN trajectory into a failed plan."""
    from dmpc.diffusion import DDPMScheduler, Denoiser, DenoiserWrapper, Normalizer
    from dmpc.robots.point_mass import DT, point_mass_layout
    from dmpc.sampler import DiffusionSampler, NonFinitePlanError

    class NaNDenoiser(Denoiser):
        def forward(self, x_k: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
            return torch.full_like(x_k, float("nan"))

    class Reward:
        def __call__(self, traj: Any) -> Any:
            total = traj.data.sum((1, 2))
            return type("R", (), {"total": total, "terms": {}})()

    layout, length = point_mass_layout(), 10
    box = registry.get("constraint", "box").bind(BuildContext(layout=layout, length=length, dt=DT),
                                                 {"field": "force", "low": -1.0, "high": 1.0}, "constraints.box")
    box.name = "force_box"  # the task loader names a set after its YAML key
    normalizer = Normalizer.fit(torch.randn(64, length, layout.dim, generator=torch.Generator().manual_seed(0)))
    sampler = DiffusionSampler(DenoiserWrapper(NaNDenoiser(length, layout.dim), normalizer), DDPMScheduler(5),
                               Reward(), box, layout, DT, n_candidates=4)  # type: ignore[arg-type]
    with pytest.raises(NonFinitePlanError) as exc:
        sampler.plan(torch.zeros(2, 4), generator=torch.Generator().manual_seed(0))
    assert isinstance(exc.value.__cause__, NonFiniteError) and str(exc.value.__cause__).startswith("force_box: ")


def test_all_finite_agrees_with_isfinite_all() -> None:
    from dmpc.constraints.base import all_finite, finite_on_host

    g = torch.Generator().manual_seed(0)
    for trial in range(60):
        shape = (3, 5, 7) if trial % 3 else (9, 30, 20)  # both sides of the small-tensor shortcut
        x = torch.randn(*shape, generator=g, dtype=torch.float64 if trial % 2 else torch.float32)
        for _ in range(trial % 4):  # 0-3 bad entries: NaN, +inf, -inf
            i = int(torch.randint(0, x.numel(), (1,), generator=g))
            x.view(-1)[i] = (float("nan"), float("inf"), -float("inf"))[int(torch.randint(0, 3, (1,), generator=g))]
        assert bool(all_finite(x)) == finite_on_host(x) == bool(torch.isfinite(x).all())
    for x in (torch.zeros(0, 3), torch.arange(4), torch.full((9, 30, 20), torch.finfo(torch.float32).max)):
        assert bool(all_finite(x)) and finite_on_host(x)  # the largest finite values are finite
    x = torch.full((9, 30, 20), float("inf"))
    x[0, 0, 0] = -float("inf")
    assert not bool(all_finite(x)) and not finite_on_host(x)
