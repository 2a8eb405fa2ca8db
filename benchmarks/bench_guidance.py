"""Guidance modes, measured on what the robot executed: planned vs executed effect of each state term.

    python benchmarks/bench_guidance.py                                  # every case, the standard modes
    python benchmarks/bench_guidance.py --cases joint_n balance --episodes 8 --seconds 10
    python benchmarks/bench_guidance.py --cases joint_n --mode 'x0_l3=planner.guidance_mode=x0,planner.guidance_scale=3'
    python benchmarks/bench_guidance.py --noise --seed 1000 --episodes 12   # the table of docs/runtime.md

For every case (a task and the state term it adds to walking) and every guidance mode (the reference,
the paper's update, the shipped default, and any --mode), the task is run in closed loop (MuJoCo,
lockstep clock, the same episode seeds for every mode) and the table gives:

    planned    the term's mean on the chosen plans (what the planner promised)
    executed   the term's mean on windows of H+1 executed steps (what the robot did)
    effect     the change vs the reference (``planner.guidance=false``: ranking and projection only),
               planned and executed; ratio = executed effect / planned effect (>= 0.6 and > 0 wanted)
    viol       joint box violation (rad) on the executed steps after the first second (the robot starts
               at the nominal pose, outside the tightened box), and over every step in brackets
    plan p50   warm-started plan latency (config E steady state: m = 7 cached steps, prior tail), one env,
               N = 16, 1 thread, modes timed interleaved on the same states; x = ratio vs the paper mode

Walking is reported alongside (stability, velocity error E_v, energy per meter). Results land in
runs/bench/guidance/<case>/<mode>/ and the table in runs/bench/guidance/table.md.

``--fidelity`` adds why a term can or cannot reach the robot: from states of a walking robot, N = 16
candidates are planned (the reference planner, from noise) and each candidate's actions are executed
open loop in a copy of the simulator; per plan, the correlation across candidates between the term
on the planned trajectory and on the realized one. Near 0, the prior's imagined values of that state
say nothing about what its actions do, and neither ranking nor guidance can steer it.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dmpc import robots
from dmpc.apps.evaluate import run_episodes
from dmpc.apps.planner import Planner, build_planner, load_task_checkpoint
from dmpc.layout import Trajectory
from dmpc.mpc.plan_buffer import shift_trajectory
from dmpc.mpc.runtime import MPCController
from dmpc.task import load_task

CASES: dict[str, tuple[str, str]] = {  # case -> (task file, reward key of its state term)
    "joint_n": ("tasks/joint_position_neg.yaml", "rear_calf"),
    "joint_p": ("tasks/joint_position_pos.yaml", "rear_calf"),
    "balance": ("tasks/balance.yaml", "balance"),
    "base_height": ("tasks/base_height.yaml", "crouch"),
    "body_rate": ("tasks/body_rate.yaml", "body_rate"),
    "walk": ("tasks/walk.yaml", "tracking"),  # not a state term: walking itself, to watch what guidance costs it
}
REFERENCE = "reference"
MODES: dict[str, list[str]] = {
    REFERENCE: ["planner.guidance=false"],
    "paper": ["planner.guidance_mode=paper", "planner.guidance_scale=1.0"],
    "default": [],  # the shipped default (planner.guidance_mode=x0, ...)
}
SETTLE_S = 1.0


def parse_mode(text: str) -> tuple[str, list[str]]:
    """'label=key=value,key=value' -> (label, overrides)."""
    label, _, rest = text.partition("=")
    return label, [o for o in rest.split(",") if o]


def run_case(task_file: str, overrides: list[str], out: Path) -> tuple[dict[str, Any], np.ndarray, Planner]:
    """Run the task; return the summary dict, the executed rows (E, T, D) and the planner."""
    task = load_task(task_file, overrides)
    planner = build_planner(task, load_task_checkpoint(task, "cpu"))
    rows: dict[int, list[np.ndarray]] = {}

    def on_step(ep: int, step: int, info: dict[str, Any]) -> None:
        rows.setdefault(ep, []).append(np.concatenate([np.asarray(info["state"]), np.asarray(info["action"])]))

    summary = run_episodes(task, planner, out, env_factory=lambda cfg: robots.make(task.spec.robot, cfg),
                           overrides=overrides, on_step=on_step)
    length = min(len(v) for v in rows.values())
    executed = np.stack([np.stack(v[:length]) for v in rows.values()])
    return json.loads(summary.to_json()), executed, planner


def box_violation(planner: Planner, executed: np.ndarray, dt: float) -> tuple[float, float] | None:
    """(after the settling time, over all steps): max violation of the task's constraints on executed steps."""
    cons = planner.objective.constraints
    if cons is None:
        return None
    x = torch.as_tensor(executed, dtype=torch.float32)
    settle = int(round(SETTLE_S / dt))
    return float(cons.violation(x[:, settle:]).max()), float(cons.violation(x).max())


def time_plans(planners: dict[str, Planner], states: torch.Tensor, cache_skip: int, keep: int,
               repeats: int) -> dict[str, float]:
    """p50 ms of warm-started plans per mode (one env), modes interleaved on the same states."""
    times: dict[str, list[float]] = {m: [] for m in planners}
    names = list(planners)
    for i in range(states.shape[0]):
        s0 = states[i:i + 1]
        for j in range(len(names)):
            name = names[(i + j) % len(names)]
            smp = planners[name].sampler
            gen = torch.Generator().manual_seed(i)
            cold = smp.plan(s0, generator=gen).trajectory
            warm = shift_trajectory(cold, cold.shape[1] - keep)
            for _ in range(repeats):
                t0 = time.perf_counter()
                smp.plan(s0, warm_start=warm, skip_steps=cache_skip, generator=gen, warm_rows=keep)
                times[name].append((time.perf_counter() - t0) * 1000.0)
    return {m: float(np.percentile(v, 50)) for m, v in times.items()}


def fidelity(task_file: str, term: str, overrides: list[str], episodes: int, seconds: float,
             every: int = 30) -> tuple[float, float, float, int]:
    """(mean within-plan correlation planned vs realized, planned std, realized std, plans) of ``term``."""
    task = load_task(task_file, [*MODES[REFERENCE], *overrides])
    planner = build_planner(task, load_task_checkpoint(task, "cpu"))
    smp, layout = planner.sampler, planner.layout
    S = smp.state_dim
    corr, sd_p, sd_r = [], [], []
    for ep in range(episodes):
        env = robots.make(task.spec.robot, task.spec.env)
        _, info = env.reset(seed=task.spec.seed * 10_007 + 500 + ep)
        ctl = MPCController.from_spec(smp, layout, task.spec.planner, seed=ep)
        state = torch.as_tensor(info["state"], dtype=torch.float32)[None]
        ctl.reset(state)
        for t in range(int(round(seconds / planner.dt))):
            _, _, fallen, _, info = env.step(ctl.act(state)[0].numpy().astype(np.float64))
            state = torch.as_tensor(info["state"], dtype=torch.float32)[None]
            if fallen:
                break
            if t < int(round(SETTLE_S / planner.dt)) or t % every:
                continue
            cands = smp.plan(state, generator=torch.Generator().manual_seed(t)).candidates[0]  # (N, H+1, D)
            real = cands.clone()
            for n in range(cands.shape[0]):
                sim = copy.deepcopy(env)
                for i in range(cands.shape[1] - 1):
                    _, _, _, _, inf = sim.step(cands[n, i, S:].numpy().astype(np.float64))
                    real[n, i + 1, :S] = torch.as_tensor(inf["state"], dtype=torch.float32)
            rp = planner.objective.reward(Trajectory(cands, layout, planner.dt)).terms[term].numpy()
            rr = planner.objective.reward(Trajectory(real, layout, planner.dt)).terms[term].numpy()
            if rp.std() > 0 and rr.std() > 0:
                corr.append(float(np.corrcoef(rp, rr)[0, 1]))
            sd_p.append(float(rp.std()))
            sd_r.append(float(rr.std()))
        env.close()
    return float(np.mean(corr)), float(np.mean(sd_p)), float(np.mean(sd_r)), len(corr)


def fmt(v: float | None, spec: str) -> str:
    """``v`` formatted with ``spec``; '-' for None or a non-finite value."""
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, spec)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cases", nargs="*", default=[c for c in CASES if c != "walk"], choices=list(CASES))
    p.add_argument("--mode", action="append", default=[],
                   help="extra mode 'label=override,override' (repeatable); reference, paper and default always run")
    p.add_argument("--noise", action="store_true",
                   help="also run the reference on other episode seeds: its 'effect' is the noise of the table")
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--num-envs", type=int, default=4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--latency-states", type=int, default=30, help="states timed per mode (0: no timing)")
    p.add_argument("--override", nargs="*", default=[], help="extra overrides for every run")
    p.add_argument("--fidelity", action="store_true", help="also measure each case's plan fidelity (slow)")
    p.add_argument("--fidelity-only", action="store_true", help="only the fidelity table")
    p.add_argument("--name", default="guidance", help="results folder under runs/bench")
    args = p.parse_args()
    torch.set_num_threads(1)

    modes = dict(MODES)
    for text in args.mode:
        label, ov = parse_mode(text)
        modes[label] = ov
    if args.noise:
        modes["reference, other seeds"] = [*MODES[REFERENCE], f"seed={args.seed + 1000}"]
    root = Path("runs/bench") / args.name
    header = ("| case | mode | planned | executed | planned effect | executed effect | ratio | viol after 1 s "
              "(all) | stability | E_v | J/m | plan p50 ms (x paper) |")
    lines = [header, "|" + "---|" * (header.count("|") - 1)]
    print("\n".join(lines), flush=True)
    for case in [] if args.fidelity_only else args.cases:
        task_file, term = CASES[case]
        results: dict[str, tuple[dict[str, Any], tuple[float, float] | None]] = {}
        planners: dict[str, Planner] = {}
        states = None
        for label, ov in modes.items():
            run = [f"seed={args.seed}", *ov, *args.override, f"run.episodes={args.episodes}",
                   f"run.seconds={args.seconds}", f"run.num_envs={args.num_envs}"]
            summary, executed, planner = run_case(task_file, run, root / case / label.replace(" ", "_"))
            results[label] = (summary, box_violation(planner, executed, planner.dt))
            planners[label] = planner
            if states is None:
                settle = int(round(SETTLE_S / planner.dt))
                pick = np.linspace(settle, executed.shape[1] - 1, max(args.latency_states, 1)).astype(int)
                S = planner.sampler.state_dim
                states = torch.as_tensor(executed[0, pick, :S], dtype=torch.float32)
        lat: dict[str, float] = {}
        if args.latency_states > 0 and states is not None:
            ref = planners[REFERENCE]
            spec = load_task(task_file, args.override).spec.planner
            keep = ref.horizon + 1 - (spec.horizon - spec.replan_margin)
            lat = time_plans(planners, states, spec.cache_skip, keep, repeats=2)
        ref_sum = results[REFERENCE][0]
        p_ref = ref_sum["reward_terms_planned"][term]
        e_ref = ref_sum["reward_terms_executed"][term]
        for label, (summary, viol) in results.items():
            pv = summary["reward_terms_planned"][term]
            ev = summary["reward_terms_executed"][term]
            dp, de = pv - p_ref, ev - e_ref
            ratio = de / dp if not label.startswith(REFERENCE) and abs(dp) > 1e-12 else float("nan")
            lat_s = "-"
            if label in lat:
                x = lat[label] / lat["paper"] if "paper" in lat else float("nan")
                lat_s = f"{lat[label]:.1f} ({x:.2f}x)"
            v = "-" if viol is None else f"{viol[0]:.3f} ({viol[1]:.2f})"
            line = (f"| {case} | {label} | {pv:.4f} | {ev:.4f} | {dp:+.4f} | {de:+.4f} | {fmt(ratio, '.2f')} | {v} | "
                    f"{summary['stability']:.0%} | {fmt(summary['velocity_error'], '.1%')} | "
                    f"{fmt(summary['energy_per_meter'], '.1f')} | {lat_s} |")
            print(line, flush=True)
            lines.append(line)
    if args.fidelity or args.fidelity_only:
        head = ("| case | term | within-plan correlation, planned vs realized | std across candidates, planned / "
                "realized | plans |")
        flines = [head, "|---|---|---|---|---|"]
        print("\n".join(flines), flush=True)
        for case in args.cases:
            task_file, term = CASES[case]
            c, sp, sr, n = fidelity(task_file, term, [f"seed={args.seed}", *args.override], max(args.episodes // 4, 1),
                                    args.seconds)
            line = f"| {case} | {term} | {c:.2f} | {sp:.4f} / {sr:.4f} | {n} |"
            print(line, flush=True)
            flines.append(line)
        lines += ["", *flines]
    root.mkdir(parents=True, exist_ok=True)
    (root / "table.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
