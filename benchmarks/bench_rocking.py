"""Where the balancing penalty comes from: the trunk's rocking under the demonstrator vs under the planner.

    python benchmarks/bench_rocking.py                       # tasks/balance.yaml, 16 episodes x 10 s per row
    python benchmarks/bench_rocking.py --episodes 32 --planner 'jv 0.1=+rewards.jv={term:joint_vel_l2,weight:0.1}'

Every row drives the same env (the task's: 0.5 m/s forward and its lateral pushes) and scores what the
robot executed the same way: the task's balance term itself (``-(1/L) sum_t (1 - g_t . d) - lambda_tv
sum_t ||g_t - g_{t-1}||_1``, bound with its ``rewards.balance.params``) on windows of H + 1
executed steps after the first second (the start pose is the env's), reported as a penalty (minus the
mean; smaller is better) with the share of its TV part (the rocking).

Rows: the demonstrator the data was collected with, at its default gait and action noise 0, 0.05 and
0.1 (the range ``dmpc collect`` draws from); the planner at C1 (one candidate, no projection, as
Table I's C1 cells) without and with guidance, and any ``--planner NAME=OVERRIDES`` (guided unless
they say otherwise; ';'-separated Hydra overrides). Runs land in runs/bench/rocking/. For the planner
rows, ``cycle spread`` is the range of the mean per-tick rocking over the ticks of a replanning
cycle (tick mod H - D), in % of its mean: a jolt when a new plan takes over would show there as one
tick well above the others.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

import dmpc.rewards  # noqa: F401  (registers the built-in terms)
from dmpc import registry, robots
from dmpc.apps.evaluate import prepare_planner, run_episodes
from dmpc.errors import DmpcError
from dmpc.layout import Trajectory
from dmpc.registry import BuildContext
from dmpc.robots.go2.demonstrator import Demonstrator
from dmpc.task import load_task, resolve_layout

SETTLE_TICKS = 50  # one second at 50 Hz: the start pose is the env's, not the controller's
C1 = ["planner.n_candidates=1", "planner.projection=false"]
PLANNERS = {"planner, no guidance (C1 R✗)": ["planner.guidance=false"],
            "planner, guided (C1 R✓)": ["planner.guidance=true"]}


def window_scores(traces: list[np.ndarray], layout: Any, length: int, dt: float,
                  params: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """Minus the task's balance term, and minus its TV part, on every window of ``length`` executed steps.

    ``traces`` are (T, S) state rows of episodes; windows start after the first second, every ``length``
    steps (a partial last one is left out). The terms are the registered ``balance`` and ``gravity_tv_l1``
    bound with the task's ``rewards.balance.params``, so the score is the term's own, whatever its params.
    """
    windows = [tr[s:s + length] for tr in traces for s in range(SETTLE_TICKS, len(tr) - length + 1, length)]
    data = torch.zeros(len(windows), length, layout.dim, dtype=torch.float64)
    data[..., :layout.state_dim] = torch.from_numpy(np.stack(windows))
    ctx = BuildContext(layout=layout, length=length, dt=dt)
    balance = registry.get("reward", "balance").bind(ctx, params, where="rewards.balance")
    tv_params = {k: v for k, v in params.items() if k != "direction"}
    tv = registry.get("reward", "gravity_tv_l1").bind(ctx, tv_params, where="rewards.balance")
    traj = Trajectory(data, layout, dt)
    return -balance(traj).numpy(), -tv(traj).numpy()


def demonstrator_gravity(task: Any, noise: float, episodes: int, steps: int, seed: int) -> tuple[list[np.ndarray], int]:
    """Gravity traces of ``episodes`` demonstrator episodes (default gait, action noise ``noise``); and the falls."""
    traces, falls = [], 0
    for ep in range(episodes):
        env = robots.make(task.spec.robot, task.spec.env)
        try:
            obs, info = env.reset(seed=seed + ep)
            demo = Demonstrator(env.config)
            demo.reset(seed + ep, action_noise=noise)
            rows = []
            for _ in range(steps):
                obs, _, terminated, _, info = env.step(demo.act(obs, info))
                rows.append(np.asarray(info["state"], dtype=np.float64))
                if terminated:
                    falls += 1
                    break
        finally:
            env.close()
        traces.append(np.stack(rows))
    return traces, falls


def planner_gravity(task_file: str, overrides: list[str], episodes: int, seconds: float,
                    seed: int) -> tuple[list[np.ndarray], int, int]:
    """Gravity traces of a closed-loop run (lockstep clock, batched envs); falls; and the replanning period."""
    task = load_task(task_file, [f"run.episodes={episodes}", f"run.num_envs={episodes}", f"run.seconds={seconds}",
                                 f"seed={seed}", *C1, *overrides])
    planner = prepare_planner(task)
    states: dict[int, list[np.ndarray]] = defaultdict(list)

    def on_step(episode: int, step: int, info: dict[str, Any]) -> None:
        states[episode].append(np.asarray(info["state"], dtype=np.float64))

    out = Path("runs/bench/rocking") / "_".join(o.replace("/", "-") for o in overrides)[:120]
    summary = run_episodes(task, planner, out, env_factory=lambda cfg: robots.make(task.spec.robot, cfg),
                           on_step=on_step)
    spec = task.spec.planner
    period = spec.horizon - spec.replan_margin if spec.replan_margin else spec.horizon
    return [np.stack(v) for _, v in sorted(states.items())], summary.falls, period


def row(name: str, traces: list[np.ndarray], layout: Any, length: int, dt: float, params: dict[str, Any],
        falls: int, period: int | None) -> str:
    total, tv = window_scores(traces, layout, length, dt, params)
    spread = "-"
    if period:
        cols = layout.index("gravity")
        per_tick = [np.abs(np.diff(tr[:, cols] / np.linalg.norm(tr[:, cols], axis=1, keepdims=True), axis=0)).sum(1)
                    for tr in traces]
        by_phase = [np.mean([d[t] for d in per_tick for t in range(SETTLE_TICKS, len(d)) if (t + 1) % period == p])
                    for p in range(period)]
        spread = f"{(max(by_phase) - min(by_phase)) / np.mean(by_phase) * 100:.0f} %"
    pen = float(np.mean(total))
    return (f"| {name} | {len(traces)} | {falls} | {pen:.4f} | {np.mean(tv) / pen * 100:.0f} % | {spread} |")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="tasks/balance.yaml")
    p.add_argument("--episodes", type=int, default=16)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--noise", default="0,0.05,0.1", help="demonstrator action-noise levels ('' for none)")
    p.add_argument("--planner", action="append", default=[], metavar="NAME=OVERRIDES",
                   help="another planner row, guided: ';'-separated overrides on top of C1 (repeatable)")
    args = p.parse_args()
    task = load_task(args.task, [f"run.seconds={args.seconds}"])
    layout, dt = resolve_layout(task.spec)
    length = task.spec.planner.horizon + 1
    params = dict((task.config.get("rewards", {}).get("balance") or {}).get("params") or {})
    steps = int(round(args.seconds / dt))
    if steps < SETTLE_TICKS + length:
        raise DmpcError(f"--seconds: {args.seconds:g} s leaves no window of {length} steps after the first second")
    planners = dict(PLANNERS)
    for spec in args.planner:
        name, _, ov = spec.partition("=")
        planners[name] = ["planner.guidance=true", *[o for o in ov.split(";") if o]]
    for ov in planners.values():  # every row's overrides checked before the first row runs
        load_task(args.task, [*C1, *ov])
    lines = ["| source | episodes | falls | balance penalty | TV share | cycle spread |", "|---|---|---|---|---|---|"]
    t0 = time.perf_counter()
    for noise in [float(v) for v in args.noise.split(",") if v.strip()]:
        traces, falls = demonstrator_gravity(task, noise, args.episodes, steps, args.seed)
        lines.append(row(f"demonstrator, action noise {noise:g}", traces, layout, length, dt, params, falls, None))
        print(lines[-1], flush=True)
    for name, ov in planners.items():
        traces, falls, period = planner_gravity(args.task, ov, args.episodes, args.seconds, args.seed)
        lines.append(row(name, traces, layout, length, dt, params, falls, period))
        print(lines[-1], flush=True)
    print(f"\n{args.task}, {args.episodes} episodes x {args.seconds:g} s per row, windows of {length} executed steps "
          f"after the first second, balance params {params}; {time.perf_counter() - t0:.0f} s\n")
    print("\n".join(lines))


if __name__ == "__main__":
    try:
        main()
    except DmpcError as exc:  # a bad task file or override: one line, as the CLI does
        print(f"bench_rocking: error: {exc}", file=sys.stderr)
        sys.exit(2)
