"""Executed swing-foot clearance on rough ground: the walk task vs the neural foot-lift task.

    python benchmarks/bench_foot_clearance.py --episodes 4 --seconds 10

Each task runs its closed loop (lockstep MPC, the task's planner) on the Go2's rough terrain; from the
simulator's privileged ``foot_pos`` / ``foot_contact`` the clearance of every swing foot above the stance
feet is measured per step (the same definition as the ``foot_clearance`` reward-model label,
:func:`dmpc.robots.go2.labels.swing_clearance`). Prints one row per task: stability, E_v, mean executed
clearance, and the reward model's own estimate on the chosen plans.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from dmpc import robots
from dmpc.apps.evaluate import run_episodes
from dmpc.apps.planner import build_planner, load_task_checkpoint
from dmpc.robots.go2.labels import swing_clearance as foot_clearance
from dmpc.task import load_task

TASKS = [("walk (rough)", "tasks/walk.yaml", ["+env.terrain=rough"]), ("foot lift", "tasks/foot_lift_rough.yaml", [])]


def run(task_file: str, overrides: list[str], episodes: int, seconds: float) -> dict[str, float]:
    ov = [*overrides, f"run.episodes={episodes}", f"run.num_envs={episodes}", f"run.seconds={seconds}"]
    task = load_task(task_file, ov)
    planner = build_planner(task, load_task_checkpoint(task, task.spec.planner.device))
    clear: list[float] = []

    def measure(episode: int, step: int, info: dict[str, Any]) -> None:
        if step * planner.dt < 1.0:  # leave out the stand-up from the spawn pose
            return
        contact = np.asarray(info["foot_contact"], dtype=bool)[None, None]
        if not contact.all():
            clear.append(float(foot_clearance(np.asarray(info["foot_pos"])[None, None, :, 2], contact)[0]))

    with tempfile.TemporaryDirectory() as out:
        summary = run_episodes(task, planner, Path(out), env_factory=lambda cfg: robots.make(task.spec.robot, cfg),
                               overrides=ov, on_step=measure)
    lift = summary.reward_terms_planned.get("foot_lift", float("nan"))
    return {"stability": summary.stability, "E_v": summary.measure("velocity_error") or float("nan"),
            "clearance": float(np.mean(clear)), "model": lift}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=4, help="envs, planned in one batch")
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--lift", nargs="*", default=[], help="extra overrides of the foot-lift task, key=value")
    args = p.parse_args()
    print("| task | stability | E_v | executed swing clearance (m) | reward model on plans (m) |")
    print("|---|---|---|---|---|")
    for label, task_file, overrides in TASKS:
        if label == "foot lift" and args.lift:
            overrides, label = [*overrides, *args.lift], f"{label} ({' '.join(args.lift)})"
        r = run(task_file, overrides, args.episodes, args.seconds)
        print(f"| {label} | {r['stability']:.0%} | {r['E_v']:.1%} | {r['clearance']:.4f} | {r['model']:.4f} |",
              flush=True)


if __name__ == "__main__":
    main()
