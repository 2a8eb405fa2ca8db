"""The chain projection (rate limits, boxes with rates): exact against two independent references.

* brute force (short chains): the projection is the minimiser of one equality-constrained least
  squares per choice of active constraints; enumerating every choice and keeping the nearest feasible
  solution gives the exact answer with no solver at all;
* cvxpy/Clarabel (longer chains), within its accuracy, plus a KKT certificate for pure rate limits.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import cvxpy as cp
import numpy as np
import pytest
import torch

import dmpc.constraints as C
from dmpc.constraints import chain_kernel, jit
from dmpc.constraints.chain import ChainEngine, chain_domain, project_chain
from dmpc.constraints.fast_projection import _ChainGroup, _ClampGroup
from dmpc.layout import Field, Layout
from dmpc.registry import BuildContext

F64 = torch.float64
EXACT = 1e-9  # |DP - brute force| / (1 + max |y|): round-off only
CVX = 1e-5  # |DP - cvxpy| / (1 + max |y|): cvxpy's accuracy (see dmpc.constraints.cvx_projection)
FEAS = 1e-12  # constraint violation of the DP output, relative to 1 + max |y|
pytestmark = [pytest.mark.filterwarnings("ignore:Solution may be inaccurate:UserWarning")]



PATHS = ["compiled", "torch"]  # the CPU's compiled loops (chain_kernel) and the torch programme (every device)


def solve(y: np.ndarray, lower: np.ndarray, upper: np.ndarray, low: np.ndarray | None = None,
          high: np.ndarray | None = None, path: str = "compiled") -> np.ndarray:
    """The DP on (N, n) arrays (row r: chain r), through ChainEngine as the fast projector calls it (B = 1, C = N).

    ``path="torch"`` runs the torch programme that other devices use, here on the CPU."""
    engine = ChainEngine(lower, upper, low, high)
    yt = torch.as_tensor(y)[None]
    if path == "compiled":
        kernel = jit.kernel("dmpc.constraints.chain_kernel", "project_chains")
        assert kernel is not None, "numba is a dependency: the compiled path must load"
        return engine._solve_compiled(yt, kernel).numpy()[0]
    t = engine._tensors(yt.device)
    return (project_chain(yt, *t) if engine.box else project_chain(yt, t[0], t[1])).numpy()[0]


def brute_force(y: np.ndarray, lower: np.ndarray, upper: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Exact projection of each row of y by enumerating active sets (n <= 5). Arrays per row."""
    N, n = y.shape
    out = np.empty_like(y)
    Dm = np.diff(np.eye(n), axis=0)  # (n-1, n): x_t - x_{t-1}
    rows = [(Dm[i], "d", i) for i in range(n - 1)] + [(np.eye(n)[j], "x", j) for j in range(n)]
    for r in range(N):
        best, best_cost = None, np.inf
        options = []
        for vec, kind, i in rows:
            lo_i, hi_i = (lower[r, i], upper[r, i]) if kind == "d" else (low[r, i], high[r, i])
            opts = [None] + [b for b in (lo_i, hi_i) if np.isfinite(b)]
            options.append([(vec, b) for b in opts])
        for choice in itertools.product(*options):
            act = [(v, b) for v, b in choice if b is not None]
            if act:
                E = np.array([v for v, _ in act])
                e = np.array([b for _, b in act])
                x = y[r] - np.linalg.pinv(E) @ (E @ y[r] - e)
                if np.abs(E @ x - e).max() > 1e-9:
                    continue  # inconsistent choice
            else:
                x = y[r].copy()
            d = np.diff(x)
            if (d < lower[r] - 1e-10).any() or (d > upper[r] + 1e-10).any():
                continue
            if (x < low[r] - 1e-10).any() or (x > high[r] + 1e-10).any():
                continue
            cost = float(((x - y[r]) ** 2).sum())
            if cost < best_cost:
                best, best_cost = x, cost
        assert best is not None, "the chain set should be nonempty"
        out[r] = best
    return out


def clarabel(y: np.ndarray, lower: np.ndarray, upper: np.ndarray, low: np.ndarray | None,
             high: np.ndarray | None) -> np.ndarray:
    X = cp.Variable(y.shape)
    d = cp.vec(X[:, 1:] - X[:, :-1], order="C")
    x = cp.vec(X, order="C")
    cons = []
    for arr, expr, upper_side in ((upper, d, True), (lower, d, False), (high, x, True), (low, x, False)):
        if arr is None:
            continue
        a = arr.ravel()
        k = np.flatnonzero(np.isfinite(a))
        if k.size:
            cons.append(expr[k] <= a[k] if upper_side else expr[k] >= a[k])
    prob = cp.Problem(cp.Minimize(cp.sum_squares(X - y)), cons)
    try:
        prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-13, tol_gap_rel=1e-13, tol_feas=1e-12, max_iter=300)
    except cp.SolverError:
        prob.solve(solver=cp.CLARABEL, max_iter=500)
    return X.value


def random_chain(rng: np.random.Generator, N: int, n: int, kind: str) -> tuple[np.ndarray, ...]:
    w = rng.uniform(0.0, 0.5, size=(N, n - 1))
    if kind == "symmetric":
        lower, upper = -w, w
    elif kind == "asymmetric":
        lower, upper = -w * rng.uniform(0, 2, size=w.shape), w
    elif kind == "increasing":  # 0 < lower <= upper: the sequence must rise
        lower = 0.2 * w
        upper = lower + rng.uniform(0, 0.3, size=w.shape)
    else:  # some steps unbounded on one or both sides, some equalities (lower == upper)
        lower, upper = -w, w.copy()
        upper[:, ::3] = np.inf
        lower[:, 1::4] = -np.inf
        lower[:, 2::5] = upper[:, 2::5] = 0.1
    return lower, upper


def random_box(rng: np.random.Generator, N: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    c = rng.normal(size=(N, 1))
    half = rng.uniform(0.05, 2.0, size=(N, 1))
    low, high = np.repeat(c - half, n, 1), np.repeat(c + half, n, 1)
    low[:, ::3] = -np.inf  # one-sided on some entries
    high[:, 1::4] = np.inf
    if n > 2:
        low[:, 2] = high[:, 2] = c[:, 0]  # one pinned entry
    return low, high


def feasible_rows(lower: np.ndarray, upper: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    dlo, dhi = chain_domain(lower, upper, low, high)
    return (dlo <= dhi).all(-1)


def check_feasible(x: np.ndarray, y: np.ndarray, lower: np.ndarray, upper: np.ndarray,
                   low: np.ndarray | None = None, high: np.ndarray | None = None) -> None:
    tol = FEAS * (1 + np.abs(y).max())
    d = np.diff(x, axis=-1)
    assert (d >= lower - tol).all() and (d <= upper + tol).all()
    if low is not None:
        assert (x >= low - tol).all() and (x <= high + tol).all()


# -- exactness ------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["symmetric", "asymmetric", "increasing", "unbounded"])
@pytest.mark.parametrize("box", [False, True])
def test_chain_is_the_brute_force_projection(kind: str, box: bool) -> None:
    rng = np.random.default_rng(2 * ["symmetric", "asymmetric", "increasing", "unbounded"].index(kind) + box)
    for n in (2, 3, 4) if box else (2, 3, 4, 5):  # 3^(2n-1) active sets per point with bounds
        N = 8
        lower, upper = random_chain(rng, N, n, kind)
        if box:
            low, high = random_box(rng, N, n)
            keep = feasible_rows(lower, upper, low, high)
            lower, upper, low, high = lower[keep], upper[keep], low[keep], high[keep]
        else:
            low, high = np.full((N, n), -np.inf), np.full((N, n), np.inf)
        y = 10 ** rng.uniform(-1, 1) * rng.normal(size=(lower.shape[0], n))
        if y.shape[0] == 0:
            continue
        ref = brute_force(y, lower, upper, low, high)
        for path in PATHS:
            x = solve(y, lower, upper, low if box else None, high if box else None, path)
            assert np.abs(x - ref).max() <= EXACT * (1 + np.abs(y).max()), (n, kind, path)
            check_feasible(x, y, lower, upper, low, high)


@pytest.mark.parametrize("box", [False, True])
def test_long_chains_match_cvxpy(box: bool) -> None:
    rng = np.random.default_rng(11 + box)
    for n, kind in [(12, "symmetric"), (12, "unbounded"), (24, "asymmetric"), (40, "symmetric")]:
        N = 16
        lower, upper = random_chain(rng, N, n, kind)
        low = high = None
        if box:
            low, high = random_box(rng, N, n)
            keep = feasible_rows(lower, upper, low, high)
            lower, upper, low, high = lower[keep], upper[keep], low[keep], high[keep]
        y = 3.0 * rng.normal(size=(lower.shape[0], n))
        ref = clarabel(y, lower, upper, low, high)
        for path in PATHS:
            x = solve(y, lower, upper, low, high, path)
            assert np.abs(x - ref).max() <= CVX * (1 + np.abs(y).max()), (n, kind, path)
            check_feasible(x, y, lower, upper, low, high)
            # the DP is exact, cvxpy only accurate: the DP is never farther from y
            assert ((x - y) ** 2).sum() <= ((ref - y) ** 2).sum() * (1 + 1e-9) + 1e-12


@pytest.mark.parametrize("path", PATHS)
def test_rate_limit_kkt_certificate(path: str) -> None:
    """Pure rate limits: the multiplier of step t is the running sum of x - y (KKT), so optimality is checkable."""
    rng = np.random.default_rng(5)
    for scale in (0.1, 1.0, 10.0, 1000.0):
        y = scale * rng.normal(size=(64, 12))
        delta = rng.uniform(0.01, 0.4, size=(64, 11))
        x = solve(y, -delta, delta, path=path)
        tol = 1e-11 * (1 + np.abs(y).max())
        lam = np.cumsum(x - y, axis=1)  # lam[:, t-1] multiplies x_t - x_{t-1} <= / >= its bound
        assert np.abs(lam[:, -1]).max() <= tol  # stationarity at the last entry
        d = np.diff(x, axis=1)
        up = lam[:, :-1] > tol
        lo = lam[:, :-1] < -tol
        assert np.abs(d[up] - delta[up]).max(initial=0) <= tol  # positive multiplier: at the upper limit
        assert np.abs(d[lo] + delta[lo]).max(initial=0) <= tol  # negative: at the lower limit
        check_feasible(x, y, -delta, delta)


def test_points_on_the_boundary_are_fixed_points_of_the_programme() -> None:
    """Projections (many steps exactly at a bound, values exactly zero in the programme) project to themselves.

    Calls the programmes directly: project_chain would return a feasible input unchanged before running them.
    """
    from dmpc.constraints.chain import _dp_box, _dp_steps

    rng = np.random.default_rng(9)
    for kind in ("symmetric", "asymmetric", "unbounded"):
        for n in (2, 5, 12, 20):
            lower, upper = random_chain(rng, 64, n, kind)
            y = 3.0 * rng.normal(size=(64, n))
            x = solve(y, lower, upper)
            lo_t, up_t, x_t = torch.as_tensor(lower), torch.as_tensor(upper), torch.as_tensor(x)
            tol = 1e-12 * (1 + np.abs(y).max())
            assert float((_dp_steps(x_t, lo_t, up_t) - x_t).abs().max()) <= tol, (kind, n)
            big = torch.full_like(x_t, 1e6)
            assert float((_dp_box(x_t, lo_t, up_t, -big, big, torch.ones(64, 1, dtype=F64)) - x_t).abs().max()) <= tol
            assert float((_dp_steps(x_t + 1e-9, lo_t, up_t) - (x_t + 1e-9)).abs().max()) <= tol  # shift-invariant
            for r in range(0, 64, 16):  # the compiled programme, past its feasibility shortcut
                out, work = np.empty(n), np.empty((6, 2 + 4 * n))
                for box, lo_e, hi_e in ((False, 0.0, 0.0), (True, -1e6, 1e6)):
                    chain_kernel._dp(x[r], lower[r], upper[r], np.full(n, lo_e), np.full(n, hi_e), 1.0, box, out, work)
                    assert np.abs(out - x[r]).max() <= tol, (kind, n, box)


@pytest.mark.parametrize("path", PATHS)
def test_exact_ties_on_integer_data(path: str) -> None:
    """Integers and half-integers make zeros land exactly on breakpoints and breakpoints coincide."""
    from dmpc.constraints.chain import _dp_box, _dp_steps

    rng = np.random.default_rng(21)
    for n in (3, 4, 5):
        y = rng.integers(-4, 5, size=(40, n)).astype(float)
        w = rng.integers(0, 3, size=(40, n - 1)) / 2.0
        inf = np.full((40, n), np.inf)
        x = solve(y, -w, w, path=path)
        assert np.abs(x - brute_force(y, -w, w, -inf, inf)).max() <= EXACT * (1 + np.abs(y).max())
    # longer chains: the rate-only programme against the one with (inactive) bounds, a separate code path
    for n in (12, 24):
        y = torch.as_tensor(rng.integers(-5, 6, size=(256, n)).astype(float))
        w = torch.as_tensor(rng.integers(0, 3, size=(256, n - 1)) / 2.0)
        big = torch.full_like(y, 1e6)
        a = _dp_steps(y, -w, w)
        b = _dp_box(y, -w, w, -big, big, torch.ones(256, 1, dtype=F64))
        assert float((a - b).abs().max()) <= EXACT * (1 + float(y.abs().max()))


# -- edge cases -----------------------------------------------------------------------------------
@pytest.mark.parametrize("path", PATHS)
def test_edge_cases(path: str) -> None:
    def solve(*args: np.ndarray) -> np.ndarray:
        return globals()["solve"](*args, path=path)

    y = np.array([[0.0, 5.0, -5.0, 1.0]])
    z = np.zeros((1, 3))
    assert np.allclose(solve(y, z, z), np.full((1, 4), y.mean()), atol=1e-12)  # zero rate: all equal, at the mean
    inside = np.array([[0.0, 0.1, 0.0, -0.1]])
    assert np.array_equal(solve(inside, z - 0.2, z + 0.2), inside)  # feasible: unchanged
    one = np.array([[3.0], [-3.0]])
    assert np.array_equal(solve(one, np.zeros((2, 0)), np.zeros((2, 0)), np.full((2, 1), -1.0), np.full((2, 1), 1.0)),
                          np.array([[1.0], [-1.0]]))
    pinned = np.full((1, 4), 0.5)  # every entry pinned by the box: the answer is the box
    x = solve(np.array([[9.0, -9.0, 9.0, -9.0]]), z - 1, z + 1, pinned, pinned)
    assert np.allclose(x, pinned, atol=1e-12)
    assert ChainEngine(z - 0.1, z + 0.1, np.array([[0.0, 0.0, 0.0, 1.0]]), np.array([[0.0, 0.0, 0.0, 1.0]])).empty


def test_any_device_dtype_and_batch_shape() -> None:
    rng = np.random.default_rng(3)
    y = torch.as_tensor(rng.normal(size=(4, 3, 9)))
    d = torch.full((3, 8), 0.1, dtype=F64)
    batched = project_chain(y, -d, d)
    flat = project_chain(y.reshape(12, 9), -d.repeat(4, 1), d.repeat(4, 1)).reshape(4, 3, 9)
    assert torch.allclose(batched, flat, atol=1e-13, rtol=0)
    if torch.cuda.is_available():
        assert torch.allclose(project_chain(y.cuda(), -d.cuda(), d.cuda()).cpu(), batched, atol=1e-12, rtol=0)


# -- the fast projector picks the chain solver for chain-shaped rows -----------------------------
def test_fast_projector_uses_the_chain_solver() -> None:
    names = tuple(f"j{i}" for i in range(4))
    layout = Layout((Field("q", 4, "state", names), Field("a", 4, "action", names)))
    ctx = BuildContext(layout=layout, length=12, dt=0.02)
    cases = {
        "rate_limit": C.rate_limit(ctx, field="a", delta=0.2),
        "rate_limit with gaps": C.rate_limit(ctx, field="a", delta=0.2, steps=[1, 2, 5, 6, 7, 11]),
        "box with rate": C.Intersection([C.box(ctx, field="a", low=-1.0, high=1.0, rate=0.3)]),
        "box and rate_limit, same columns": C.Intersection([C.box(ctx, field="a", low=-0.5, high=[1.0, 2.0, 3.0, 4.0]),
                                                            C.rate_limit(ctx, field="a", delta=0.1)]),
        "box on q and rate on a": C.Intersection([C.box(ctx, field="q", low=-1.0, high=1.0),
                                                  C.rate_limit(ctx, field="a", delta=0.2)]),
    }
    for name, s in cases.items():
        s.check_feasible()
        groups = s.fast_projector().groups
        assert all(isinstance(g, (_ChainGroup, _ClampGroup)) for g in groups), name
        assert any(isinstance(g, _ChainGroup) for g in groups), name
        y = 2.0 * torch.randn(8, 12, layout.dim, dtype=F64, generator=torch.Generator().manual_seed(1))
        fast = s.project_fast(y)
        exact = s.project_cvxpy(y)
        assert float((fast - exact).abs().max()) <= CVX * (1 + float(y.abs().max())), name
        assert float(s.violation(fast).max()) <= FEAS * (1 + float(y.abs().max())), name


def test_a_hot_signature_replays_a_trace_equal_to_eager_bit_for_bit(monkeypatch: pytest.MonkeyPatch) -> None:
    """After HOT_CALLS calls with one signature the programmes run traced: the same numbers, to the bit."""
    from dmpc.constraints import chain, replay

    gen = torch.Generator().manual_seed(7)
    d = torch.full((5, 8), 0.2, dtype=F64)
    low, high = np.full((5, 9), -0.5), np.full((5, 9), 0.5)
    dlo, dhi = (torch.as_tensor(a) for a in chain_domain(-d.numpy(), d.numpy(), low, high))
    scale = torch.full((5, 1), 0.5, dtype=F64)
    ys = [4.0 + torch.randn(7, 5, 9, generator=gen, dtype=F64) for _ in range(replay.HOT_CALLS + 2)]  # all off
    with monkeypatch.context() as m:
        m.setattr(chain, "replay", lambda fn, *args: fn(*args))  # eager only
        ref = [(project_chain(y, -d, d), project_chain(y, -d, d, dlo, dhi, scale)) for y in ys]
    for y, (steps, boxed) in zip(ys, ref, strict=True):
        assert torch.equal(project_chain(y, -d, d), steps)
        assert torch.equal(project_chain(y, -d, d, dlo, dhi, scale), boxed)
    names = {key[0] for key in replay._traces if key[1][0] == (7, 5, 9)}
    assert names == {"_dp_steps", "_dp_box"}


def test_the_compiled_loops_equal_the_torch_programme() -> None:
    """Random chains of every kind (infinite, one-sided, pinned bounds; with and without a box; several
    batch and chain shapes): the CPU's compiled loops and the torch programme agree to round-off."""
    rng = np.random.default_rng(17)
    for trial in range(120):
        C_, n, B = int(rng.integers(1, 5)), int(rng.integers(1, 14)), int(rng.integers(1, 4))
        kind = ["symmetric", "asymmetric", "increasing", "unbounded"][trial % 4]
        lower, upper = random_chain(rng, C_, max(n, 2), kind)
        lower, upper = lower[:, :n - 1], upper[:, :n - 1]
        low = high = None
        if trial % 2:
            low, high = random_box(rng, C_, n)
            if not feasible_rows(lower, upper, low, high).all():
                continue
        engine = ChainEngine(lower, upper, low, high)
        y = torch.as_tensor(10 ** rng.uniform(-1, 1) * rng.normal(size=(B, C_, n)))
        kernel = jit.kernel("dmpc.constraints.chain_kernel", "project_chains")
        assert kernel is not None
        fast = engine._solve_compiled(y, kernel)
        t = engine._tensors(y.device)
        ref = project_chain(y, *t) if engine.box else project_chain(y, t[0], t[1])
        assert float((fast - ref).abs().max()) <= EXACT * (1 + float(y.abs().max())), trial
        assert engine.solve(y).equal(fast)  # the CPU path is the compiled one


def test_compiled_kernels_cache_outside_the_package(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """numba's cache goes to $NUMBA_CACHE_DIR, else $XDG_CACHE_HOME/dmpc/numba: never beside the sources."""
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert jit.cache_dir() == tmp_path / "dmpc" / "numba"
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "elsewhere"))
    assert jit.cache_dir() == tmp_path / "elsewhere"
    import numba

    assert Path(numba.config.CACHE_DIR).resolve() != Path(chain_kernel.__file__).parent.resolve()
    assert not list(Path(chain_kernel.__file__).parent.glob("__pycache__/*.nbi"))


def test_an_unwritable_cache_folder_means_no_cache_not_one_beside_the_sources(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """numba falls back to a __pycache__ beside a kernel's source when its cache folder cannot be made (in an
    editable install: inside the checkout); dmpc compiles uncached instead, and says so once."""
    import importlib.util

    import numba

    monkeypatch.setattr(numba.config, "CACHE_DIR", numba.config.CACHE_DIR)  # restored after the test
    blocker = tmp_path / "a_file"
    blocker.write_text("")  # a folder below a file cannot be made, not even by root
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(blocker / "numba"))
    src = tmp_path / "tiny_kernel.py"
    src.write_text("from dmpc.constraints.jit import njit\n\n\n@njit\ndef add(a, b):\n    return a + b\n")
    spec = importlib.util.spec_from_file_location("tiny_kernel", src)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.add(1, 2) == 3
    assert not list(tmp_path.rglob("*.nbi")) and not list(tmp_path.rglob("*.nbc"))
    assert capsys.readouterr().err.count("cannot cache compiled projections") == 1


def test_without_numba_the_torch_programmes_project_and_say_so_once(monkeypatch: pytest.MonkeyPatch,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    """A broken install (numba missing): one line on stderr, and every projection still exact on the torch path."""
    import importlib

    real = importlib.import_module

    def no_kernels(name: str, *args: object) -> object:
        if name.endswith("_kernel"):
            raise ImportError("No module named 'numba'")
        return real(name, *args)

    jit.kernel.cache_clear()
    monkeypatch.setattr(importlib, "import_module", no_kernels)
    try:
        rng = np.random.default_rng(23)
        lower, upper = random_chain(rng, 6, 12, "asymmetric")
        y = 3.0 * rng.normal(size=(6, 12))
        x = ChainEngine(lower, upper).solve(torch.as_tensor(y)[None]).numpy()[0]
        ChainEngine(lower, upper).solve(torch.as_tensor(y)[None])
        assert np.abs(x - solve(y, lower, upper, path="torch")).max() == 0.0
        err = capsys.readouterr().err
        assert err.count("compiled projections unavailable") == 1 and "numba" in err
    finally:
        jit.kernel.cache_clear()
