"""Cost of the guidance gradient per shipped task: autograd against the recorded graph (RewardGradient).

    python benchmarks/bench_reward_gradient.py                      # every shipped task, B = 16, 1 thread
    python benchmarks/bench_reward_gradient.py --tasks walk energy --batch 64 --calls 500

For each task the planner is built as ``dmpc run`` builds it (the default checkpoint, the task's
rewards and guidance norm); both paths then compute the guidance parts' gradients on the same
seeded trajectories of the prior's spread, interleaved call by call so that the ratio holds on a
shared machine. Printed: p50 wall ms per call of each path, recorded / autograd, the largest
|recorded - autograd| relative to 1 + max |autograd|, and, where the reward could not be
recorded, why (the sampler then stays on autograd). A warm config-E plan takes six gradients
(the prior tail and two reverse steps, two substeps each).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import statistics
import time
from pathlib import Path

import torch

from dmpc.apps.planner import build_planner, load_task_checkpoint
from dmpc.rewards.gradient import CHECKED_CALLS, RewardGradient
from dmpc.task import load_task

REPO = Path(__file__).resolve().parent.parent
TASKS = ["walk", "energy", "joint_position_neg", "joint_regularization", "composite", "balance", "body_rate",
         "base_height", "foot_lift_rough", "height_transition"]


def measure(name: str, batch: int, calls: int) -> dict[str, object]:
    task = load_task(REPO / "tasks" / f"{name}.yaml")
    planner = build_planner(task, load_task_checkpoint(task, "cpu"), record=False)
    s = planner.sampler
    per_term = s.guidance_norm == "term"
    gen = torch.Generator().manual_seed(0)
    shape = (batch, s.length, s.layout.dim)
    taus = [s.wrapper.unnormalize(torch.randn(shape, generator=gen)) for _ in range(8)]
    auto, rec = RewardGradient(s.layout, s.dt), RewardGradient(s.layout, s.dt, trace=True)
    notice = io.StringIO()
    with contextlib.redirect_stderr(notice):
        for x in taus[:CHECKED_CALLS + 1]:
            rec(s.reward, x, per_term)
    err = 0.0
    for x in taus:
        for (_, a), (_, b) in zip(auto(s.reward, x, per_term), rec(s.reward, x, per_term), strict=True):
            err = max(err, float((a - b).abs().max()) / (1.0 + float(a.abs().max())))
    times: dict[str, list[float]] = {"autograd": [], "recorded": []}
    for i in range(calls):
        x = taus[i % len(taus)]
        for key, fn in (("autograd", auto), ("recorded", rec)):
            t0 = time.perf_counter()
            fn(s.reward, x, per_term)
            times[key].append(time.perf_counter() - t0)
    p50 = {k: statistics.median(v) * 1e3 for k, v in times.items()}
    return {"task": name, "terms": len(task.spec.rewards), "auto": p50["autograd"], "rec": p50["recorded"],
            "err": err, "why": rec.failure or ""}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", nargs="+", default=TASKS)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--calls", type=int, default=300)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"B = {args.batch}, {args.calls} calls per path, interleaved; torch {torch.__version__}, "
          f"{args.threads} thread(s)")
    print("| task | terms | autograd ms | recorded ms | recorded / autograd | max rel diff | not recorded because |")
    print("|---|---|---|---|---|---|---|")
    for name in args.tasks:
        r = measure(name, args.batch, args.calls)
        recorded = not r["why"]
        print(f"| {r['task']} | {r['terms']} | {r['auto']:.3f} | {r['rec']:.3f} | "
              f"{r['rec'] / r['auto']:.2f} | {r['err']:.1e} | {r['why'][:70] if not recorded else '-'} |")


if __name__ == "__main__":
    main()
