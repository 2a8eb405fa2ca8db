"""Closed-loop task table: each (task, overrides) case run with `dmpc run`'s machinery, one row each.

    python benchmarks/bench_closed_loop.py --suite targets --episodes 20 --seconds 20
    python benchmarks/bench_closed_loop.py --suite ablation --episodes 4 --seconds 10
    python benchmarks/bench_closed_loop.py --suite deployment --episodes 4
    python benchmarks/bench_closed_loop.py --suite finetune --finetuned runs/finetune/walk --episodes 100 --num-envs 50

Suites:
  targets     walk; energy vs the no-planning baseline; joint position N and P (rear-calf means)
  ablation    joint_position_neg and energy with 1 / 10 / 100 candidates x guidance off/on x
              constraints off/on
  deployment  the forward / turn / backward schedule under configs A, D, E, DDIM-3, E with the old
              repeated-row warm start, and m=3
  finetune    Table II: the pretrained prior (--pretrained, default go2_walk) vs --finetuned at
              0.5 / 0.7 / 1.0 m/s forward, under the robot's domain randomization (the paper's ranges)
Results land in runs/bench/<suite>/<case>/ (summary.json, steps.csv); the table is printed and
written to runs/bench/<suite>/table.md.
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path
from typing import Any

import numpy as np

from dmpc.apps.evaluate import run_one
from dmpc.task import load_task

REAR_CALVES = ("RR_calf", "RL_calf")
SCHEDULE = "env.command.mode=schedule"


def suite(name: str, finetuned: str | None = None,
          pretrained: str = "go2_walk") -> list[tuple[str, str, list[str]]]:
    if name == "targets":
        return [
            ("walk", "tasks/walk.yaml", []),
            ("energy: baseline", "tasks/energy.yaml", ["planner=baseline"]),
            ("energy: walk (no energy term)", "tasks/energy.yaml", ["rewards.energy.weight=0"]),
            ("energy: dmpc", "tasks/energy.yaml", []),
            ("joint N: baseline", "tasks/joint_position_neg.yaml", ["planner=baseline"]),
            ("joint N: dmpc", "tasks/joint_position_neg.yaml", []),
            ("joint P: dmpc", "tasks/joint_position_pos.yaml", []),
        ]
    if name == "ablation":
        cases = []
        for task in ("joint_position_neg", "energy"):
            for n in (1, 10, 100):
                for guidance in (False, True):
                    for projection in (False, True):
                        label = (f"{task} N={n} guidance={'on' if guidance else 'off'} "
                                 f"constraints={'on' if projection else 'off'}")
                        cases.append((label, f"tasks/{task}.yaml",
                                      [f"planner.n_candidates={n}", f"planner.guidance={str(guidance).lower()}",
                                       f"planner.projection={str(projection).lower()}"]))
        return cases
    if name == "deployment":
        return [(f"config {c}", "tasks/walk.yaml", [f"planner=config_{c}", SCHEDULE]) for c in ("A", "D", "E")] + [
            ("DDIM 3 steps", "tasks/walk.yaml", ["planner=ddim3", SCHEDULE]),
            ("config E, warm_tail repeat", "tasks/walk.yaml", ["planner=config_E", "planner.warm_tail=repeat",
                                                              SCHEDULE]),
            ("D=3 m=3 refresh", "tasks/walk.yaml", ["planner.cache_skip=3", SCHEDULE])]
    if name == "finetune":
        if not finetuned:
            raise SystemExit("--suite finetune needs --finetuned <checkpoint folder>")
        cases = []
        for v in (0.5, 0.7, 1.0):
            dr = ["+env.randomization.enabled=true", f"env.command.value=[{v},0.0,0.0]"]
            cases.append((f"{v} m/s pretrained", "tasks/walk.yaml", [*dr, f"checkpoint={pretrained}"]))
            cases.append((f"{v} m/s finetuned", "tasks/walk.yaml", [*dr, f"checkpoint={finetuned}"]))
        return cases
    raise SystemExit(f"unknown suite {name!r}; valid: targets, ablation, deployment, finetune")


def rear_calf_mean(summary: dict[str, Any]) -> float | None:
    joints = summary.get("joint_means", {})
    vals = [joints[j] for j in REAR_CALVES if j in joints]
    return float(np.mean(vals)) if vals else None


def segment_errors(steps_csv: Path, segments: list[tuple[float, float]]) -> list[float | None]:
    """Mean planar velocity error / |cmd| inside each (start, end) time window, after 0.5 s settling."""
    rows = list(csv.DictReader(steps_csv.open()))
    out: list[float | None] = []
    for start, end in segments:
        errs = []
        for r in rows:
            t = float(r["time"])
            if start + 0.5 <= t < end:
                v = np.array([float(r["vx"]), float(r["vy"])])
                c = np.array([float(r["cmd_vx"]), float(r["cmd_vy"])])
                if np.linalg.norm(c) > 1e-6:
                    errs.append(np.linalg.norm(v - c) / np.linalg.norm(c))
        out.append(float(np.mean(errs)) if errs else None)
    return out


def fmt(v: Any, spec: str = ".3f") -> str:
    return "-" if v is None else format(v, spec)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--suite", default="targets")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--num-envs", type=int, default=4)
    p.add_argument("--checkpoint", default=None, help="override every task's checkpoint")
    p.add_argument("--only", default=None, help="run only cases whose label contains this")
    p.add_argument("--finetuned", default=None, help="the finetuned checkpoint folder (--suite finetune)")
    p.add_argument("--pretrained", default="go2_walk",
                   help="the pretrained checkpoint (--suite finetune; default the shipped go2_walk)")
    p.add_argument("--override", nargs="*", default=[], help="extra task overrides for every case, key=value")
    p.add_argument("--name", default=None, help="results folder name under runs/bench (default: the suite)")
    args = p.parse_args()
    root = Path("runs/bench") / (args.name or args.suite)
    lines = ["| case | stability | E_v | energy J/m | rear calf mean | violation planned | violation executed "
             "| plan p50 / p99 ms | extra |", "|---|---|---|---|---|---|---|---|---|"]
    for label, task_file, overrides in suite(args.suite, args.finetuned, args.pretrained):
        if args.only and args.only not in label:
            continue
        seconds = 9.0 if args.suite == "deployment" else args.seconds
        ov = [*overrides, *args.override, f"run.episodes={args.episodes}", f"run.seconds={seconds}",
              f"run.num_envs={args.num_envs}"]
        if args.checkpoint:
            ov.append(f"checkpoint={args.checkpoint}")
        task = load_task(task_file, ov)
        out = root / label.replace(" ", "_").replace(":", "").replace("=", "-")
        summary = run_one(task, out, ov)
        data = json.loads((out / "summary.json").read_text())
        extra = ""
        if args.suite == "deployment":
            segs = segment_errors(out / "steps.csv", [(0.0, 3.0), (3.0, 6.0), (6.0, 9.0)])
            extra = "E_v fwd/turn/back " + " / ".join(fmt(s, ".0%") for s in segs)
        elif "joint" in task_file:
            pen = data["reward_terms_executed"].get("rear_calf")
            extra = f"posture penalty {fmt(pen, '.4f')}"
        line = (f"| {label} | {summary.stability:.0%} | {fmt(summary.measure('velocity_error'), '.1%')} | "
                f"{fmt(summary.measure('energy_per_meter'), '.1f')} | {fmt(rear_calf_mean(data), '.3f')} | "
                f"{summary.violation_planned_max:.1e} | {summary.violation_executed_max:.1e} "
                f"({fmt(summary.violation_executed_settled_max, '.1e')} after 1 s) | "
                f"{summary.plan_latency_ms_p50:.1f} / {summary.plan_latency_ms_p99:.1f} | {extra} |")
        print(line, flush=True)
        lines.append(line)
    root.mkdir(parents=True, exist_ok=True)
    (root / "table.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
