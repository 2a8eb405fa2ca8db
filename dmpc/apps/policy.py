"""The Diffusion Policy baseline: action-only diffusion conditioned on the current observation.

The paper's Table I compares Diffusion-MPC with a Diffusion Policy: the same denoiser family, but it
models only the action chunk a_t .. a_{t+H} given the observation o_t, so no reward can guide it and
no state constraint can be projected. Here its "trajectory" has L = H + 1 rows of W = O + A columns,
``[o_t, a_{t+i}]`` (the observation repeated on every row): the model is conditioned by inpainting,
the observation columns are clean at every row in training and re-imposed at every denoising step.

    policy = train_policy(PolicyConfig(dataset="data/go2.h5", out="runs/policy"))   # a checkpoint folder
    sampler = PolicySampler(load_checkpoint(path), robot_layout)   # plans like a DiffusionSampler

The observation is a subset of the robot's state fields (its entry's ``policy_obs``; for the Go2 the
45 proprioceptive columns, everything but the trunk's linear velocity). :class:`PolicySampler`
satisfies the controller's ``Sampler`` protocol: its plan's action columns are the policy's chunk and
its state columns repeat s0 (the policy predicts no states), so ``dmpc run task.yaml
planner=diffusion_policy`` runs it in the same receding-horizon loop and scores what it executed.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import torch
from pydantic import Field

from dmpc import robots
from dmpc.apps import distributed
from dmpc.apps.progress import ProgressView
from dmpc.device import resolve_device
from dmpc.diffusion.denoiser import DenoiserWrapper
from dmpc.diffusion.normalizer import Normalizer
from dmpc.diffusion.schedulers import DDIMScheduler, DDPMScheduler, Scheduler
from dmpc.diffusion.training import ema_update, optimizer_step
from dmpc.errors import DmpcError
from dmpc.io.checkpoint import CheckpointMeta, LoadedCheckpoint, save_checkpoint
from dmpc.io.dataset import Dataset, dataset_dt
from dmpc.io.files import ensure_dir, file_sha256
from dmpc.io.windows import WindowSet, split_windows
from dmpc.layout import Field as LayoutField
from dmpc.layout import Layout
from dmpc.models import build_model, model_names
from dmpc.settings import Settings

KIND = "diffusion_policy"


class PolicyConfig(Settings):
    """Settings of one Diffusion Policy training run (unknown keys refused)."""

    source: ClassVar[str] = "policy config"

    dataset: str = Field(description="HDF5 episode file (the same demonstrations as the prior)")
    out: str = Field("runs/policy", description="output folder (a checkpoint folder)")
    robot: str | None = Field(None, description="whose observation fields; None: the dataset's robot")
    horizon: int = Field(11, ge=1, description="H: the chunk is H + 1 actions")
    steps: int = Field(8000, ge=1, description="optimizer steps")
    batch_size: int = Field(256, ge=1)
    lr: float = Field(5e-4, gt=0)
    weight_decay: float = Field(1e-4, ge=0)
    warmup_steps: int = Field(200, ge=0)
    grad_clip: float | None = Field(1.0, gt=0)
    ema_decay: float = Field(0.995, ge=0, lt=1)
    diffusion_steps: int = Field(10, ge=1, description="K")
    model: str = Field("unet", description="denoiser architecture: " + ", ".join(model_names()))
    model_kwargs: dict[str, Any] = Field(default_factory=dict)
    seed: int = 0
    device: str = "auto"
    val_fraction: float = Field(0.1, ge=0, lt=1)
    progress: bool = True
    overwrite: bool = False


def obs_fields(robot: str, layout: Layout) -> list[str]:
    """The state fields a policy of ``robot`` observes (its entry's ``policy_obs``, else every state field)."""
    names = robots.get(robot).policy_obs
    state = [f.name for f in layout.fields if f.kind == "state"]
    if names is None:
        return state
    missing = [n for n in names if n not in state]
    if missing:
        raise DmpcError(f"robot '{robot}': policy_obs names fields the layout lacks: {', '.join(missing)}")
    return list(names)


def policy_layout(layout: Layout, observed: list[str]) -> Layout:
    """The policy's row: the observed state fields (kind "state") then the robot's action fields."""
    fields = [layout.field(n) for n in observed]
    actions = [f for f in layout.fields if f.kind == "action"]
    return Layout(tuple([*(LayoutField(f.name, f.width, "state", f.elements) for f in fields), *actions]))


def policy_windows(ds: Dataset, layout: Layout, observed: list[str], length: int) -> WindowSet:
    """Windows of the policy's rows: each window's first observation broadcast over its L action rows."""
    base = WindowSet.from_dataset(ds, length)
    obs_cols = [c for n in observed for c in layout.index(n)]
    act_cols = layout.indices("action")
    idx = torch.arange(base.num_windows)
    windows = base.gather(idx)  # (N, L, W)
    obs = windows[:, :1, obs_cols].expand(-1, length, -1)
    rows = torch.cat([obs, windows[:, :, act_cols]], dim=-1)
    return WindowSet.from_windows(rows, base.episode_ids)


def policy_loss(wrapper: DenoiserWrapper, scheduler: Scheduler, batch: torch.Tensor, n_obs: int,
                generator: torch.Generator | None) -> torch.Tensor:
    """x0 loss on the action columns, the observation columns clean at every row (conditioning)."""
    x0 = wrapper.normalize(batch)
    k = scheduler.sample_training_steps(batch.shape[0], batch.device, generator)
    noise = torch.randn(x0.shape, generator=generator, device=x0.device, dtype=x0.dtype)
    x_k = scheduler.add_noise(x0, noise, k).clone()
    x_k[:, :, :n_obs] = x0[:, :, :n_obs]
    pred = wrapper.model(x_k, k)
    return (pred[:, :, n_obs:] - x0[:, :, n_obs:]).pow(2).mean()


@dataclass
class PolicyTrainResult:
    path: Path
    step: int
    history: list[dict[str, float]] = field(default_factory=list)
    val_loss: float | None = None


def train_policy(cfg: PolicyConfig) -> PolicyTrainResult:
    """Train a Diffusion Policy on ``cfg.dataset``; the output folder is a loadable checkpoint.

    One process only: under ``torchrun`` with several processes it refuses to start (they would be
    independent copies writing the same files; :mod:`dmpc.apps.distributed` is not wired in here).
    """
    world = distributed.context(cfg.device).world_size
    if world > 1:
        raise DmpcError(f"train-policy is not data-parallel: launched with world size {world}; run it as one "
                        "process (dmpc train, train-reward and finetune run under torchrun)")
    if not Path(cfg.dataset).is_file():
        raise DmpcError(f"dataset: file not found: {cfg.dataset}")
    out = ensure_dir(cfg.out)
    if (out / "checkpoint.json").exists() and not cfg.overwrite:
        raise DmpcError(f"out: {out} already holds a checkpoint; pass overwrite=True to replace it")
    ds = Dataset(cfg.dataset)
    robot = cfg.robot or str((ds.meta.get("collect") or {}).get("robot") or "go2")
    observed = obs_fields(robot, ds.layout)
    layout = policy_layout(ds.layout, observed)
    dt = dataset_dt(ds)
    if dt is None:
        raise DmpcError(f"dataset {cfg.dataset}: records no control period (env_config.control_dt)")
    length = cfg.horizon + 1
    data = policy_windows(ds, ds.layout, observed, length)
    if data.num_windows == 0:
        raise DmpcError(f"dataset {cfg.dataset}: no episode has {length} steps (horizon + 1)")
    n_obs = sum(ds.layout.field(n).width for n in observed)
    device = resolve_device(cfg.device)
    train_idx, val_idx = split_windows(data.num_windows, data.episode_ids, cfg.val_fraction, cfg.seed)
    normalizer = Normalizer.fit(data.covered_rows(train_idx))
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        model = build_model(cfg.model, length, layout.dim, **cfg.model_kwargs).to(device)
    ema = copy.deepcopy(model).requires_grad_(False).eval()
    wrapper = DenoiserWrapper(model, normalizer).to(device)
    ema_wrapper = DenoiserWrapper(ema, wrapper.normalizer)
    scheduler = DDPMScheduler(cfg.diffusion_steps, "cosine")
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    gen = torch.Generator(device=device).manual_seed(cfg.seed)
    rows = data.rows.to(device)
    starts = data.starts[train_idx].to(device)
    offsets = torch.arange(length, device=device)
    params = [p for p in model.parameters() if p.requires_grad]
    history: list[dict[str, float]] = []
    acc = 0.0
    with ProgressView(cfg.progress) as view:
        bar = view.add("policy", total=cfg.steps)
        for step in range(cfg.steps):
            lr = cfg.lr * min(1.0, (step + 1) / max(cfg.warmup_steps, 1))
            lr *= 0.55 + 0.45 * math.cos(math.pi * step / cfg.steps)
            for g in opt.param_groups:
                g["lr"] = lr
            pick = torch.randint(0, starts.numel(), (cfg.batch_size,), device=device, generator=gen)
            batch = rows[starts[pick][:, None] + offsets[None, :]]
            loss = policy_loss(wrapper, scheduler, batch, n_obs, gen)
            optimizer_step(opt, loss, params, cfg.grad_clip)
            ema_update(ema, model, min(cfg.ema_decay, (1 + step) / (10 + step)))
            value = float(loss.detach())
            if not math.isfinite(value):
                raise DmpcError(f"policy training diverged at step {step}: loss is {value}; lower lr")
            acc += value
            if (step + 1) % 100 == 0 or step + 1 == cfg.steps:
                history.append({"step": step + 1, "loss": acc / ((step % 100) + 1)})
                view.update(bar, completed=step + 1, info=f"loss {history[-1]['loss']:.4f}")
                acc = 0.0
    val_loss = None
    if val_idx.numel():
        with torch.no_grad():
            vgen = torch.Generator(device=device).manual_seed(cfg.seed + 1)
            vb = data.gather(val_idx[:4096]).to(device)
            val_loss = float(policy_loss(ema_wrapper, scheduler, vb, n_obs, vgen))
    meta = CheckpointMeta(layout=layout, horizon=cfg.horizon, dt=float(dt), step=cfg.steps,
                          train_config=cfg.model_dump(mode="json"), dataset_path=str(Path(cfg.dataset).resolve()),
                          dataset_sha256=file_sha256(cfg.dataset),
                          extra={"kind": KIND, "robot": robot, "observed_fields": observed, "val_loss": val_loss,
                                 "train_loss": history[-1]["loss"] if history else None})
    save_checkpoint(out, wrapper, scheduler, meta, ema=ema, include_raw=False)
    return PolicyTrainResult(path=out, step=cfg.steps, history=history, val_loss=val_loss)


@dataclass
class _Plan:
    """What the controller reads from a plan (and the summary: the policy plans no reward terms)."""

    trajectory: torch.Tensor  # (E, L, W) in the robot's layout
    reward_terms: dict[str, torch.Tensor] = field(default_factory=dict)


class PolicySampler:
    """A trained Diffusion Policy behind the controller's ``Sampler`` protocol (see the module docstring).

    ``plan(s0 (E, S))``: the observation columns of s0, a full reverse run (DDPM, or DDIM with
    ``steps`` < K) re-imposing them at every step, the chunk's actions into a robot-layout trajectory.
    Warm starts are ignored (every plan is from noise).
    """

    def __init__(self, loaded: LoadedCheckpoint, robot_layout: Layout, steps: int | None = None) -> None:
        extra = loaded.meta.get("extra", {})
        if extra.get("kind") != KIND:
            raise DmpcError(f"checkpoint: {loaded.paths.meta} is not a diffusion policy (train one with "
                            f"dmpc train --kind policy)")
        self.wrapper, self.layout = loaded.wrapper, robot_layout
        self.observed = list(extra["observed_fields"])
        state_idx = robot_layout.indices("state")
        self.obs_cols = [state_idx.index(c) for n in self.observed for c in robot_layout.index(n)]
        self.n_obs = len(self.obs_cols)
        self.action_cols = robot_layout.indices("action")
        if self.n_obs + len(self.action_cols) != loaded.layout.dim:
            raise DmpcError(f"checkpoint: the policy's rows ({loaded.layout.dim} columns) do not fit this robot's "
                            f"observation ({self.n_obs}) and action ({len(self.action_cols)})")
        train = loaded.scheduler()
        k = train.num_train_steps if steps is None else int(steps)
        self.scheduler: Scheduler = train if k == train.num_train_steps else DDIMScheduler(
            train.num_train_steps, k, beta_schedule=train.beta_schedule)
        self.length = loaded.horizon + 1  # L = H + 1 rows, as the controller checks

    @torch.no_grad()
    def plan(self, s0: torch.Tensor, warm_start: torch.Tensor | None = None, skip_steps: int = 0,
             generator: torch.Generator | None = None, warm_rows: int | None = None) -> _Plan:
        w = self.wrapper
        E, L = s0.shape[0], self.length
        obs = s0[:, self.obs_cols].to(w.dtype)
        obs_phys = torch.cat([obs, torch.zeros(E, len(self.action_cols), dtype=w.dtype, device=s0.device)], -1)
        obs_norm = w.normalize(obs_phys[:, None, :].expand(-1, L, -1))[:, :, :self.n_obs]
        x = torch.randn((E, L, w.dim), generator=generator, device=s0.device, dtype=w.dtype)
        for k in self.scheduler.timesteps_from(0):
            x[:, :, :self.n_obs] = obs_norm
            pred = w.model(x, torch.full((E,), k, dtype=torch.long, device=s0.device))
            x = self.scheduler.step(pred, k, x, generator)
        actions = w.unnormalize(x)[:, :, self.n_obs:]
        traj = torch.zeros((E, L, self.layout.dim), dtype=w.dtype, device=s0.device)
        traj[:, :, self.layout.indices("state")] = s0.to(w.dtype)[:, None, :]
        traj[:, :, self.action_cols] = actions
        return _Plan(traj)
