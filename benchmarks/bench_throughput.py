"""Batched throughput of the closed loop: plans/s and env-steps/s with E envs planned in one batch.

    python benchmarks/bench_throughput.py                                # E = 1, 8, 32, 128, tasks/walk.yaml
    python benchmarks/bench_throughput.py --envs 32 128 --seconds 1 --override planner.n_candidates=4
    python benchmarks/bench_throughput.py --baseline planner.compile=eager   # + each E with these overrides

For each E the task's planner (``build_planner``, so ``planner.compile`` and the preset apply; lockstep
MPC, config E by default) drives E Go2 envs through ``dmpc.apps.rollout.rollout`` -- the machinery
``dmpc run`` and ``dmpc finetune`` use -- for ``--seconds`` of simulated time, after one untimed
warm-up rollout of ``--warmup`` seconds. Timed in the same run:

    sim      the envs' ``step`` calls (MuJoCo physics, PD at every substep, observations)
    plan     the controller's plan calls (its own latency record: model, guidance, projection)
    other    the rest of the loop (recording, tensor/array conversion, the controller's bookkeeping)

``env-steps/s`` = E x ticks / wall; ``plans/s`` counts batched plan calls (each plans for E envs);
``sim-only`` and ``plan-only`` are the rates each part alone would allow (E x ticks / its time),
so the smaller of them is the bound. ``x E=1`` is the throughput relative to the E = 1 row of the
same run (the batching gain). Each row also gives plan ms per env-plan (plan ms / E).
``--baseline KEY=VALUE ...`` also runs every E with those overrides added (right after the E's own
run) and adds ``/ baseline``: the row's env-steps/s over the baseline's, from the same run.

The planner records its plans as whole graphs before the clock starts (``prepare_plans``, as the
realtime clock does; at most 64 rows, so E <= 4 at N = 16); ``--no-record-plans`` plans operator by
operator.
The model's arithmetic bounds the rate: every row counts the rows the denoiser ran in the timed
rollout (from its cold and warm plans: steps x E N, plus E for a warm plan's prior tail) times its
FLOPs per row (torch's FlopCounterMode), and measures this machine's GEMM rate (one 256^3 float32
matmul) with the run's torch threads. ``model GFLOP/s`` is that arithmetic over the plan time;
``FLOP bound`` = E x ticks / (model FLOPs / GEMM rate), the env-steps/s if the model ran at the GEMM
rate and nothing else (no simulator, no guidance) cost time.
``planner.cpu_threads=2`` (``--override``) plans with both cores of a 2-core machine: lockstep runs
give the same actions with 1 or 2 threads, but on a busy machine 2 threads can be far slower.
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

import torch
from timing import forward_flops, gemm_gflops

from dmpc import robots
from dmpc.apps.evaluate import MPCPolicy, check_env
from dmpc.apps.planner import build_planner, load_task_checkpoint
from dmpc.apps.rollout import rollout
from dmpc.errors import DmpcError
from dmpc.mpc import MPCController
from dmpc.task import load_task


class TimedEnv:
    """An env whose ``step`` time is added to a shared clock (everything else is passed through)."""

    def __init__(self, env: Any, clock: list[float]) -> None:
        self.env, self.clock = env, clock

    def step(self, action: Any) -> Any:
        t = time.perf_counter()
        out = self.env.step(action)
        self.clock[0] += time.perf_counter() - t
        return out

    @staticmethod
    def step_many(envs: list[TimedEnv], actions: Any) -> list[Any]:
        """The wrapped envs' batched step (what the rollout calls when their class has one), timed."""
        inner = [e.env for e in envs]
        step_many = getattr(type(inner[0]), "step_many", None)
        t = time.perf_counter()
        if step_many is not None:
            out = step_many(inner, actions)
        else:
            out = [e.step(a) for e, a in zip(inner, actions, strict=True)]
        envs[0].clock[0] += time.perf_counter() - t
        return out

    def __getattr__(self, name: str) -> Any:
        return getattr(self.env, name)


def run_one(args: argparse.Namespace, E: int, extra: list[str] | None = None) -> dict[str, Any]:
    task = load_task(args.task, [*args.override, *(extra or []), f"run.num_envs={E}"])
    check_env(task)
    planner = build_planner(task, load_task_checkpoint(task, task.spec.planner.device))
    spec = task.spec.planner
    if args.record_plans:
        planner.sampler.prepare_plans(E, spec.cache_skip)  # whole plans recorded before the clock, as realtime does
    else:
        planner.sampler.recorder = None
    clock = [0.0]
    model = planner.sampler.wrapper.model

    envs = [TimedEnv(robots.make(task.spec.robot, dict(task.spec.env)), clock) for _ in range(E)]

    def loop(seconds: float, seed: int) -> tuple[Any, dict[str, Any], float]:
        steps = max(1, int(round(seconds / planner.dt)))
        ctrl = MPCController.from_spec(planner.sampler, planner.layout, task.spec.planner, mode="lockstep", seed=seed)
        try:
            t0 = time.perf_counter()
            out = rollout(envs, MPCPolicy(ctrl, planner.device), steps, seeds=[seed * 1000 + i for i in range(E)])
            wall = time.perf_counter() - t0
            return out, ctrl.stats(), wall
        finally:
            ctrl.close()

    if args.warmup > 0:
        loop(args.warmup, 1)
    clock[0] = 0.0
    out, st, wall = loop(args.seconds, 0)
    L, D = model.length, model.dim
    # the denoiser rows of the timed rollout: a cold plan runs every step at B = E N, a warm one the steps
    # left after the m cached ones and its prior tail at B = E (counted from the plans: a recorded plan runs
    # the model inside its graph, where no hook sees it)
    cold, warm = int(st["cold_plans"]), int(st["plans"]) - int(st["cold_plans"])
    n, B = planner.sampler.scheduler.num_inference_steps, E * spec.n_candidates
    tail = E if planner.sampler.warm_tail == "prior" else 0
    rows = [cold * n * B + warm * ((n - spec.cache_skip) * B + tail)]
    flops = rows[0] * forward_flops(model, 16, L, D, planner.device) / 16
    gemm = gemm_gflops(planner.device)
    ticks, plans = out.ticks, int(st["plans"])
    plan_s = sum(st["latency_ms"]) / 1e3
    sim_s = clock[0]
    steps = out.env_steps
    return {
        "E": E, "B": E * task.spec.planner.n_candidates, "ticks": ticks, "steps": steps, "wall": wall,
        "falls": out.falls, "plans": plans, "cold": int(st["cold_plans"]), "plan_s": plan_s, "sim_s": sim_s,
        "rate": steps / wall, "plans_per_s": plans / wall, "plan_ms": 1e3 * plan_s / max(plans, 1),
        "sim_only": steps / sim_s if sim_s > 0 else float("inf"),
        "plan_only": steps / plan_s if plan_s > 0 else float("inf"),
        "threads": torch.get_num_threads(), "gemm": gemm, "model_rows": rows[0], "model_flops": flops,
        "model_gflops": flops / plan_s / 1e9 if plan_s > 0 else 0.0,
        "flop_bound": steps / (flops / (gemm * 1e9)) if flops > 0 else float("inf"),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="tasks/walk.yaml")
    ap.add_argument("--override", nargs="*", default=[], help="Hydra overrides for the task (not run.num_envs)")
    ap.add_argument("--envs", nargs="+", type=int, default=[1, 8, 32, 128], help="E values")
    ap.add_argument("--seconds", type=float, default=2.0, help="simulated seconds timed per E")
    ap.add_argument("--warmup", type=float, default=0.4, help="simulated seconds of an untimed first rollout")
    ap.add_argument("--baseline", nargs="*", default=[], help="overrides of a baseline run per E (same run ratios)")
    ap.add_argument("--record-plans", action=argparse.BooleanOptionalAction, default=True,
                    help="record whole plans before the clock (--no-record-plans: plan op by op)")
    args = ap.parse_args(argv)
    try:
        if any(e < 1 for e in args.envs) or args.seconds <= 0:
            raise DmpcError("--envs must be positive integers and --seconds positive")
        rows, bases = [], []
        for E in args.envs:
            rows.append(run_one(args, E))
            if args.baseline:
                bases.append({**run_one(args, E, args.baseline), "tag": "baseline"})
            r = rows[-1]
            print(f"E={E}: {r['steps']} env steps in {r['wall']:.1f} s", file=sys.stderr, flush=True)
    except DmpcError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"torch {torch.__version__}, {rows[0]['threads']} thread(s); task {args.task} "
          f"{' '.join(args.override)}; {args.seconds} s simulated per E, lockstep")
    base = rows[0]["rate"]
    print("| run | E | B = E N | ticks | env steps | wall s | env-steps/s | x E=1 | plans/s | plan ms | plan ms / env "
          "| sim share | plan share | other share | sim-only steps/s | plan-only steps/s | threads | GEMM GFLOP/s "
          "| model GFLOP/s | FLOP bound steps/s | falls |")
    print("|---" * 21 + "|")
    for r in rows if not bases else [x for pair in zip(rows, bases, strict=True) for x in pair]:
        other = max(0.0, r["wall"] - r["sim_s"] - r["plan_s"])
        print(f"| {r.get('tag', 'this')} | {r['E']} | {r['B']} | {r['ticks']} | {r['steps']} | {r['wall']:.2f} | "
              f"{r['rate']:.0f} | "
              f"{r['rate'] / base:.2f} | {r['plans_per_s']:.2f} | {r['plan_ms']:.1f} | {r['plan_ms'] / r['E']:.2f} | "
              f"{r['sim_s'] / r['wall']:.0%} | {r['plan_s'] / r['wall']:.0%} | {other / r['wall']:.0%} | "
              f"{r['sim_only']:.0f} | {r['plan_only']:.0f} | {r['threads']} | {r['gemm']:.0f} | "
              f"{r['model_gflops']:.0f} | {r['flop_bound']:.0f} | {r['falls']} |")
    for r, b in zip(rows, bases, strict=False):
        print(f"E={r['E']}: env-steps/s {r['rate']:.0f} vs {b['rate']:.0f} with {' '.join(args.baseline)}: "
              f"/ baseline = {r['rate'] / b['rate']:.2f}; plan ms {r['plan_ms']:.1f} vs {b['plan_ms']:.1f} "
              f"({r['plan_ms'] / b['plan_ms']:.2f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
