"""The denoiser's inference paths (planner.compile): build time, forward time and error against eager.

    python benchmarks/bench_compile.py                                  # go2_walk, trace vs eager, B = 1, 16, 128
    python benchmarks/bench_compile.py --modes trace compile --batches 1 16
    python benchmarks/bench_compile.py --modes compile --freezing       # Inductor with weight freezing

Each mode is built through ``dmpc.diffusion.compiled.compiled_denoiser`` (as ``build_planner`` does)
and warmed up past its checked calls; then the modes are timed interleaved, call by call, in one
process, so that the ratios to eager are fair on a shared machine (absolute times are not). ``err``
is the largest absolute difference from the eager output on the same input. torch.compile takes
about a minute per batch size on a 2-core CPU, which is why this is a benchmark and not a test.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import torch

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
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    if args.freezing:
        import torch._inductor.config as inductor_config

        inductor_config.freezing = True
    model = load_checkpoint(args.checkpoint, device).wrapper.model.eval()
    model.requires_grad_(False)
    H, D = model.horizon, model.dim
    paths: dict[str, torch.nn.Module] = {"eager": model}
    print(f"{args.checkpoint}: (B, {H}, {D}), torch {torch.__version__}, {args.threads} thread(s), {device}"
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
        x = torch.randn((batch, H, D), generator=g, device=device)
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
                    if device.type == "cuda":
                        torch.cuda.synchronize(device)
                    t = time.perf_counter()
                    f(x, k)
                    if device.type == "cuda":
                        torch.cuda.synchronize(device)
                    times[name].append((time.perf_counter() - t) * 1e3)
        eager = statistics.median(times["eager"])
        for name, ts in times.items():
            ms = statistics.median(ts)
            print(f"{batch:>5} {name:<9}{ms:>9.3f}{ms / eager:>9.2f}{err[name]:>10.1e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
