"""The denoiser's inference paths (planner.compile): build time, forward time and error against eager.

    python benchmarks/bench_compile.py                                  # go2_walk, trace vs eager, B = 1, 16, 128
    python benchmarks/bench_compile.py --modes trace compile --batches 1 16
    python benchmarks/bench_compile.py --modes compile --freezing       # Inductor with weight freezing
    python benchmarks/bench_compile.py --task tasks/walk.yaml --batches 1 16 --plans 200   # + whole plans

Each mode is built through ``dmpc.diffusion.compiled.compiled_denoiser`` (as ``build_planner`` does)
and warmed up past its checked calls; then the modes are timed interleaved, call by call, in one
process, so that the ratios to eager are fair on a shared machine (absolute times are not). ``err``
is the largest absolute difference from the eager output on the same input. torch.compile takes
about a minute per batch size on a 2-core CPU, which is why this is a benchmark and not a test.

``--task`` also times whole warm config-E plans (N = 16, one env: the previous plan shifted by
H - D = 8 rows, m = 7 steps skipped, the prior's tail) with the task's rewards and constraints, one
plan per path in turn, and prints plan p50 / p99, the plan's ratio to eager, and plan / (model calls
x forward) with the forwards timed in the same loop (3 calls at B = 16 and the tail's at B = 1).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import torch
from timing import timed_ms

from dmpc.diffusion.compiled import CHECKED_CALLS, COMPILE_MODES, CompiledDenoiser, compiled_denoiser
from dmpc.io.checkpoint import load_checkpoint


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default="dmpc/assets/go2_walk")
    ap.add_argument("--modes", nargs="+", default=["trace"], choices=[m for m in COMPILE_MODES if m != "eager"])
    ap.add_argument("--batches", nargs="+", type=int, default=[1, 16, 128])
    ap.add_argument("--repeats", type=int, default=3000, help="calls per mode, divided by the batch size")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--freezing", action="store_true", help="torch._inductor.config.freezing = True for compile")
    ap.add_argument("--task", help="also time warm config-E plans with this task's rewards and constraints")
    ap.add_argument("--plans", type=int, default=200, help="warm plans per path with --task")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    if args.freezing:
        import torch._inductor.config as inductor_config

        inductor_config.freezing = True
    model = load_checkpoint(args.checkpoint, device).wrapper.model.eval()
    model.requires_grad_(False)
    L, D = model.length, model.dim
    paths: dict[str, torch.nn.Module] = {"eager": model}
    print(f"{args.checkpoint}: (B, {L}, {D}), torch {torch.__version__}, {args.threads} thread(s), {device}"
          f"{', inductor freezing' if args.freezing else ''}")
    for mode in args.modes:
        fast = compiled_denoiser(model, mode)
        t0 = time.perf_counter()
        assert isinstance(fast, CompiledDenoiser)
        fast.prepare(tuple(args.batches), device, torch.float32)
        status = "ok" if fast.mode != "eager" else f"FELL BACK ({fast.failure})"
        print(f"{mode}: built and checked for B = {args.batches} in {time.perf_counter() - t0:.1f} s ({status})")
        paths[mode] = fast
    print(f"{'B':>5} {'path':<9}{'ms':>9}{'/ eager':>9}{'err':>10}")
    for batch in args.batches:
        g = torch.Generator(device=device).manual_seed(batch)
        x = torch.randn((batch, L, D), generator=g, device=device)
        k = torch.randint(1, 11, (batch,), generator=g, device=device)
        times: dict[str, list[float]] = {name: [] for name in paths}
        with torch.no_grad():
            ref = model(x, k)
            err = {name: float((f(x, k) - ref).abs().max()) for name, f in paths.items()}
            for _ in range(CHECKED_CALLS + 3):
                for f in paths.values():
                    f(x, k)
            for _ in range(max(20, args.repeats // batch)):
                for name, f in paths.items():
                    times[name].append(timed_ms(f, x, k, device=device))
        eager = statistics.median(times["eager"])
        for name, ts in times.items():
            ms = statistics.median(ts)
            print(f"{batch:>5} {name:<9}{ms:>9.3f}{ms / eager:>9.2f}{err[name]:>10.1e}")
    if args.task:
        time_plans(args, model, paths, device)
    return 0


def time_plans(args: argparse.Namespace, model: torch.nn.Module, paths: dict[str, torch.nn.Module],
               device: torch.device) -> None:
    """Warm config-E plans under each path in turn (see the module docstring)."""
    from dmpc.apps.planner import make_scheduler
    from dmpc.diffusion import DenoiserWrapper
    from dmpc.io.checkpoint import load_checkpoint as load
    from dmpc.sampler import DiffusionSampler
    from dmpc.task import load_task

    ckpt = load(args.checkpoint, device)
    task = load_task(args.task, [])
    p = task.spec.planner
    layout, H = ckpt.layout, ckpt.horizon
    objective = task.build_objective(layout, H + 1, ckpt.dt, device=str(device))
    samplers = {name: DiffusionSampler(DenoiserWrapper(m, ckpt.wrapper.normalizer), make_scheduler(task, ckpt),
                                       objective.reward, objective.constraints, layout, ckpt.dt,
                                       n_candidates=p.n_candidates, guidance_scale=p.guidance_scale,
                                       guidance=p.guidance, projection=p.projection, warm_tail=p.warm_tail)
                for name, m in paths.items()}
    s0 = ckpt.wrapper.normalizer.offset[layout.indices("state")].reshape(1, -1).to(device)
    gen = torch.Generator(device=device).manual_seed(0)
    shift = H - p.replan_margin
    warm = samplers["eager"].plan(s0, generator=gen).trajectory
    warm = torch.cat([warm[:, shift:], warm[:, -1:].expand(-1, shift, -1)], dim=1)  # the shifted previous plan
    rows = H + 1 - shift
    N, L, D = p.n_candidates, H + 1, layout.dim
    xb, kb = torch.randn(N, L, D, device=device), torch.full((N,), 5, dtype=torch.long, device=device)
    x1, k1 = xb[:1].clone(), kb[:1].clone()
    times: dict[str, dict[str, list[float]]] = {n: {"plan": [], "fb": [], "f1": []} for n in samplers}

    for i in range(args.plans + 5):
        for name, sampler in samplers.items():
            t_plan = timed_ms(sampler.plan, s0, device=device, warm_start=warm, skip_steps=p.cache_skip,
                              generator=gen, warm_rows=rows)
            with torch.no_grad():
                t_fb = timed_ms(paths[name], xb, kb, device=device)
                t_f1 = timed_ms(paths[name], x1, k1, device=device)
            if i >= 5:
                for key, v in (("plan", t_plan), ("fb", t_fb), ("f1", t_f1)):
                    times[name][key].append(v)
    steps = len(samplers["eager"].scheduler.timesteps_from(p.cache_skip))
    eager_p50 = statistics.median(times["eager"]["plan"])
    print(f"\nwarm config-E plans ({args.task}, N = {N}, m = {p.cache_skip}: {steps} steps at B = {N} + the tail at "
          f"B = 1), {args.plans} per path, interleaved")
    print(f"{'path':<9}{'plan p50':>10}{'plan p99':>10}{'/ eager':>9}{'fwd B=N':>9}{'fwd B=1':>9}{'plan/model':>12}")
    for name, t in times.items():
        p50 = statistics.median(t["plan"])
        p99 = sorted(t["plan"])[int(0.99 * (len(t["plan"]) - 1))]
        fb, f1 = statistics.median(t["fb"]), statistics.median(t["f1"])
        print(f"{name:<9}{p50:>10.2f}{p99:>10.2f}{p50 / eager_p50:>9.2f}{fb:>9.2f}{f1:>9.2f}"
              f"{p50 / (steps * fb + f1):>12.2f}")


if __name__ == "__main__":
    sys.exit(main())
