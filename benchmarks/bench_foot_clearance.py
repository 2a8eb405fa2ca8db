"""Executed swing-foot clearance on rough ground: the walk task vs the neural foot-lift task.

    python benchmarks/bench_foot_clearance.py --episodes 4 --seconds 10

Each task runs its closed loop (lockstep MPC, the task's planner) on the Go2's rough terrain; from the
simulator's privileged ``foot_pos`` / ``foot_contact`` the clearance of every swing foot above the stance
feet is measured per step (the same definition as the ``foot_clearance`` reward-model label,
:func:`dmpc.reward_models.foot_clearance`). Prints one row per task: stability, E_v, mean executed
clearance, and the reward model's own estimate on the chosen plans.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from dmpc import robots
from dmpc.closed_loop import _state_from
from dmpc.mpc.runtime import MPCController
from dmpc.planner import build_planner, load_task_checkpoint
from dmpc.reward_models import foot_clearance
from dmpc.task import load_task

TASKS = [("walk (rough)", "tasks/walk.yaml", ["+env.terrain=rough"]), ("foot lift", "tasks/foot_lift_rough.yaml", [])]


def run(task_file: str, overrides: list[str], episodes: int, seconds: float) -> dict[str, float]:
    task = load_task(task_file, overrides)
    loaded = load_task_checkpoint(task, task.spec.planner.device)
    planner = build_planner(task, loaded)
    envs = [robots.make(task.spec.robot, task.spec.env) for _ in range(episodes)]
    states, alive = [], np.ones(episodes, dtype=bool)
    for i, env in enumerate(envs):
        _, info = env.reset(seed=task.spec.seed * 10_007 + i)
        states.append(_state_from(None, info))  # type: ignore[arg-type]
    ctrl = MPCController.from_spec(planner.sampler, planner.layout, task.spec.planner, seed=task.spec.seed)
    ctrl.reset(torch.as_tensor(np.stack(states), dtype=torch.float32, device=planner.device))
    clear, vel_err, model_est = [], [], []
    falls = 0
    steps = int(round(seconds / planner.dt))
    for step in range(steps):
        action = ctrl.act(torch.as_tensor(np.stack(states), dtype=torch.float32, device=planner.device))
        terms = getattr(ctrl.last_result, "reward_terms", {}) or {}
        if "foot_lift" in terms:
            model_est.append(float(terms["foot_lift"].mean()))
        act = action.detach().cpu().numpy().astype(np.float64)
        for i, env in enumerate(envs):
            if not alive[i]:
                continue
            _, _, terminated, truncated, info = env.step(act[i])
            states[i] = _state_from(None, info)  # type: ignore[arg-type]
            if step * planner.dt >= 1.0:  # leave out the stand-up from the spawn pose
                z = np.asarray(info["foot_pos"])[None, None, :, 2]
                contact = np.asarray(info["foot_contact"], dtype=bool)[None, None]
                if not contact.all():
                    clear.append(float(foot_clearance(z, contact)[0]))
                c, v = np.asarray(info["command"]), np.asarray(info["base_lin_vel"])
                vel_err.append(float(np.linalg.norm(v[:2] - c[:2]) / max(np.linalg.norm(c[:2]), 1e-6)))
            if terminated:
                falls += 1
            if terminated or truncated:
                alive[i] = False
        if not alive.any():
            break
    ctrl.close()
    return {"stability": 1.0 - falls / episodes, "E_v": float(np.mean(vel_err)), "clearance": float(np.mean(clear)),
            "model": float(np.mean(model_est)) if model_est else float("nan")}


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
