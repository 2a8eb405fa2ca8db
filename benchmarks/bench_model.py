"""Forward latency, parameter count and checkpoint size of the denoisers.

    python benchmarks/bench_model.py                      # U-Net, B = 16 and 256, H + 1 = 12, D = 60, CPU
    python benchmarks/bench_model.py --models unet transformer --threads 1 --device cpu
    python benchmarks/bench_model.py --kwargs '{"channels": 24}'
    python benchmarks/bench_model.py --quality --models unet transformer --steps 1000   # point-mass quality

Latency is the wall time of one ``model(x_k, k)`` call under ``torch.inference_mode`` (median and
10th percentile over ``--repeats`` calls after ``--warmup`` calls; CUDA calls are synchronized).
The checkpoint size is that of a real ``save_checkpoint`` (raw + EMA weights, normalizer, JSON).

``--quality`` trains each model with ``dmpc.apps.train.train_on_windows`` on the scripted 2-D point mass
(dmpc.robots.point_mass.dynamics, H + 1 = 12, D = 6) for ``--steps`` steps, then reports the held-out x0 loss
and the dynamics residual ``|s_{t+1} - f(s_t, a_t)|`` of 256 DDPM samples (K = 10, EMA weights,
first state imposed as the sampler does) -- 0 for real data.

"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import torch
from timing import timed_ms

from dmpc.device import resolve_device
from dmpc.diffusion import DDPMScheduler, DenoiserWrapper, Normalizer
from dmpc.io.checkpoint import CheckpointMeta, save_checkpoint
from dmpc.layout import Field, Layout
from dmpc.models import build_model, num_parameters


def latency(model: torch.nn.Module, batch: int, length: int, dim: int, device: torch.device, warmup: int,
            repeats: int) -> tuple[float, float]:
    """(median, p10) milliseconds of one forward call."""
    x = torch.randn(batch, length, dim, device=device)
    k = torch.randint(1, 11, (batch,), device=device)
    times: list[float] = []
    with torch.inference_mode():
        for i in range(warmup + repeats):
            ms = timed_ms(model, x, k, device=device)
            if i >= warmup:
                times.append(ms)
    times.sort()
    return statistics.median(times), times[max(0, len(times) // 10 - 1)]


def checkpoint_mb(model: torch.nn.Module, horizon: int, dim: int) -> float:
    layout = Layout((Field("x", dim, "state"),))
    wrapper = DenoiserWrapper(model, Normalizer(torch.zeros(dim), torch.ones(dim)))
    with tempfile.TemporaryDirectory() as tmp:
        paths = save_checkpoint(Path(tmp) / "bench", wrapper, DDPMScheduler(10),
                                CheckpointMeta(layout=layout, horizon=horizon, dt=0.02), ema=model)
        return (paths.weights.stat().st_size + paths.meta.stat().st_size) / 1e6


def quality(name: str, kwargs: dict[str, Any], steps: int, device: torch.device,
            seed: int = 0) -> tuple[float, float, float]:
    """(val x0 loss, mean dynamics residual of samples, train seconds) on the point-mass toy."""
    from dmpc.apps.train import TrainConfig, train_on_windows
    from dmpc.robots.point_mass.dynamics import PointMass, make_windows

    system = PointMass()
    gen = torch.Generator().manual_seed(seed)
    episodes = system.generate_episodes(256, 64, gen)
    windows = make_windows(episodes, 12, 1)
    ids = torch.arange(256).repeat_interleave(64 - 12 + 1)
    with tempfile.TemporaryDirectory() as tmp:
        cfg = TrainConfig(out=tmp, horizon=11, steps=steps, batch_size=128, lr=1e-3, warmup_steps=100,
                          log_every=max(1, steps // 10), val_every=steps, save_every=steps, model=name,
                          model_kwargs=kwargs, device=str(device), seed=seed)
        t = time.perf_counter()
        result = train_on_windows(windows, system.layout, cfg, dt=system.dt, episode_ids=ids)
        seconds = time.perf_counter() - t
    wrapper = result.ema_wrapper.eval()
    sched = DDPMScheduler(10)
    held_out = windows[ids >= 230][:: 7][:256].to(device)
    s0 = wrapper.normalize(held_out)[:, 0, :4]
    g = torch.Generator(device=device).manual_seed(seed + 1)
    x = torch.randn(held_out.shape, generator=g, device=device)
    with torch.inference_mode():
        for k in sched.timesteps.tolist():
            x[:, 0, :4] = s0
            kk = torch.full((x.shape[0],), k, device=device, dtype=torch.long)
            x = sched.step(wrapper.model(x, kk), k, x, generator=g)
        x[:, 0, :4] = s0
        residual = float(system.dynamics_residual(wrapper.unnormalize(x).cpu()).mean())
    return float(result.val_loss or float("nan")), residual, seconds


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", nargs="+", default=["unet"])
    ap.add_argument("--batch", nargs="+", type=int, default=[16, 256])
    ap.add_argument("--horizon", type=int, default=11, help="H; the model sees H + 1 steps")
    ap.add_argument("--dim", type=int, default=60)
    ap.add_argument("--kwargs", default="{}", help="JSON model arguments")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: leave torch's default)")
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=100)
    ap.add_argument("--quality", action="store_true", help="train on the point-mass toy and compare quality")
    ap.add_argument("--steps", type=int, default=1000, help="training steps for --quality")
    args = ap.parse_args(argv)

    if args.threads > 0:
        torch.set_num_threads(args.threads)
    device = resolve_device(args.device)
    kwargs = json.loads(args.kwargs)
    if args.quality:
        print(f"point-mass quality, {args.steps} steps, batch 128, device {device}, threads {torch.get_num_threads()}")
        from dmpc.robots.point_mass.dynamics import PointMass

        data = PointMass().generate_episodes(64, 64, torch.Generator().manual_seed(0))
        step = float((data[:, 1:, :4] - data[:, :-1, :4]).norm(dim=-1).mean())
        print(f"(scale: mean |s_t+1 - s_t| of the data = {step:.4f}; the residual of real data is 0)")
        print(f"{'model':<12} {'params':>10} {'val x0 loss':>12} {'dyn residual':>13} {'train s':>8}")
        for name in args.models:
            n = num_parameters(build_model(name, 12, 6, **kwargs))
            val, res, sec = quality(name, kwargs, args.steps, device)
            print(f"{name:<12} {n:>10,} {val:>12.4f} {res:>13.4f} {sec:>8.1f}")
        return 0
    print(f"device {device}, torch {torch.__version__}, threads {torch.get_num_threads()}, "
          f"H + 1 = {args.horizon + 1}, D = {args.dim}")
    print(f"{'model':<12} {'params':>10} {'ckpt MB':>8} {'B':>5} {'median ms':>10} {'p10 ms':>8}")
    for name in args.models:
        torch.manual_seed(0)
        model = build_model(name, args.horizon + 1, args.dim, **kwargs).to(device).eval()
        n = num_parameters(model)
        mb = checkpoint_mb(model.cpu(), args.horizon, args.dim)
        model.to(device)
        for b in args.batch:
            med, p10 = latency(model, b, args.horizon + 1, args.dim, device, args.warmup, args.repeats)
            print(f"{name:<12} {n:>10,} {mb:>8.2f} {b:>5} {med:>10.2f} {p10:>8.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
