"""Cost and accuracy of every shipped constraint projection: fast path vs exact (cvxpy) path vs the old fast path.

    python benchmarks/bench_projection.py                           # B = 1, 16, 256; Go2 layout, H = 12, 1 thread
    python benchmarks/bench_projection.py --batch 16 --repeats 50 --skip-old
    python benchmarks/bench_projection.py --inputs near             # projections of the sets plus N(0, 0.01^2)
    python benchmarks/bench_projection.py --device cuda --skip-cvxpy
    python benchmarks/bench_projection.py --stress 30               # the exact path: failures and accuracy

The trajectories are (B, 12, 60) on the Go2 layout (48 state columns, the 12-wide action), i.e. the
planner's H = 11 plus the current step. Rows: the shipped snippets and the intersections the
shipped tasks compose (``constraints/*.yaml``, ``tasks/*.yaml``), and one of every other built-in
type on the action: a box with a rate (exact, as an intersection), a 30-row polytope, 2- and 1-norm
balls, 3 affine equalities, and the polytope intersected with a 2-ball. On the CPU the rate-limit, polytope
and polytope + ball rows run the numba-compiled kernels (``dmpc/constraints/jit.py``; compiled once per
machine before the first timed call); ``--device cuda`` times the batched torch programmes and the ADMM.

Every timed call projects a fresh batch (``--inputs random``: every entry ~ N(0, 2^2), so most
candidates violate the set with many constraints active); the first call of each row (cvxpy
compilation, factorizations) is an untimed warm-up. Times are p50 of the calling thread's CPU time
(``time.thread_time``: on a shared machine it leaves out time lost to other processes; with one
torch thread it is the work done) and p50 wall time. Ratios from the same run: fast / exact, new /
old (the old fast path: every set with rows through the batched ADMM, as before the chain, clamp and
polytope solvers; closed forms are unchanged, shown as "="), and fast / GEMM (the time of one 256^3 float32
matmul measured at start, so rows compare across machines). Errors: the largest |fast - exact| over
the inputs both paths saw, and the largest violation of the fast outputs. The exact path is timed up
to ``--exact-max-batch`` (64): cvxpy's compilation of the stacked 2-ball problem took 10 s and
1.8 GB at B = 64 and was killed for memory at B = 256.

``--stress N`` runs N calls of the exact path per set and batch size (B = 1 and 16), cycling inputs
outside, exactly on the boundary (fast projections of outside points), nudged off the boundary
(+ N(0, 1e-9)) and inside; then N first calls (fresh sets, cold compile) of a polytope and a 2-ball
at B = 1; then N plans of a sampler-like loop (project, nudge by N(0, 1e-3^2), project again). It
counts failures (a DmpcError) and the largest |exact path - fast path| / (1 + max |y|). It uses only
``project_cvxpy`` and ``project_fast``, so it also measures older versions of the package.
"""

from __future__ import annotations

import argparse
import collections
import statistics
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import yaml

import dmpc.constraints as C
from dmpc.constraints.base import ConstraintSet
from dmpc.errors import DmpcError
from dmpc.registry import BuildContext, get
from dmpc.robots.go2.constants import layout as go2_layout

REPO = Path(__file__).resolve().parent.parent
H = 12


def snippet(ctx: BuildContext, name: str) -> ConstraintSet:
    """A shipped constraint snippet, bound as the task loader binds it."""
    spec = yaml.safe_load((REPO / "constraints" / f"{name}.yaml").read_text())
    s = get("constraint", spec["type"]).bind(ctx, spec["params"], f"constraints.{name}")
    s.name = name
    return s


def build(ctx: BuildContext, kind: str, **params: object) -> ConstraintSet:
    return get("constraint", kind).bind(ctx, params, f"constraints.{kind}")


def make_sets(ctx: BuildContext, seed: int = 0) -> dict[str, Callable[[], ConstraintSet]]:
    rng = np.random.default_rng(seed)
    A, b = rng.normal(size=(30, 12)), rng.uniform(0.5, 1.5, 30)

    def poly() -> ConstraintSet:
        return build(ctx, "polytope", field="action", A=A.tolist(), b=b.tolist())

    return {
        "box (joint_limits)": lambda: snippet(ctx, "joint_limits"),
        "rate_limit (action_rate)": lambda: snippet(ctx, "action_rate"),
        "joint_limits + action_rate": lambda: C.Intersection([snippet(ctx, "joint_limits"),
                                                              snippet(ctx, "action_rate")]),
        "joint_limits + rear_calf_box": lambda: C.Intersection([snippet(ctx, "joint_limits"),
                                                                snippet(ctx, "rear_calf_box_neg")]),
        "joint_limits + qdot_limit": lambda: C.Intersection([snippet(ctx, "joint_limits"), snippet(ctx, "qdot_limit")]),
        "box with rate (exact)": lambda: C.Intersection([build(ctx, "box", field="action", low=-3.0, high=3.0,
                                                               rate=0.2)]),
        "polytope 30x12": poly,
        "norm_ball p=2": lambda: build(ctx, "norm_ball", field="action", radius=1.5, center=0.1, p=2),
        "norm_ball p=1": lambda: build(ctx, "norm_ball", field="action", radius=2.0, p=1),
        "affine_eq 3x12": lambda: build(ctx, "affine_eq", field="action", A=A[:3].tolist(), b=b[:3].tolist()),
        "polytope 30x12 + 2-ball": lambda: C.Intersection([poly(), build(ctx, "norm_ball", field="action",
                                                                          radius=1.2, p=2)]),
    }


# -- timing ---------------------------------------------------------------------------------------
def timed(fn: Callable[[torch.Tensor], torch.Tensor],
          inputs: list[torch.Tensor]) -> tuple[list[torch.Tensor], float, float]:
    """Outputs (of the timed calls), p50 thread-CPU ms and p50 wall ms; inputs[0] is an untimed warm-up."""
    outs, cpu, wall = [], [], []
    for i, y in enumerate(inputs):
        sync(y)
        w0, c0 = time.perf_counter(), time.thread_time()
        out = fn(y)
        sync(y)
        w1, c1 = time.perf_counter(), time.thread_time()
        if i:
            outs.append(out)
            cpu.append((c1 - c0) * 1e3)
            wall.append((w1 - w0) * 1e3)
    return outs, statistics.median(cpu), statistics.median(wall)


def sync(y: torch.Tensor) -> None:
    if y.device.type == "cuda":
        torch.cuda.synchronize(y.device)


def gemm_ms(device: str) -> float:
    """p50 ms of one 256 x 256 x 256 float32 matmul on ``device``."""
    a = torch.randn(256, 256, device=device)
    b = torch.randn(256, 256, device=device)
    _, cpu, wall = timed(lambda y: a @ y, [b] * 51)
    return wall if device != "cpu" else cpu


def old_fast_path(s: ConstraintSet, ctx: BuildContext) -> Callable[[torch.Tensor], torch.Tensor] | None:
    """The fast path as it was: every set with rows through the batched ADMM. None where it is unchanged."""
    from dmpc.constraints.fast_projection import FastProjector

    members = s.members if isinstance(s, C.Intersection) else [s]
    if not isinstance(s, C.Intersection) and isinstance(s, (C.Box, C.NormBall, C.AffineEq)):
        return None  # closed forms, untouched
    blocks = [b for m in members for b in m.blocks()]  # type: ignore[attr-defined]
    proj = FastProjector(blocks, ctx.length, ctx.layout.dim, structured=False)
    return proj.project


@dataclass
class Row:
    name: str
    B: int
    fast_cpu: float
    fast_wall: float
    exact: float | None
    old: float | None
    err: float | None
    viol: float


def run_table(args: argparse.Namespace) -> None:
    device, dtype = args.device, getattr(torch, args.dtype)
    lay = go2_layout()
    ctx = BuildContext(layout=lay, length=H, dt=0.02, device=device)
    gemm = gemm_ms(device)
    y0 = torch.randn(16, H, lay.dim, device=device)
    _, op_cpu, op_wall = timed(lambda y: y + y, [y0] * 201)
    op_us = 1e3 * (op_cpu if device == "cpu" else op_wall)
    gen = torch.Generator().manual_seed(args.seed)
    rows: list[Row] = []
    batches = [args.batch] if args.batch else [1, 16, 256]
    for name, make in make_sets(ctx, args.seed).items():
        s = make()
        s.check_feasible()
        for B in batches:
            repeats = args.repeats if B <= 16 else max(3, args.repeats // 4)
            raw = [(2.0 * torch.randn(B, H, lay.dim, generator=gen, dtype=torch.float64)).to(device, dtype)
                   for _ in range(repeats + 1)]
            if args.inputs == "near":
                raw = [s.project(y) + 0.01 * torch.randn(y.shape, generator=gen, dtype=torch.float64).to(y)
                       for y in raw]
            fast_outs, fast_cpu, fast_wall = timed(s.project, raw)
            viol = max(float(s.violation(o).max()) for o in fast_outs)
            exact = err = None
            if not args.skip_cvxpy and args.exact_max_batch >= B:
                n_exact = min(len(raw), 6 if B <= 16 else 3)
                exact_outs, e_cpu, e_wall = timed(s.project_cvxpy, raw[:n_exact])  # type: ignore[attr-defined]
                exact = e_wall  # cvxpy works in other threads too: wall time
                err = max(float((f.double() - e.double()).abs().max())
                          for f, e in zip(fast_outs, exact_outs, strict=False))
            old = None
            old_fn = None if args.skip_old else old_fast_path(s, ctx)
            if old_fn is not None:
                n_old = min(len(raw), 6 if B <= 16 else 3)
                _, old, _ = timed(old_fn, raw[:n_old])
            rows.append(Row(name, B, fast_cpu, fast_wall, exact, old, err, viol))
            print(f"  {name} B={B}: {fast_cpu:.3f} ms", flush=True)
    torch_threads = torch.get_num_threads()
    print(f"\nprojection of B x {H} x {lay.dim} trajectories (Go2 layout), {args.inputs} inputs, {device}, "
          f"{args.dtype}, {torch_threads} torch thread(s); one 256^3 fp32 GEMM = {gemm:.3f} ms "
          f"({2 * 256 ** 3 / gemm / 1e6:.1f} GFLOP/s), one small tensor op (16x12x60 add) = {op_us:.1f} us\n")
    print("| constraint | B | fast ms (cpu) | fast ms (wall) | exact ms | fast / exact | old ms | new / old | "
          "fast / GEMM | max abs(fast - exact) | max violation |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    def f(v: float | None, fmt: str) -> str:
        return "-" if v is None else fmt.format(v)

    for r in rows:
        same = r.old is None and not args.skip_old  # closed form, unchanged
        print(f"| {r.name} | {r.B} | {r.fast_cpu:.3f} | {r.fast_wall:.3f} | {f(r.exact, '{:.1f}')} | "
              f"{f(None if r.exact is None else r.fast_cpu / r.exact, '{:.4f}')} | "
              f"{'=' if same else f(r.old, '{:.2f}')} | "
              f"{'1' if same else f(None if r.old is None else r.fast_cpu / r.old, '{:.3f}')} | "
              f"{r.fast_cpu / gemm:.2f} | {f(r.err, '{:.1e}')} | {r.viol:.1e} |")


# -- stress of the exact path ---------------------------------------------------------------------
def run_stress(args: argparse.Namespace) -> None:
    warnings.filterwarnings("ignore")
    lay = go2_layout()
    ctx = BuildContext(layout=lay, length=H, dt=0.02)
    sets = {k: v for k, v in make_sets(ctx, args.seed).items() if k not in ("box (joint_limits)",)}
    fails: collections.Counter[tuple[str, int, str]] = collections.Counter()
    calls: collections.Counter[tuple[str, int, str]] = collections.Counter()
    worst: dict[tuple[str, int, str], float] = collections.defaultdict(float)
    first_error: dict[str, str] = {}
    gen = torch.Generator().manual_seed(args.seed)
    kinds = ("outside", "boundary", "nudged", "inside")

    def exact_call(key: tuple[str, int, str], s: ConstraintSet, y: torch.Tensor) -> torch.Tensor | None:
        calls[key] += 1
        try:
            out = s.project_cvxpy(y)  # type: ignore[attr-defined]
        except DmpcError as exc:
            fails[key] += 1
            first_error.setdefault(key[0], str(exc)[:160])
            return None
        ref = s.project_fast(y)  # type: ignore[attr-defined]
        worst[key] = max(worst[key], float((out - ref).abs().max()) / (1 + float(y.abs().max())))
        return out

    for name, make in sets.items():
        s = make()
        for B in (1, 16):
            for i in range(args.stress):
                kind = kinds[i % len(kinds)]
                y = 2.0 * torch.randn(B, H, lay.dim, generator=gen, dtype=torch.float64)
                if kind != "outside":
                    on = s.project_fast(y)  # type: ignore[attr-defined]
                    if kind == "boundary":
                        y = on
                    elif kind == "nudged":
                        y = on + 1e-9 * torch.randn(y.shape, generator=gen, dtype=torch.float64)
                    else:
                        y = 0.5 * on + 0.5 * s.project_fast(0.05 * y)  # type: ignore[attr-defined]
                exact_call((name, B, kind), s, y)
        print(f"  {name}: done", flush=True)
    rng = np.random.default_rng(args.seed)
    for _ in range(args.stress):  # first calls: a fresh polytope + ball each time, B = 1
        A, b = rng.normal(size=(8, 12)), rng.uniform(0.5, 1.5, 8)
        s = C.Intersection([build(ctx, "polytope", field="action", A=A.tolist(), b=b.tolist(), method="cvxpy"),
                            build(ctx, "norm_ball", field="action", radius=float(rng.uniform(0.6, 2.0)),
                                  method="cvxpy")])
        y = 2.0 * torch.randn(1, H, lay.dim, generator=gen, dtype=torch.float64)
        exact_call(("polytope 8x12 + 2-ball, fresh", 1, "first call"), s, y)
    s = sets["polytope 30x12 + 2-ball"]()
    y = 2.0 * torch.randn(16, H, lay.dim, generator=gen, dtype=torch.float64)
    for _ in range(args.stress):  # sampler-like plans
        out = exact_call(("polytope 30x12 + 2-ball, plans", 16, "project, nudge, repeat"), s, y)
        x = out if out is not None else s.project_fast(y)  # type: ignore[attr-defined]
        y = x + 1e-3 * torch.randn(x.shape, generator=gen, dtype=torch.float64)
        y[:, 0] = x[:, 0]
    print("\n| set | B | inputs | calls | failures | max abs(exact - fast) / (1 + max abs(y)) |")
    print("|---|---|---|---|---|---|")
    for key in sorted(calls):
        print(f"| {key[0]} | {key[1]} | {key[2]} | {calls[key]} | {fails[key]} | {worst[key]:.1e} |")
    print(f"\nfailures: {sum(fails.values())} of {sum(calls.values())} calls")
    for name, msg in first_error.items():
        print(f"  first failure of {name}: {msg}")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=20, help="timed calls per row (default 20; a quarter at B = 256)")
    ap.add_argument("--batch", type=int, default=0, help="one batch size B (default: 1, 16 and 256)")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    ap.add_argument("--device", default="cpu", help="torch device of the trajectories (default cpu)")
    ap.add_argument("--dtype", choices=["float32", "float64"], default="float32",
                    help="dtype of the trajectories, as the sampler passes them (default float32)")
    ap.add_argument("--inputs", choices=["random", "near"], default="random",
                    help="random batches, or the sets' projections plus small noise (see above)")
    ap.add_argument("--skip-cvxpy", action="store_true", help="do not time the exact path")
    ap.add_argument("--skip-old", action="store_true", help="do not time the old fast path")
    ap.add_argument("--exact-max-batch", type=int, default=64, metavar="B",
                    help="time the exact path only up to this batch size (default 64: compiling the 2-ball "
                         "problem for 256 candidates takes more memory than a 24 GiB machine has)")
    ap.add_argument("--stress", type=int, default=0, metavar="N", help="stress the exact path with N calls per case")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.stress:
        run_stress(args)
    else:
        run_table(args)


if __name__ == "__main__":
    main()
