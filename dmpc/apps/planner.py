"""Assemble a ready planner from a task and a checkpoint: model + scheduler + objective -> sampler.

    loaded = load_task_checkpoint(task, device)
    planner = build_planner(task, loaded)          # Planner(sampler, objective, layout, ...)

Checks made here, each a one-line DmpcError: the checkpoint exists and is ours, its layout is the
robot's (or the task's), the task's horizon and step count fit what the model was trained with.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from dmpc import robots
from dmpc.assets import ASSETS
from dmpc.device import resolve_device
from dmpc.diffusion.schedulers import DDIMScheduler, Scheduler
from dmpc.errors import DmpcError
from dmpc.io.checkpoint import LoadedCheckpoint, check_layout, checkpoint_paths, load_checkpoint
from dmpc.layout import Layout
from dmpc.sampler import DiffusionSampler
from dmpc.task import Objective, Task, resolve_layout


def checkpoint_path(task: Task) -> Path:
    """Where the task's checkpoint is: as written (absolute, or relative to the task file, then the
    working directory, then a checkpoint shipped in ``dmpc/assets/``, e.g. ``go2_walk_small``), or the
    robot's shipped checkpoint when the task names none."""
    ref = task.spec.checkpoint
    if ref is None:
        return robots.default_checkpoint(task.spec.robot)
    p = Path(ref).expanduser()
    candidates = [p] if p.is_absolute() else [task.base_dir / p, Path.cwd() / p, ASSETS / p]
    for c in candidates:
        files = checkpoint_paths(c)
        if files.meta.is_file() or files.weights.is_file():
            return c
    raise DmpcError(f"checkpoint: file not found: {ref} (looked in {', '.join(str(c.parent) for c in candidates)})")


def load_task_checkpoint(task: Task, device: str | torch.device = "auto") -> LoadedCheckpoint:
    """Load the task's checkpoint on ``device`` and check it against the robot's layout."""
    path = checkpoint_path(task)
    try:
        loaded = load_checkpoint(path, resolve_device(device))
    except DmpcError as exc:
        raise DmpcError(f"checkpoint: {exc}") from None
    robot_layout, _ = resolve_layout(task.spec)
    check_layout(loaded.layout, robot_layout)
    return loaded


def make_scheduler(task: Task, loaded: LoadedCheckpoint) -> Scheduler:
    """The inference scheduler: the checkpoint's DDPM, or DDIM over its K training steps."""
    train = loaded.scheduler()
    p = task.spec.planner
    if p.scheduler == "ddpm":
        if p.steps != train.num_train_steps:
            raise DmpcError(f"planner.steps: DDPM runs the {train.num_train_steps} steps the model was trained "
                            f"with, got {p.steps} (use planner.scheduler=ddim for fewer)")
        return train
    if p.steps > train.num_train_steps:
        raise DmpcError(f"planner.steps: DDIM can use at most the {train.num_train_steps} training steps, "
                        f"got {p.steps}")
    return DDIMScheduler(num_train_steps=train.num_train_steps, num_inference_steps=p.steps, eta=0.0,
                         beta_schedule=train.beta_schedule, beta_start=train.beta_start, beta_end=train.beta_end,
                         clip_sample=train.clip_sample)


@dataclass
class Planner:
    """Everything a closed loop needs to plan: the sampler and the objective it plans against."""

    sampler: DiffusionSampler
    objective: Objective
    layout: Layout
    horizon: int
    dt: float
    device: torch.device


def build_planner(task: Task, loaded: LoadedCheckpoint) -> Planner:
    """Bind the task's rewards and constraints to the checkpoint's layout and make the sampler."""
    p = task.spec.planner
    if p.horizon != loaded.horizon:
        raise DmpcError(f"planner.horizon: the checkpoint was trained with H = {loaded.horizon}, the task says "
                        f"{p.horizon}")
    device = loaded.wrapper.device
    if device.type == "cpu" and p.cpu_threads is not None:
        torch.set_num_threads(p.cpu_threads)
    objective = task.build_objective(loaded.layout, loaded.horizon + 1, loaded.dt, device=str(device))
    sampler = DiffusionSampler(
        loaded.wrapper, make_scheduler(task, loaded), objective.reward, objective.constraints, loaded.layout,
        loaded.dt, n_candidates=p.n_candidates, guidance_scale=p.guidance_scale, guidance=p.guidance,
        projection=p.projection, warm_tail=p.warm_tail)
    return Planner(sampler=sampler, objective=objective, layout=loaded.layout, horizon=loaded.horizon,
                   dt=loaded.dt, device=device)
