"""Cost of one ``DiffusionSampler.plan`` on the point-mass toy: ms per plan, p50 / p99.

    python benchmarks/bench_sampler.py                          # N = 16, 64, 256; CPU, 1 thread
    python benchmarks/bench_sampler.py --device cuda --candidates 64 256 1024
    python benchmarks/bench_sampler.py --threads 2 --repeats 100 --train-steps 0

Rows: DDPM K = 10 from noise, DDPM K = 10 warm-started with m = 7 (3 steps), DDIM 3 steps from noise;
each with reward guidance off and on (lambda = 1), one environment (E = 1), no constraint set.
The model is the toy MLP denoiser (L = 10 rows, i.e. H = 9, D = 6), briefly trained on scripted data (timing does not
depend on the weights; ``--train-steps 0`` skips training). A plan includes the final ranking and the
one host sync of the non-finite check; CUDA plans are additionally synchronized before the clock stops.
Columns: wall-clock p50 / p99, and the p50 CPU time of the calling thread (``time.thread_time``; with
one torch thread on CPU this excludes time lost to other processes on a shared machine).
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass

import numpy as np
import torch

from dmpc.diffusion import DDIMScheduler, DDPMScheduler, DenoiserWrapper, MLPDenoiser, Normalizer, fit
from dmpc.layout import Trajectory
from dmpc.robots.point_mass import DT, generate_dataset, point_mass_layout
from dmpc.sampler import DiffusionSampler

L = 10  # rows of a trajectory (the planner horizon H = L - 1)


@dataclass
class _Result:
    total: torch.Tensor
    terms: dict[str, torch.Tensor]


class GoalReward:
    """-|final pos - goal|^2: the reward the sampler tests use."""

    def __init__(self, goal: torch.Tensor) -> None:
        self.goal = goal

    def __call__(self, traj: Trajectory) -> _Result:
        r = -(traj.get("pos")[:, -1] - self.goal).pow(2).sum(-1)
        return _Result(r, {"goal": r})


def time_plans(sampler: DiffusionSampler, s0: torch.Tensor, warm: torch.Tensor | None, skip: int,
               warmup: int, repeats: int, seed: int) -> tuple[float, float, float, int]:
    """(wall p50 ms, wall p99 ms, thread-CPU p50 ms, steps) over ``repeats`` plans after ``warmup``."""
    gen = torch.Generator(device=s0.device).manual_seed(seed)
    wall: list[float] = []
    cpu: list[float] = []
    steps = 0
    for i in range(warmup + repeats):
        if s0.device.type == "cuda":
            torch.cuda.synchronize(s0.device)
        t, c = time.perf_counter(), time.thread_time()
        res = sampler.plan(s0, warm_start=warm, skip_steps=skip, generator=gen)
        if s0.device.type == "cuda":
            torch.cuda.synchronize(s0.device)
        if i >= warmup:
            wall.append((time.perf_counter() - t) * 1e3)
            cpu.append((time.thread_time() - c) * 1e3)
        steps = res.steps
    w = np.asarray(wall)
    return float(np.percentile(w, 50)), float(np.percentile(w, 99)), float(np.median(cpu)), steps


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--candidates", type=int, nargs="+", default=[16, 64, 256], help="N values")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    ap.add_argument("--repeats", type=int, default=200)
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument("--train-steps", type=int, default=300)
    ap.add_argument("--guidance-scale", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    torch.manual_seed(args.seed)
    layout = point_mass_layout()
    data = generate_dataset(num_episodes=128, length=64, window=L, seed=args.seed).to(device)
    wrapper = DenoiserWrapper(MLPDenoiser(L, layout.dim, hidden=128, depth=2), Normalizer.fit(data)).to(device)
    if args.train_steps > 0:
        fit(wrapper, DDPMScheduler(10), data, steps=args.train_steps, batch_size=256, lr=3e-3,
            cond_idx=layout.indices("state"), generator=torch.Generator(device=device).manual_seed(args.seed))
    wrapper.eval()
    reward = GoalReward(torch.tensor([1.0, 1.0], device=device))
    s0 = data[:1, 0, :4].clone()  # E = 1
    warm = data[:1].clone()

    configs = [
        ("DDPM K=10 full", DDPMScheduler(10), False),
        ("DDPM K=10 warm m=7", DDPMScheduler(10), True),
        ("DDIM 3 steps", DDIMScheduler(10, 3), False),
    ]
    print(f"device={device} threads={torch.get_num_threads()} torch={torch.__version__} "
          f"model=MLPDenoiser(L={L}, D={layout.dim}, hidden=128, depth=2) E=1 repeats={args.repeats}")
    header = (f"{'sampler':<20} {'guidance':>8} {'N':>5} {'steps':>5} {'p50 ms':>9} {'p99 ms':>9} "
              f"{'cpu p50':>9}")
    print(header)
    print("-" * len(header))
    for name, sch, is_warm in configs:
        for guided in (False, True):
            for n in args.candidates:
                smp = DiffusionSampler(wrapper, sch, reward, None, layout, DT, n_candidates=n,
                                       guidance_scale=args.guidance_scale, guidance=guided)
                p50, p99, cpu50, steps = time_plans(smp, s0, warm if is_warm else None, 7 if is_warm else 0,
                                             args.warmup, args.repeats, args.seed)
                print(f"{name:<20} {'on' if guided else 'off':>8} {n:>5} {steps:>5} {p50:>9.2f} {p99:>9.2f} "
                      f"{cpu50:>9.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
