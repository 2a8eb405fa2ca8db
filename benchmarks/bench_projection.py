"""Cost of one constraint projection of B candidates x H steps on a 12-wide field: ms per call.

    python benchmarks/bench_projection.py                      # B = 32, H = 12, CPU, 1 torch thread
    python benchmarks/bench_projection.py --repeats 50 --threads 2
    python benchmarks/bench_projection.py --device cuda --skip-cvxpy

Rows (field ``q``, 12 elements, plus a 3-wide ``v`` the sets do not touch):

* ``box``: -0.8 <= q <= 0.8 (clamp); ``box + rate``: the same plus |q_t - q_t-1| <= 0.3 (forward clamp);
* ``polytope``: 20 random rows A q_t <= b (b > 0), fast (batched ADMM + polish) and cvxpy;
* ``norm_ball p=2`` / ``p=1``: ||q_t - c|| <= 1.5, closed form and cvxpy;
* ``affine_eq``: 3 random rows A q_t = b, closed form and cvxpy;
* ``rate_limit``: |q_t - q_t-1| <= 0.2, fast and cvxpy;
* ``intersection``: polytope (8 rows) + box with rate 0.4 + rate_limit 0.1 on 2 joints (one joint problem).

Every repeat projects a fresh random batch (``--inputs random``: entries ~ N(0, 2^2), so most
candidates violate the set, with many constraints active), or (``--inputs near``, closer to what the
sampler sees after its first denoising steps) the exact projection of such a batch plus N(0, 0.01^2)
noise. The first call of each row (cvxpy compilation, factorizations) is a warm-up and not timed. Columns:
wall-clock p50, p50 CPU time of the calling thread (``time.thread_time``; with one torch thread this
leaves out time lost to other processes on a shared machine; it misses work on other threads, so
read it for the CPU-only rows), ADMM iterations (p50), the max abs difference between the fast and
the cvxpy projection of the same inputs, and the max violation after the fast projection.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

import dmpc.constraints as C
from dmpc.constraints.base import ConstraintSet
from dmpc.layout import Field, Layout
from dmpc.registry import BuildContext


@dataclass
class Row:
    name: str
    path: str
    wall_ms: float
    cpu_ms: float
    iters: str
    err: str
    viol: float


def make_sets(ctx: BuildContext, seed: int) -> dict[str, ConstraintSet]:
    rng = np.random.default_rng(seed)
    A, b = rng.normal(size=(20, 12)), rng.uniform(0.5, 1.5, 20)
    return {
        "box": C.box(ctx, field="q", low=-0.8, high=0.8),
        "box + rate": C.box(ctx, field="q", low=-0.8, high=0.8, rate=0.3),
        "polytope (20 rows)": C.polytope(ctx, field="q", A=A.tolist(), b=b.tolist()),
        "norm_ball p=2": C.norm_ball(ctx, field="q", radius=1.5, center=0.1, p=2),
        "norm_ball p=1": C.norm_ball(ctx, field="q", radius=1.5, p=1),
        "affine_eq (3 rows)": C.affine_eq(ctx, field="q", A=A[:3].tolist(), b=b[:3].tolist()),
        "rate_limit": C.rate_limit(ctx, field="q", delta=0.2),
        "intersection": C.Intersection([
            C.polytope(ctx, field="q", A=A[:8].tolist(), b=b[:8].tolist()),
            C.box(ctx, field="q", low=-0.8, high=0.8, rate=0.4),
            C.rate_limit(ctx, field="q", elements=["j0", "j3"], delta=0.1)]),
    }


def iterations(s: ConstraintSet) -> int | None:
    fast = getattr(s, "_fast", None)
    if fast is None:
        return None
    return max((e.info.iterations for e in fast.engines), default=0)


def time_calls(fn: Callable[[torch.Tensor], torch.Tensor], inputs: list[torch.Tensor],
               after: Callable[[], int | None]) -> tuple[list[torch.Tensor], float, float, list[int]]:
    """Outputs, wall p50 ms, thread-CPU p50 ms and iteration counts; inputs[0] is the untimed warm-up."""
    outs, wall, cpu, its = [], [], [], []
    for i, y in enumerate(inputs):
        if y.device.type == "cuda":
            torch.cuda.synchronize(y.device)
        w0, c0 = time.perf_counter(), time.thread_time()
        out = fn(y)
        if y.device.type == "cuda":
            torch.cuda.synchronize(y.device)
        w1, c1 = time.perf_counter(), time.thread_time()
        if i == 0:
            continue
        outs.append(out)
        wall.append((w1 - w0) * 1e3)
        cpu.append((c1 - c0) * 1e3)
        n = after()
        if n is not None:
            its.append(n)
    return outs, statistics.median(wall), statistics.median(cpu), its


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=20, help="timed calls per row (default 20)")
    ap.add_argument("--batch", type=int, default=32, help="candidates B (default 32)")
    ap.add_argument("--horizon", type=int, default=12, help="steps H (default 12)")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    ap.add_argument("--device", default="cpu", help="torch device of the trajectories (default cpu)")
    ap.add_argument("--dtype", choices=["float32", "float64"], default="float64",
                    help="dtype of the trajectories (the fast paths compute in float64 either way)")
    ap.add_argument("--inputs", choices=["random", "near"], default="random",
                    help="random batches, or exact projections plus small noise (see above)")
    ap.add_argument("--skip-cvxpy", action="store_true", help="time the fast paths only")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    dtype = getattr(torch, args.dtype)
    layout = Layout((Field("q", 12, "state", tuple(f"j{i}" for i in range(12))), Field("v", 3, "state")))
    ctx = BuildContext(layout=layout, horizon=args.horizon, dt=0.02, device=args.device)
    gen = torch.Generator().manual_seed(args.seed)
    raw = [(2.0 * torch.randn(args.batch, args.horizon, layout.dim, generator=gen)).to(args.device, dtype)
           for _ in range(args.repeats + 1)]
    rows: list[Row] = []
    for name, s in make_sets(ctx, args.seed).items():
        s.check_feasible()
        if args.inputs == "near":
            exact = getattr(s, "project_cvxpy", s.project)
            inputs = [exact(y) + 0.01 * torch.randn(y.shape, generator=gen).to(y) for y in raw]
        else:
            inputs = raw
        fast_outs, wall, cpu, its = time_calls(s.project, inputs, lambda s=s: iterations(s))
        viol = max(float(s.violation(o).max()) for o in fast_outs)
        exact_path = getattr(s, "project_cvxpy", None)
        is_box = isinstance(s, C.Box)
        label = "closed form" if is_box or isinstance(s, (C.NormBall, C.AffineEq)) else "fast"
        if is_box and s.rate is not None:
            label = "forward clamp"
        err = "-"
        if exact_path is not None and not args.skip_cvxpy:
            cvx_outs, c_wall, c_cpu, _ = time_calls(exact_path, inputs, lambda: None)
            if not (is_box and s.rate is not None):  # the forward clamp is not the Euclidean projection
                diffs = [float((f.double() - c.double()).abs().max()) for f, c in zip(fast_outs, cvx_outs, strict=True)]
                err = f"{max(diffs):.1e}"
        its_s = f"{statistics.median(its):.0f}" if its else "-"
        rows.append(Row(name, label, wall, cpu, its_s, err, viol))
        if exact_path is not None and not args.skip_cvxpy and not is_box:
            rows.append(Row(name, "cvxpy", c_wall, c_cpu, "-", "-", max(float(s.violation(o).max()) for o in cvx_outs)))
    title = (f"projection of B={args.batch} x H={args.horizon} on a 12-wide field, {args.inputs} inputs, "
             f"{args.device}, {args.dtype}, {args.threads} torch thread(s), {args.repeats} repeats")
    header = ["set", "path", "wall p50 ms", "cpu p50 ms", "ADMM iters", "max |fast-cvxpy|", "max violation"]
    cells = [[r.name, r.path, f"{r.wall_ms:.2f}", f"{r.cpu_ms:.2f}", r.iters, r.err, f"{r.viol:.1e}"] for r in rows]
    try:
        from rich.console import Console
        from rich.table import Table
    except ImportError:
        print(title)
        widths = [max(len(h), *(len(c[i]) for c in cells)) for i, h in enumerate(header)]
        print("  ".join(h.ljust(w) for h, w in zip(header, widths, strict=True)))
        for c in cells:
            print("  ".join(v.ljust(w) for v, w in zip(c, widths, strict=True)))
        return
    table = Table(title=title)
    for h in header:
        table.add_column(h, justify="left" if h in ("set", "path") else "right")
    for c in cells:
        table.add_row(*c)
    Console(width=max(140, Console().width)).print(table)


if __name__ == "__main__":
    main()
