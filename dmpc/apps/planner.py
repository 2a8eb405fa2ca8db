"""Assemble a ready planner from a task and a checkpoint: model + scheduler + objective -> sampler.

    loaded = load_task_checkpoint(task, device)
    planner = build_planner(task, loaded)          # Planner(sampler, objective, layout, ...)

Checks made here, each a one-line DmpcError: the checkpoint exists and is ours, its layout is the
robot's (or the task's), the task's horizon and step count fit what the model was trained with.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from dmpc import robots
from dmpc.assets import ASSETS
from dmpc.device import resolve_device
from dmpc.diffusion.compiled import CompiledDenoiser, compiled_denoiser, resolve_mode
from dmpc.diffusion.denoiser import DenoiserWrapper
from dmpc.diffusion.schedulers import DDIMScheduler, Scheduler
from dmpc.errors import DmpcError
from dmpc.io.checkpoint import LoadedCheckpoint, check_layout, checkpoint_paths, load_checkpoint
from dmpc.io.files import user_path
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
    return _find_checkpoint(task, ref, "checkpoint")


def _find_checkpoint(task: Task, ref: str, key: str) -> Path:
    p = user_path(ref, key)
    candidates = [p] if p.is_absolute() else [task.base_dir / p, Path.cwd() / p, ASSETS / p]
    for c in candidates:
        files = checkpoint_paths(c)
        if files.meta.is_file() or files.weights.is_file():
            return c
    raise DmpcError(f"{key}: file not found: {ref} (looked in {', '.join(str(c.parent) for c in candidates)})")


def load_task_checkpoint(task: Task, device: str | torch.device = "auto") -> LoadedCheckpoint:
    """Load the task's checkpoint on ``device`` and check it against the robot's layout."""
    try:
        dev = resolve_device(device)
    except DmpcError as exc:
        raise DmpcError(f"planner.{exc}") from None
    path = checkpoint_path(task)
    try:
        loaded = load_checkpoint(path, dev)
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
    plans_states: bool = True  # False for the Diffusion Policy: its plans hold actions only


def activation_bytes(wrapper: Any) -> int:
    """Bytes of every module output of one model forward on one trajectory (an upper bound on what one
    more candidate costs), measured with forward hooks on a (1, L, W) probe."""
    total = 0

    def hook(_m: Any, _i: Any, out: Any) -> None:
        nonlocal total
        for t in out if isinstance(out, (tuple, list)) else (out,):
            if isinstance(t, torch.Tensor):
                total += t.numel() * t.element_size()

    handles = [m.register_forward_hook(hook) for m in wrapper.model.modules()]
    try:
        with torch.no_grad():
            x = torch.zeros((1, wrapper.length, wrapper.dim), device=wrapper.device, dtype=wrapper.dtype)
            wrapper.model(x, torch.ones(1, dtype=torch.long, device=wrapper.device))
    finally:
        for h in handles:
            h.remove()
    return total


def available_bytes(device: torch.device) -> int | None:
    """Free memory on ``device`` (MemAvailable on the host; the CUDA allocator's free memory), or None."""
    if device.type == "cuda":
        free, _ = torch.cuda.mem_get_info(device)
        return int(free)
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        return None
    return None


def check_batch_fits(task: Task, loaded: LoadedCheckpoint) -> None:
    """Refuse a plan batch (N candidates x E envs) whose model activations cannot fit in free memory.

    Guidance keeps the activations for a backward pass, so the estimate doubles with it.
    """
    p, run = task.spec.planner, task.spec.run
    batch = p.n_candidates * run.num_envs
    need = batch * activation_bytes(loaded.wrapper) * (2 if p.guidance else 1)
    free = available_bytes(loaded.wrapper.device)
    if free is not None and need > 0.8 * free:
        raise DmpcError(f"planner.n_candidates: {p.n_candidates} candidates x {run.num_envs} env(s) = {batch:,} "
                        f"trajectories per plan need about {need / 2**30:.1f} GiB for the model alone; "
                        f"{loaded.wrapper.device} has {free / 2**30:.1f} GiB free")


def build_policy_planner(task: Task) -> Planner:
    """The Diffusion Policy baseline behind the same Planner interface (``planner.kind: diffusion_policy``).

    Its checkpoint is ``planner.policy_checkpoint`` (else the task's); the task's rewards and constraints
    are bound to the robot's layout to score what it executes; the policy neither plans with them nor
    is projected onto the constraints.
    """
    from dmpc.apps.policy import PolicySampler

    p = task.spec.planner
    try:
        dev = resolve_device(p.device)
    except DmpcError as exc:
        raise DmpcError(f"planner.{exc}") from None
    ref = p.policy_checkpoint or task.spec.checkpoint
    if ref is None:
        raise DmpcError("planner.policy_checkpoint: diffusion_policy needs a policy checkpoint "
                        "(dmpc train --kind policy)")
    path = _find_checkpoint(task, ref, "planner.policy_checkpoint")
    try:
        loaded = load_checkpoint(path, dev)
    except DmpcError as exc:
        raise DmpcError(f"planner.policy_checkpoint: {exc}") from None
    layout, dt = resolve_layout(task.spec)
    if p.horizon != loaded.horizon:
        raise DmpcError(f"planner.horizon: the policy was trained with H = {loaded.horizon}, the task says {p.horizon}")
    if dev.type == "cpu" and p.cpu_threads is not None:
        torch.set_num_threads(p.cpu_threads)
    sampler = PolicySampler(loaded, layout, steps=p.steps if p.scheduler == "ddim" else None)
    objective = task.build_objective(layout, loaded.horizon + 1, loaded.dt, device=str(dev))
    return Planner(sampler=sampler, objective=objective, layout=layout, horizon=loaded.horizon,  # type: ignore[arg-type]
                   dt=loaded.dt, device=dev, plans_states=False)


def build_planner(task: Task, loaded: LoadedCheckpoint, *, record: bool = True) -> Planner:
    """Bind the task's rewards and constraints to the checkpoint's layout and make the sampler.

    With ``planner.compile`` other than ``eager`` the denoiser is traced (or compiled) and, when
    ``record``, the reward gradient guidance follows is recorded now (:mod:`dmpc.rewards.gradient`),
    and plans are recorded as whole graphs (:mod:`dmpc.recorded_plan`): now for the realtime clock,
    else once a kind of plan recurs. ``record=False`` (``dmpc validate``: one plan) keeps autograd and
    plans op by op.
    """
    p = task.spec.planner
    if p.horizon != loaded.horizon:
        raise DmpcError(f"planner.horizon: the checkpoint was trained with H = {loaded.horizon}, the task says "
                        f"{p.horizon}")
    check_batch_fits(task, loaded)
    device = loaded.wrapper.device
    if device.type == "cpu" and p.cpu_threads is not None:
        torch.set_num_threads(p.cpu_threads)
    objective = task.build_objective(loaded.layout, loaded.horizon + 1, loaded.dt, device=str(device))
    wrapper = loaded.wrapper
    if p.compile != "eager":  # the same weights and normalizer, the forward traced or compiled
        model = compiled_denoiser(loaded.wrapper.model, p.compile)
        if isinstance(model, CompiledDenoiser) and not model.eager.training:  # built now, not in the first plans
            E = task.spec.run.num_envs
            model.prepare((p.n_candidates * E, E), device, loaded.wrapper.dtype)
        wrapper = DenoiserWrapper(model, loaded.wrapper.normalizer)
    sampler = DiffusionSampler(
        wrapper, make_scheduler(task, loaded), objective.reward, objective.constraints, loaded.layout,
        loaded.dt, n_candidates=p.n_candidates, guidance_scale=p.guidance_scale, guidance=p.guidance,
        projection=p.projection, warm_tail=p.warm_tail, guidance_mode=p.guidance_mode,
        guidance_norm=p.guidance_norm, guidance_schedule=p.guidance_schedule, guidance_substeps=p.guidance_substeps,
        guidance_last_step=p.guidance_last_step, trace_reward_gradient=record and resolve_mode(p.compile) != "eager",
        record_plans=record and resolve_mode(p.compile) != "eager")
    sampler.prepare_guidance(task.spec.run.num_envs)
    if task.spec.run.clock == "realtime":  # recording mid-run would cost deadlines; lockstep records when hot
        sampler.prepare_plans(task.spec.run.num_envs, p.cache_skip)
    return Planner(sampler=sampler, objective=objective, layout=loaded.layout, horizon=loaded.horizon,
                   dt=loaded.dt, device=device)


def dry_run(planner: Planner) -> dict[str, Any]:
    """Plan once from the prior's mean state and check every reward term on the candidates.

    Each term must return a floating (B,) tensor, finite on these plausible trajectories, and, where
    guidance is on and the term's weight is not 0, depend differentiably on the trajectory (a
    detached tensor, ``.item()``, ``argmax`` or an integer output gives guidance nothing). Failures
    are one-line DmpcErrors naming ``rewards.<key>``. Returns the plan's per-term means.
    """
    from dmpc.layout import Trajectory

    sampler, layout = planner.sampler, planner.layout
    offset = sampler.wrapper.normalizer.offset.detach()
    s0 = offset[layout.indices("state")].reshape(1, -1).to(device=planner.device, dtype=sampler.wrapper.dtype)
    gen = torch.Generator(device=planner.device).manual_seed(0)
    result = sampler.plan(s0, generator=gen)
    tau = result.candidates.reshape(-1, *result.candidates.shape[2:]).detach()
    reward = planner.objective.reward
    guided = sampler.guidance and sampler.guidance_scale > 0
    for name, weight, fn in getattr(reward, "_entries", []):
        where = f"rewards.{name}"
        leaf = tau.clone().requires_grad_(guided)
        with torch.enable_grad():
            try:
                r = fn(Trajectory(leaf, layout, planner.dt))
            except DmpcError:
                raise
            except Exception as exc:
                raise DmpcError(f"{where}: raised {type(exc).__name__} on a planned trajectory: {exc}") from None
            if not isinstance(r, torch.Tensor) or r.shape != (tau.shape[0],):
                got = tuple(r.shape) if isinstance(r, torch.Tensor) else type(r).__name__
                raise DmpcError(f"{where}: must return a ({tau.shape[0]},) tensor, got {got}")
            if not r.dtype.is_floating_point:
                raise DmpcError(f"{where}: returned {r.dtype}; a reward must be a floating tensor (guidance needs "
                                "its gradient)")
            if not bool(torch.isfinite(r).all()):
                raise DmpcError(f"{where}: returned NaN/inf on a planned trajectory")
            if guided and weight != 0.0:
                grad = torch.autograd.grad(r.sum(), leaf, allow_unused=True)[0] if r.requires_grad else None
                if grad is None or not bool((grad != 0).any()):
                    raise DmpcError(f"{where}: gives guidance no gradient (a detached tensor, .item(), argmax or an "
                                    f"integer result?); make it differentiable, or set planner.guidance=false")
    return {k: float(v.mean()) for k, v in result.reward_terms.items()}
