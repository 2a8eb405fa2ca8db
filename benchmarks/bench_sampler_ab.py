"""Warm config-E plans of an older sampler module and of this one, interleaved on the same inputs.

    git show HEAD~1:dmpc/sampler.py > /tmp/sampler_old.py
    python benchmarks/bench_sampler_ab.py --old /tmp/sampler_old.py                 # go2_walk, walk, E = 1
    python benchmarks/bench_sampler_ab.py --old /tmp/sampler_old.py --envs 32 --blocks 6
    python benchmarks/bench_sampler_ab.py --old /tmp/sampler_old.py --zero-model    # the non-model work only

For work on ``dmpc/sampler.py`` that should change its speed and not its plans. Both samplers are
built from the same checkpoint, task and (traced) model; each runs its own chain of warm plans
(the previous plan shifted by the replan margin D = 3, m = 7 cached steps, ``warm_rows`` = H + 1 - D,
the state at row D as the next s0), from the same cold plan and the same seed, so equal samplers
give equal chains. The chains run in alternating blocks of 10 plans (so both see the same machine
load); the table gives each one's p50, new / old, and the largest difference between the chains'
plans. ``--zero-model`` swaps the denoiser for one that costs nothing (0.9 x its input), which
leaves the sampler's own work: guidance, projection, scheduler, checks, ranking.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import time
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import torch

from dmpc.diffusion.compiled import compiled_denoiser
from dmpc.diffusion.denoiser import Denoiser
from dmpc.errors import DmpcError

REPLAN_MARGIN, CACHE_SKIP = 3, 7


class ZeroCost(Denoiser):
    """A denoiser that costs nothing: 0.9 x its input (keeps the plans finite and moving)."""

    def forward(self, x_k: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        return 0.9 * x_k


def load_module(path: Path) -> ModuleType:
    """The sampler module at ``path``, imported under its own name (it imports dmpc like the real one)."""
    if not path.is_file():
        raise DmpcError(f"--old: no such file: {path}")
    spec = importlib.util.spec_from_file_location(f"sampler_ab_{path.stem}", path)
    if spec is None or spec.loader is None:
        raise DmpcError(f"--old: cannot import {path}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up while the file executes
    spec.loader.exec_module(module)
    if not hasattr(module, "DiffusionSampler"):
        raise DmpcError(f"--old: {path} has no DiffusionSampler")
    return module


def shifted(traj: torch.Tensor) -> torch.Tensor:
    """(E, L, D) -> the plan shifted by D rows, its last row repeated (the rows warm_rows marks as padding)."""
    return torch.cat([traj[:, REPLAN_MARGIN:], traj[:, -1:].expand(-1, REPLAN_MARGIN, -1)], dim=1)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--old", type=Path, required=True, help="an older dmpc/sampler.py (git show REV:dmpc/sampler.py)")
    ap.add_argument("--checkpoint", default="dmpc/assets/go2_walk")
    ap.add_argument("--task", default="tasks/walk.yaml")
    ap.add_argument("--envs", type=int, default=1, help="E")
    ap.add_argument("--candidates", type=int, default=16, help="N")
    ap.add_argument("--blocks", type=int, default=30, help="blocks of 10 warm plans per sampler")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--zero-model", action="store_true", help="a denoiser that costs nothing")
    args = ap.parse_args(argv)
    try:
        from dmpc import sampler as new_module
        from dmpc.io.checkpoint import load_checkpoint
        from dmpc.task import load_task

        torch.set_num_threads(args.threads)
        old_module = load_module(args.old)
        ckpt = load_checkpoint(args.checkpoint, "cpu")
        task = load_task(args.task, [])
        objective = task.build_objective(ckpt.layout, ckpt.horizon + 1, ckpt.dt, device="cpu")
        model = ckpt.wrapper.model
        ckpt.wrapper.model = (ZeroCost(model.length, model.dim) if args.zero_model
                              else compiled_denoiser(model, "auto"))
        planner = task.spec.planner

        def build(module: ModuleType) -> Any:
            smp = module.DiffusionSampler(ckpt.wrapper, ckpt.scheduler(), objective.reward, objective.constraints,
                                          ckpt.layout, ckpt.dt, n_candidates=args.candidates,
                                          guidance=planner.guidance, guidance_scale=planner.guidance_scale,
                                          projection=planner.projection, trace_reward_gradient=True)
            smp.prepare_guidance(args.envs)
            return smp

        samplers = {"old": build(old_module), "new": build(new_module)}
        state_idx = ckpt.layout.indices("state")
        s0 = ckpt.wrapper.normalizer.offset[state_idx].expand(args.envs, -1).clone()
        first = samplers["old"].plan(s0, generator=torch.Generator().manual_seed(0)).trajectory
        chains = {name: (s0.clone(), first.clone(), torch.Generator().manual_seed(1)) for name in samplers}
        times: dict[str, list[float]] = {name: [] for name in samplers}
        diff = 0.0
        rows = ckpt.horizon + 1 - REPLAN_MARGIN
        for _ in range(args.blocks):
            for name, smp in samplers.items():
                s, plan, gen = chains[name]
                for _ in range(10):
                    t = time.perf_counter()
                    plan = smp.plan(s, warm_start=shifted(plan), skip_steps=CACHE_SKIP, generator=gen,
                                    warm_rows=rows).trajectory
                    times[name].append(time.perf_counter() - t)
                    s = plan[:, REPLAN_MARGIN, state_idx].clone()
                chains[name] = (s, plan, gen)
            diff = max(diff, float((chains["old"][1] - chains["new"][1]).abs().max()))
    except DmpcError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    old_ms, new_ms = (float(np.median(times[n])) * 1e3 for n in ("old", "new"))
    what = "zero-cost model" if args.zero_model else "traced model"
    print(f"{args.checkpoint}, {args.task}, E = {args.envs}, N = {args.candidates}, {what}, "
          f"{len(times['new'])} warm plans each, {args.threads} thread(s)")
    print("| sampler | warm plan p50 ms | new / old | max abs difference of the plans |")
    print("|---|---|---|---|")
    print(f"| old ({args.old}) | {old_ms:.2f} | 1.000 | |")
    print(f"| new (dmpc/sampler.py) | {new_ms:.2f} | {new_ms / old_ms:.3f} | {diff:.1e} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
