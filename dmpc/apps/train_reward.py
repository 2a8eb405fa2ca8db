"""Neural reward models: f_phi(tau_k, k) -> (B,), the reward of the CLEAN trajectory read from a noisy one.

The paper plans towards quantities that the planner's state does not contain (the base height) or
that are expensive to model analytically (mechanical energy) with a learned, trajectory-level reward
model that sees the *noisy* trajectory of the current denoising step, so that its gradient can guide
every step of the sampler. This module trains and loads such models::

    cfg = RewardModelConfig(dataset="data/go2.h5", out="runs/rm/base_height", label="base_height")
    path = train_reward_model(cfg)                      # -> the output folder (a loadable reward model)
    rm = load_reward_model(path)                        # LoadedRewardModel
    value = rm.model(tau, k)                            # (B, L, D) physical, (B,) long -> (B,) label units

and :class:`dmpc.rewards.neural.NeuralReward` (term ``neural_reward``) plugs one into a task.

Labels (one scalar per window of L = H + 1 steps ``t .. t + H``; HIGHER is always better)
-----------------------------------------------------------------------------------------
``base_height``     m. Mean over the window's L time points of the dataset's ``base_height`` label
                    (trunk height above the ground under it), aligned with ``state[t + j]``.
``mech_energy``     J, **negated**: ``-sum_j mech_power[t + j + 1] * dt`` over the L actions of the
                    window (``mech_power`` of time point ``t + j + 1`` is the mean over the substeps of
                    sum_joints |tau qdot| produced by action ``a[t + j]``, hence label offset 1). The
                    label is minus the energy so that a larger value is the better (cheaper) trajectory.
``foot_clearance``  m. Mean height of the swing feet above a local ground reference, over every
                    (time point, foot) of the window whose foot is not in contact
                    (``foot_contact`` False). The ground reference at a time point is the mean ``z`` of
                    ``foot_pos`` over the feet in contact then (the stance feet stand on the ground), or
                    the lowest foot's ``z`` when no foot is in contact; a swing foot's clearance is
                    ``max(z_foot - reference, 0)``. This is well defined on slopes and rough ground
                    (it needs no height map). A window without swing steps has clearance 0.

Noise. A training example is a dataset window normalized with the trajectory normalizer (the
prior's when ``prior`` is given, else fitted on the training windows), noised with the scheduler's
``add_noise`` at a step ``k`` drawn uniformly from ``0..K`` (``k = 0`` is the clean window). The first
step is noised like the others by default: with ``condition_first_state`` it stays clean (as the
sampler imposes s0 there), but then the model learns to read the label almost entirely off s0 (in the
demonstrations the base height, say, hardly changes within a window) and its gradient lands on the one
row the sampler overwrites, so guidance cannot move the plan. Noising every row makes the model use
the rows the planner controls; at planning time s0 is clean anyway.
The target is the window's label, standardized with the label normalizer (train mean / std). Give
``prior`` (the diffusion checkpoint the planner uses) so that ``K``, the beta schedule, the horizon and
the normalizer -- hence the noise levels in physical units -- are the ones the sampler produces.

Held-out error. Whole episodes (``val_fraction``) are held out; the checkpoint records MAE, RMSE and
R^2 (in label units) on them for the clean windows (``k = 0``), averaged over all noise levels, and
per ``k`` (with fixed noise draws).

Files. ``out`` is a folder holding ``reward_model.safetensors`` (tensors ``model.*``,
``normalizer.offset``, ``normalizer.scale``, ``label.mean``, ``label.std``) and ``reward_model.json``
(format ``dmpc-reward-model``: the network spec, layout, H, dt, label, normalizers, scheduler, held-out
error, training config, dataset path + sha256, the weights' sha256). Both are written atomically
(weights first); nothing is unpickled when loading.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pydantic
import torch
from pydantic import BaseModel, ConfigDict, Field
from safetensors.torch import save as st_save
from torch import nn

from dmpc.assets import REWARD_MODELS
from dmpc.diffusion.denoiser import SinusoidalEmbedding
from dmpc.diffusion.normalizer import Normalizer
from dmpc.diffusion.schedulers import DDIMScheduler, DDPMScheduler, scheduler_from_config
from dmpc.errors import DmpcError
from dmpc.io.checkpoint import (
    CheckpointPaths,
    atomic_write_bytes,
    checkpoint_paths,
    file_sha256,
    json_sha256,
    read_format_json,
    read_metadata,
    read_weights,
    resolve_device,
    state_tensors,
    strip_prefix,
    utc_now,
)
from dmpc.layout import Layout

FORMAT = "dmpc-reward-model"
FORMAT_VERSION = 1
FILE_STEM = "reward_model"
#: Where the shipped reward models live; a term's ``checkpoint: NAME`` falls back to ``SHIPPED_DIR / NAME``.
SHIPPED_DIR = REWARD_MODELS

LabelName = Literal["base_height", "mech_energy", "foot_clearance"]
LABELS: dict[str, dict[str, Any]] = {
    "base_height": {"sources": ("base_height",), "units": "m",
                    "description": "mean base height above the ground over the window"},
    "mech_energy": {"sources": ("mech_power",), "units": "J",
                    "description": "minus the mechanical energy sum_t mech_power * dt of the window's actions"},
    "foot_clearance": {"sources": ("foot_pos", "foot_contact"), "units": "m",
                       "description": "mean swing-foot height above the stance feet's mean height"},
}


# ----------------------------------------------------------------------------------------------
# config


def _one_line(exc: pydantic.ValidationError, source: str, model: type[BaseModel]) -> DmpcError:
    err = exc.errors()[0]
    loc = ".".join(str(p) for p in err["loc"]) or "(top level)"
    msg = str(err["msg"]).removeprefix("Value error, ")
    if err["type"] == "extra_forbidden":
        msg = f"unknown key; valid: {', '.join(model.model_fields)}"
    more = f" (and {len(exc.errors()) - 1} more)" if len(exc.errors()) > 1 else ""
    return DmpcError(f"{source}: {loc}: {msg}{more}")


class RewardModelConfig(BaseModel):
    """Settings of one reward-model training run; unknown keys are refused. Each field is a flag of
    `dmpc train-reward`. Construction errors are one-line DmpcErrors naming the key."""

    model_config = ConfigDict(extra="forbid")

    dataset: str = Field(description="HDF5 episode file (dmpc.io.dataset.Dataset) with the label's source labels")
    out: str = Field("runs/reward_model", description="output folder (reward_model.json + .safetensors)")
    label: str = Field("base_height", description="what to predict: " + ", ".join(LABELS))
    prior: str | None = Field(None, description="diffusion checkpoint whose K, beta schedule, horizon and "
                                                "normalizer the model adopts (so the noise levels match)")
    horizon: int | None = Field(None, ge=1, description="H: windows are H + 1 steps; None: the prior's, else 11")
    diffusion_steps: int | None = Field(None, ge=1, description="K; None: the prior's, else 10")
    beta_schedule: Literal["cosine", "linear"] | None = Field(None, description="None: the prior's, else cosine")
    condition_first_state: bool = Field(False, description="keep the first step's state columns clean in "
                                                           "training (off: noised like the rest, see the docs)")
    channels: int = Field(48, ge=4, description="width of the temporal convolutions")
    depth: int = Field(2, ge=1, description="residual temporal-conv blocks")
    kernel_size: int = Field(5, ge=1, description="temporal kernel size (odd)")
    emb_dim: int = Field(32, ge=2, description="sinusoidal step-embedding width (even)")
    steps: int = Field(3000, ge=1, description="optimizer steps")
    batch_size: int = Field(256, ge=1, description="windows per step (drawn with replacement)")
    lr: float = Field(1e-3, gt=0, description="peak AdamW learning rate (cosine decay to 10 %)")
    weight_decay: float = Field(1e-4, ge=0, description="AdamW weight decay")
    seed: int = Field(0, description="seeds the weights, the split, the batches and the noise")
    device: str = Field("auto", description="'auto' (cuda if available), 'cpu', 'cuda' or 'cuda:N'")
    val_fraction: float = Field(0.15, ge=0, lt=1, description="fraction of episodes held out for the error")
    overwrite: bool = Field(False, description="replace a reward model already in out")
    progress: bool = Field(True, description="show a rich progress bar")

    def __init__(self, **data: Any) -> None:
        try:
            super().__init__(**data)
        except pydantic.ValidationError as exc:
            raise _one_line(exc, "reward model config", RewardModelConfig) from None

    @pydantic.field_validator("label")
    @classmethod
    def _known_label(cls, v: str) -> str:
        if v not in LABELS:
            raise ValueError(f"unknown label '{v}'; valid: {', '.join(sorted(LABELS))}")
        return v

    @pydantic.field_validator("kernel_size")
    @classmethod
    def _odd(cls, v: int) -> int:
        if v % 2 == 0:
            raise ValueError(f"must be odd (length-preserving convolutions), got {v}")
        return v

    @pydantic.field_validator("emb_dim")
    @classmethod
    def _even(cls, v: int) -> int:
        if v % 2:
            raise ValueError(f"must be even, got {v}")
        return v


# ----------------------------------------------------------------------------------------------
# network


class _FiLMBlock(nn.Module):
    """x + conv(mish(gamma * GroupNorm(conv(x)) + beta)): a residual temporal block conditioned on k."""

    def __init__(self, channels: int, kernel_size: int, groups: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv1d(channels, channels, kernel_size, padding=kernel_size // 2)
        self.norm = nn.GroupNorm(groups, channels)
        self.film = nn.Linear(channels, 2 * channels)
        self.conv2 = nn.Conv1d(channels, channels, kernel_size, padding=kernel_size // 2)

    def forward(self, x: torch.Tensor, e: torch.Tensor) -> torch.Tensor:
        gamma, beta = self.film(e).unsqueeze(-1).chunk(2, dim=1)  # (B, C, 1) each
        h = self.norm(self.conv1(x))
        h = nn.functional.mish((1.0 + gamma) * h + beta)
        return x + self.conv2(h)


class RewardNet(nn.Module):
    """(B, L, D) normalized noisy trajectory, (B,) step k -> (B,) standardized label.

    Temporal convolutions over the L steps (D input channels), FiLM-conditioned on an MLP of the
    sinusoidal embedding of k, then the (C, L) feature map is flattened into a small MLP head, so
    the head knows where in the window each feature is.
    """

    def __init__(self, horizon: int, dim: int, channels: int = 48, depth: int = 2, kernel_size: int = 5,
                 emb_dim: int = 32) -> None:
        super().__init__()
        if horizon < 1 or dim < 1:
            raise DmpcError(f"reward net needs a positive length and width, got {horizon} and {dim}")
        self.horizon, self.dim = int(horizon), int(dim)
        groups = math.gcd(channels, 8)
        self.step_embed = nn.Sequential(SinusoidalEmbedding(emb_dim), nn.Linear(emb_dim, channels), nn.Mish(),
                                        nn.Linear(channels, channels))
        self.inp = nn.Conv1d(dim, channels, kernel_size, padding=kernel_size // 2)
        self.blocks = nn.ModuleList(_FiLMBlock(channels, kernel_size, groups) for _ in range(depth))
        self.head = nn.Sequential(nn.Mish(), nn.Flatten(), nn.Linear(channels * horizon, channels), nn.Mish(),
                                  nn.Linear(channels, 1))
        self.build_spec = {"name": "reward_conv", "horizon": self.horizon, "dim": self.dim,
                           "kwargs": {"channels": channels, "depth": depth, "kernel_size": kernel_size,
                                      "emb_dim": emb_dim}}

    def forward(self, x: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        if x.ndim != 3 or x.shape[1:] != (self.horizon, self.dim):
            raise DmpcError(f"reward model expects (B, {self.horizon}, {self.dim}), got {tuple(x.shape)}")
        e = self.step_embed(k)
        h = self.inp(x.transpose(1, 2))
        for block in self.blocks:
            h = block(h, e)
        return self.head(h).squeeze(-1)


class RewardModel(nn.Module):
    """The physical-units view: ``forward(tau (B, L, D) physical, k (B,) long) -> (B,) label units``.

    ``k`` is clamped to ``0..K`` (a planner trained with more steps than the reward model should not
    be paired with it: train the reward model with ``prior=`` that planner's checkpoint).
    """

    label_mean: torch.Tensor
    label_std: torch.Tensor

    def __init__(self, net: RewardNet, normalizer: Normalizer, label_mean: float, label_std: float,
                 num_train_steps: int, cond_idx: list[int] | None) -> None:
        super().__init__()
        if normalizer.dim != net.dim:
            raise DmpcError(f"normalizer has {normalizer.dim} columns but the reward net expects {net.dim}")
        self.net = net
        self.normalizer = normalizer
        self.register_buffer("label_mean", torch.tensor(float(label_mean)))
        self.register_buffer("label_std", torch.tensor(float(label_std)))
        self.num_train_steps = int(num_train_steps)
        self.cond_idx = cond_idx

    @property
    def horizon(self) -> int:
        return self.net.horizon

    @property
    def dim(self) -> int:
        return self.net.dim

    def forward(self, tau: torch.Tensor, k: torch.Tensor | None = None) -> torch.Tensor:
        if k is None:
            k = torch.zeros(tau.shape[0], dtype=torch.long, device=tau.device)
        k = k.to(device=tau.device, dtype=torch.long).clamp(0, self.num_train_steps)
        x = self.normalizer.normalize(tau)
        return self.net(x, k) * self.label_std + self.label_mean


# ----------------------------------------------------------------------------------------------
# labels


def window_labels(ds: Any, label: str, window: int, dt: float, index: np.ndarray | None = None) -> np.ndarray:
    """(N,) float64: the label of every window of ``window`` steps (or of the windows in ``index``).

    ``ds`` is a :class:`dmpc.io.dataset.Dataset`; windows are in ``ds.window_index(window)`` order.
    A label whose source labels the dataset lacks raises DmpcError naming it and the labels it can give.
    """
    if label not in LABELS:
        raise DmpcError(f"unknown label '{label}'; valid: {', '.join(sorted(LABELS))}")
    present = set(ds.label_names())
    missing = [s for s in LABELS[label]["sources"] if s not in present]
    if missing:
        possible = [n for n, v in LABELS.items() if all(s in present for s in v["sources"])]
        raise DmpcError(f"{ds.path}: label '{label}' needs the dataset label '{missing[0]}', which it does not "
                        f"hold; valid labels for this dataset: {', '.join(possible) or '(none)'}")
    idx = ds.window_index(window) if index is None else index
    if label == "base_height":
        return ds.labels("base_height", window, index=idx).astype(np.float64).mean(axis=1)
    if label == "mech_energy":
        power = ds.labels("mech_power", window, offset=1, index=idx).astype(np.float64)
        return -power.sum(axis=1) * float(dt)
    z = ds.labels("foot_pos", window, index=idx).astype(np.float64)[..., 2]  # (N, L, 4)
    contact = ds.labels("foot_contact", window, index=idx).astype(bool)  # (N, L, 4)
    return foot_clearance(z, contact)


def foot_clearance(z: np.ndarray, contact: np.ndarray) -> np.ndarray:
    """(N, L, F) foot heights and contact flags -> (N,) mean swing clearance (see the module docstring)."""
    n_contact = contact.sum(axis=-1)  # (N, L)
    stance_mean = np.where(contact, z, 0.0).sum(axis=-1) / np.maximum(n_contact, 1)
    reference = np.where(n_contact > 0, stance_mean, z.min(axis=-1))  # (N, L)
    clearance = np.clip(z - reference[..., None], 0.0, None)
    swing = ~contact
    total = np.where(swing, clearance, 0.0).sum(axis=(1, 2))
    count = swing.sum(axis=(1, 2))
    return np.where(count > 0, total / np.maximum(count, 1), 0.0)


# ----------------------------------------------------------------------------------------------
# loading


def resolve_reward_model_path(ref: str | Path) -> Path:
    """Where ``ref`` is: as written (absolute, or relative to the working directory), else a shipped model
    ``SHIPPED_DIR / ref`` (so ``checkpoint: base_height`` finds ``dmpc/assets/reward_models/base_height``)."""
    p = Path(ref).expanduser()
    candidates = [p] if p.is_absolute() else [Path.cwd() / p, SHIPPED_DIR / p]
    for c in candidates:
        files = checkpoint_paths(c)
        if files.meta.is_file() or files.weights.is_file():
            return c
    shipped = sorted(d.name for d in SHIPPED_DIR.iterdir() if d.is_dir()) if SHIPPED_DIR.is_dir() else []
    raise DmpcError(f"reward model not found: {ref} (looked in {', '.join(str(c) for c in candidates)}; "
                    f"shipped: {', '.join(shipped) or '(none)'})")


@dataclass
class LoadedRewardModel:
    """A loaded reward model (eval mode, parameters frozen) and what its checkpoint records."""

    model: RewardModel
    layout: Layout
    horizon: int  # H; the model reads H + 1 steps
    dt: float
    label: str
    scheduler_config: dict[str, Any]
    metrics: dict[str, Any]
    meta: dict[str, Any]
    paths: CheckpointPaths

    def scheduler(self) -> DDPMScheduler | DDIMScheduler:
        return scheduler_from_config(self.scheduler_config)


def read_reward_metadata(path: str | Path) -> dict[str, Any]:
    """The reward model's JSON, checked to be a dmpc reward model of a readable version."""
    return read_format_json(path, FORMAT, FORMAT_VERSION, "reward model")


def load_reward_model(path: str | Path, device: str | torch.device = "cpu") -> LoadedRewardModel:
    """Load a reward model written by :func:`train_reward_model` (``path``: its folder, stem or either file,
    or the name of a shipped one; see :func:`resolve_reward_model_path`)."""
    dev = resolve_device(device)
    path = resolve_reward_model_path(path)
    paths = checkpoint_paths(path)
    doc = read_reward_metadata(path)
    where = paths.meta
    try:
        spec = doc["model"]
        layout = Layout.from_dict(doc["layout"])
        horizon = int(doc["horizon"])
        dt = float(doc["dt"])
        sched_cfg = dict(doc["scheduler"])
        norm_cfg = dict(doc["normalizer"])
        label = str(doc["label"]["name"])
        cond = doc.get("condition_first_state", False)
        length, dim, kwargs = int(spec["horizon"]), int(spec["dim"]), dict(spec["kwargs"])
        sha = doc["weights_sha256"]
    except (KeyError, TypeError, ValueError) as exc:
        raise DmpcError(f"{where}: malformed reward-model metadata ({type(exc).__name__}: {exc})") from None
    if length != horizon + 1 or dim != layout.dim:
        raise DmpcError(f"{where}: the network ({length} x {dim}) does not fit horizon {horizon} + 1 "
                        f"and layout width {layout.dim}")
    scheduler = scheduler_from_config(sched_cfg)
    tensors = read_weights(paths, sha, FORMAT, "reward model")
    try:
        net = RewardNet(length, dim, **kwargs)
        net.load_state_dict(strip_prefix(tensors, "model"), strict=True)
        norm = Normalizer.from_tensors(strip_prefix(tensors, "normalizer"), norm_cfg)
        mean, std = float(tensors["label.mean"]), float(tensors["label.std"])
    except (RuntimeError, KeyError, TypeError) as exc:
        first = " ".join(str(exc).strip().splitlines()[:2])
        raise DmpcError(f"{paths.weights}: weights do not fit the recorded reward net: {first}") from None
    cond_idx = layout.indices("state") if cond else None
    model = RewardModel(net, norm, mean, std, scheduler.num_train_steps, cond_idx).to(dev).eval()
    model.requires_grad_(False)
    return LoadedRewardModel(model=model, layout=layout, horizon=horizon, dt=dt, label=label,
                             scheduler_config=sched_cfg, metrics=dict(doc.get("metrics", {})), meta=doc, paths=paths)


# ----------------------------------------------------------------------------------------------
# training


def regression_metrics(pred: torch.Tensor, target: torch.Tensor) -> dict[str, float]:
    """MAE, RMSE and R^2 = 1 - SSE / SST of ``pred`` against ``target`` (both (N,))."""
    p, t = pred.double(), target.double()
    err = p - t
    sst = float(((t - t.mean()) ** 2).sum())
    sse = float((err**2).sum())
    return {"mae": float(err.abs().mean()), "rmse": math.sqrt(sse / max(t.numel(), 1)),
            "r2": 1.0 - sse / sst if sst > 0 else float("nan"), "n": int(t.numel())}


@dataclass
class RewardTrainResult:
    """What :func:`fit_reward_model` returns: the model and its held-out metrics."""

    model: RewardModel
    metrics: dict[str, Any]
    history: list[dict[str, float]] = field(default_factory=list)


def _noised(model: RewardModel, scheduler: DDPMScheduler | DDIMScheduler, tau: torch.Tensor, k: torch.Tensor,
            generator: torch.Generator | None) -> torch.Tensor:
    """(B, L, D) physical windows -> their normalized x_k (first state clean when the model says so)."""
    x0 = model.normalizer.normalize(tau)
    noise = torch.randn(x0.shape, generator=generator, device=x0.device, dtype=x0.dtype)
    x = scheduler.add_noise(x0, noise, k)
    if model.cond_idx:
        x = x.clone()
        x[:, 0, model.cond_idx] = x0[:, 0, model.cond_idx]
    return x


@torch.no_grad()
def evaluate(model: RewardModel, scheduler: DDPMScheduler | DDIMScheduler, windows: torch.Tensor,
             labels: torch.Tensor, seed: int = 0, batch_size: int = 1024) -> dict[str, Any]:
    """Held-out metrics in label units: ``clean`` (k = 0), ``noisy`` (all k pooled) and ``per_k``."""
    was = model.training
    model.eval()
    K = scheduler.num_train_steps
    gen = torch.Generator(device=windows.device).manual_seed(int(seed) + 15485863)
    per_k: list[dict[str, float]] = []
    preds_all, targets_all = [], []
    for k in range(K + 1):
        preds = []
        for s in range(0, windows.shape[0], batch_size):
            w = windows[s:s + batch_size]
            kv = torch.full((w.shape[0],), k, dtype=torch.long, device=w.device)
            x = _noised(model, scheduler, w, kv, gen)
            preds.append(model.net(x, kv) * model.label_std + model.label_mean)
        p = torch.cat(preds)
        per_k.append({"k": k, **regression_metrics(p, labels)})
        preds_all.append(p)
        targets_all.append(labels)
    model.train(was)
    return {"clean": {key: v for key, v in per_k[0].items() if key != "k"},
            "noisy": regression_metrics(torch.cat(preds_all), torch.cat(targets_all)), "per_k": per_k}


def fit_reward_model(
    windows: torch.Tensor | Any,
    labels: torch.Tensor,
    layout: Layout,
    scheduler: DDPMScheduler | DDIMScheduler,
    *,
    episode_ids: torch.Tensor | None = None,
    normalizer: Normalizer | None = None,
    steps: int = 3000,
    batch_size: int = 256,
    lr: float = 1e-3,
    weight_decay: float = 1e-4,
    val_fraction: float = 0.15,
    val_max_windows: int = 4096,
    seed: int = 0,
    device: str | torch.device = "cpu",
    condition_first_state: bool = False,
    net_kwargs: dict[str, Any] | None = None,
    progress: bool = False,
) -> RewardTrainResult:
    """Fit a reward model on windows (N, L, D) physical (or a :class:`dmpc.apps.train.WindowData`) and labels (N,).

    Whole episodes are held out when ``episode_ids`` (N,) is given (or the WindowData has them; else
    single windows). The normalizer is fitted on the steps of the training windows unless one is given
    (the prior's). Returns the model (eval mode, frozen) and its metrics (:func:`evaluate`) on at most
    ``val_max_windows`` held-out windows, evenly spread (on the training windows when ``val_fraction``
    is 0).
    """
    from dmpc.apps.train import WindowData, split_windows

    data = windows if isinstance(windows, WindowData) else None
    if data is None:
        if not isinstance(windows, torch.Tensor) or windows.ndim != 3 or windows.shape[-1] != layout.dim:
            shape = tuple(windows.shape) if isinstance(windows, torch.Tensor) else type(windows).__name__
            raise DmpcError(f"reward-model windows must be (N, L, {layout.dim}), got {shape}")
        data = WindowData.from_windows(windows, episode_ids)
    n, length, dim = data.num_windows, data.length, data.rows.shape[1]
    if dim != layout.dim:
        raise DmpcError(f"reward-model windows have width {dim} but the layout has {layout.dim}")
    if n == 0:
        raise DmpcError("no reward-model training windows")
    if labels.shape != (n,):
        raise DmpcError(f"labels must be shaped ({n},), got {tuple(labels.shape)}")
    if not (bool(torch.isfinite(data.rows).all()) and bool(torch.isfinite(labels).all())):
        raise DmpcError("reward-model windows or labels contain NaN or inf")
    dev = resolve_device(device)
    train_idx, val_idx = split_windows(n, data.episode_ids, val_fraction, seed)
    if train_idx.numel() == 0:
        raise DmpcError("val_fraction leaves no training windows")
    labels = labels.to(dtype=torch.float32)
    y_train = labels[train_idx]
    mean = float(y_train.mean())
    std = float(y_train.std(unbiased=False))
    std = std if std > 1e-12 else 1.0
    norm = normalizer if normalizer is not None else Normalizer.fit(data.covered_rows(data.starts[train_idx]))
    if norm.dim != dim:
        raise DmpcError(f"the normalizer has {norm.dim} columns but the windows have {dim}")
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        net = RewardNet(length, dim, **(net_kwargs or {}))
    cond_idx = layout.indices("state") if condition_first_state else None
    model = RewardModel(net, Normalizer(norm.offset.detach().cpu().float(), norm.scale.detach().cpu().float(),
                                        norm.mode), mean, std, scheduler.num_train_steps, cond_idx).to(dev)
    rows = data.rows.to(dev)
    offsets = torch.arange(length, device=dev)
    train_starts = data.starts[train_idx].to(dev)
    y_dev = labels.to(dev)
    train_y = y_dev[train_idx.to(dev)]
    opt = torch.optim.AdamW(model.net.parameters(), lr=lr, weight_decay=weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=steps, eta_min=0.1 * lr)
    gen = torch.Generator(device=dev).manual_seed(seed)
    K = scheduler.num_train_steps
    history: list[dict[str, float]] = []
    model.train()
    acc, acc_n = 0.0, 0
    with _Bar(steps, progress) as bar:
        for step in range(steps):
            pick = torch.randint(0, train_starts.numel(), (batch_size,), device=dev, generator=gen)
            batch = rows[train_starts[pick][:, None] + offsets[None, :]]  # (B, L, D)
            k = torch.randint(0, K + 1, (batch_size,), device=dev, generator=gen)
            x = _noised(model, scheduler, batch, k, gen)
            target = (train_y[pick] - mean) / std
            loss = (model.net(x, k) - target).pow(2).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.net.parameters(), 1.0)
            opt.step()
            sched.step()
            value = float(loss.detach())
            if not math.isfinite(value):
                raise DmpcError(f"reward-model training diverged at step {step}: loss is {value}; lower lr")
            acc += value
            acc_n += 1
            if (step + 1) % 100 == 0 or step + 1 == steps:
                history.append({"step": step + 1, "loss": acc / acc_n})
                bar.update(step + 1, acc / acc_n)
                acc, acc_n = 0.0, 0
    model.eval()
    model.requires_grad_(False)

    def spread(idx: torch.Tensor) -> torch.Tensor:
        if idx.numel() <= val_max_windows:
            return idx
        return idx[torch.linspace(0, idx.numel() - 1, val_max_windows).round().long().unique()]

    eval_idx = spread(val_idx if val_idx.numel() else train_idx)
    metrics = evaluate(model, scheduler, data.gather(data.starts[eval_idx]).to(dev), labels[eval_idx].to(dev), seed)
    metrics["split"] = "held-out episodes" if val_idx.numel() else "training windows (val_fraction = 0)"
    tr = spread(train_idx)
    metrics["train_clean"] = evaluate(model, scheduler, data.gather(data.starts[tr]).to(dev), labels[tr].to(dev),
                                      seed)["clean"]
    metrics["n_train"], metrics["n_val"] = int(train_idx.numel()), int(val_idx.numel())
    metrics["n_eval"] = int(eval_idx.numel())
    metrics["label_mean"], metrics["label_std"] = mean, std
    return RewardTrainResult(model=model, metrics=metrics, history=history)


class _Bar:
    """A rich progress bar with the running loss (a no-op when disabled)."""

    def __init__(self, total: int, enabled: bool) -> None:
        self.enabled = enabled
        if enabled:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

            self.progress = Progress(TextColumn("[bold]reward model"), BarColumn(), MofNCompleteColumn(),
                                     TextColumn("loss {task.fields[loss]}"), TimeElapsedColumn())
            self.task = self.progress.add_task("rm", total=total, loss="-")

    def __enter__(self) -> _Bar:
        if self.enabled:
            self.progress.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        if self.enabled:
            self.progress.__exit__(*exc)

    def update(self, step: int, loss: float) -> None:
        if self.enabled:
            self.progress.update(self.task, completed=step, loss=f"{loss:.4f}")


def save_reward_model(path: str | Path, model: RewardModel, layout: Layout,
                      scheduler: DDPMScheduler | DDIMScheduler, *, horizon: int, dt: float, label: str,
                      metrics: dict[str, Any], extra: dict[str, Any] | None = None) -> CheckpointPaths:
    """Write ``model`` as ``<path>/reward_model.{safetensors,json}`` (``path`` a folder) or ``<stem>.*``."""
    p = Path(path)
    paths = checkpoint_paths(p / FILE_STEM if (p.is_dir() or not p.suffix) else p)
    if model.horizon != horizon + 1 or model.dim != layout.dim:
        raise DmpcError(f"save_reward_model: the net reads {model.horizon} x {model.dim}, the layout and horizon "
                        f"say {horizon + 1} x {layout.dim}")
    tensors = state_tensors(model.net, "model")
    tensors.update({f"normalizer.{k}": v for k, v in model.normalizer.to_tensors().items()})
    tensors["label.mean"] = model.label_mean.detach().cpu().reshape(()).clone()
    tensors["label.std"] = model.label_std.detach().cpu().reshape(()).clone()
    blob = st_save(tensors, metadata={"format": FORMAT, "format_version": str(FORMAT_VERSION)})
    norm = model.normalizer
    doc = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "saved_utc": utc_now(),
        "weights_file": paths.weights.name,
        "weights_sha256": hashlib.sha256(blob).hexdigest(),
        "model": model.net.build_spec,
        "num_parameters": sum(q.numel() for q in model.net.parameters()),
        "layout": layout.to_dict(),
        "horizon": int(horizon),
        "trajectory_length": int(horizon) + 1,
        "dt": float(dt),
        "label": {"name": label, "units": LABELS[label]["units"], "description": LABELS[label]["description"],
                  "higher_is_better": True, "mean": float(model.label_mean), "std": float(model.label_std)},
        "normalizer": {**norm.to_config(), "offset": norm.offset.detach().cpu().tolist(),
                       "scale": norm.scale.detach().cpu().tolist()},
        "scheduler": scheduler.to_config(),
        "condition_first_state": model.cond_idx is not None,
        "metrics": metrics,
        **(extra or {}),
    }
    try:
        text = json.dumps(doc, indent=1, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise DmpcError(f"save_reward_model: metadata is not JSON-serializable: {exc}") from None
    atomic_write_bytes(paths.weights, blob)
    atomic_write_bytes(paths.meta, (text + "\n").encode())
    return paths


def _prior_settings(cfg: RewardModelConfig) -> tuple[dict[str, Any] | None, Normalizer | None]:
    if cfg.prior is None:
        return None, None
    try:
        doc = read_metadata(cfg.prior)
    except DmpcError as exc:
        raise DmpcError(f"prior: {exc}") from None
    try:
        norm = doc["normalizer"]
        normalizer = Normalizer(torch.tensor(norm["offset"], dtype=torch.float32),
                                torch.tensor(norm["scale"], dtype=torch.float32), norm.get("mode", "meanstd"))
        _ = int(doc["horizon"]), dict(doc["scheduler"]), Layout.from_dict(doc["layout"])
    except (KeyError, TypeError, ValueError) as exc:
        raise DmpcError(f"prior: {cfg.prior}: malformed checkpoint metadata ({exc})") from None
    return doc, normalizer


def train_reward_model(cfg: RewardModelConfig) -> Path:
    """Train the reward model ``cfg`` describes on ``cfg.dataset``; returns the output folder.

    Prints the held-out MAE / RMSE / R^2 when ``cfg.progress``.
    """
    from dmpc.apps.train import WindowData, _dataset_dt
    from dmpc.io.checkpoint import layout_differences
    from dmpc.io.dataset import Dataset

    if not isinstance(cfg, RewardModelConfig):
        raise DmpcError("train_reward_model: cfg must be a RewardModelConfig")
    t0 = time.perf_counter()
    if not Path(cfg.dataset).is_file():
        raise DmpcError(f"dataset: file not found: {cfg.dataset}")
    out = Path(cfg.out)
    if out.exists() and not out.is_dir():
        raise DmpcError(f"out: {out} exists and is not a folder")
    if (out / f"{FILE_STEM}.json").exists() and not cfg.overwrite:
        raise DmpcError(f"out: {out} already holds a reward model; pass overwrite=True to replace it")
    prior_doc, prior_norm = _prior_settings(cfg)
    ds = Dataset(cfg.dataset)
    if prior_doc is not None:
        diffs = layout_differences(Layout.from_dict(prior_doc["layout"]), ds.layout, ("prior", "dataset"))
        if diffs:
            raise DmpcError(f"prior: {cfg.prior}: layout does not match the dataset's: {'; '.join(diffs)}")
    horizon = cfg.horizon if cfg.horizon is not None else int(prior_doc["horizon"]) if prior_doc else 11
    if prior_doc is not None:
        if horizon != int(prior_doc["horizon"]):
            raise DmpcError(f"horizon: {horizon} differs from the prior's H = {prior_doc['horizon']}")
        sched_cfg = dict(prior_doc["scheduler"])
        for key, mine in (("diffusion_steps", cfg.diffusion_steps), ("beta_schedule", cfg.beta_schedule)):
            theirs = sched_cfg.get("num_steps", sched_cfg.get("num_train_steps")) if key == "diffusion_steps" \
                else sched_cfg.get("beta_schedule")
            if mine is not None and mine != theirs:
                raise DmpcError(f"{key}: {mine!r} differs from the prior's {theirs!r} (the noise levels would "
                                f"not match the sampler's)")
        train_sched = scheduler_from_config(sched_cfg)
        scheduler: DDPMScheduler | DDIMScheduler = DDPMScheduler(
            train_sched.num_train_steps, train_sched.beta_schedule, beta_start=train_sched.beta_start,
            beta_end=train_sched.beta_end)
    else:
        scheduler = DDPMScheduler(cfg.diffusion_steps or 10, cfg.beta_schedule or "cosine")
    window = horizon + 1
    dt = _dataset_dt(ds)
    if dt is None:
        raise DmpcError(f"dataset {cfg.dataset}: records no control period (env_config.control_dt)")
    index = ds.window_index(window)
    if len(index) == 0:
        raise DmpcError(f"dataset {cfg.dataset}: no episode has {window} steps (horizon + 1)")
    labels = torch.from_numpy(window_labels(ds, cfg.label, window, dt, index))
    lengths = torch.as_tensor(ds.lengths, dtype=torch.long)
    offsets = torch.cat([torch.zeros(1, dtype=torch.long), torch.cumsum(lengths, 0)])
    idx = torch.as_tensor(index, dtype=torch.long)
    data = WindowData(torch.from_numpy(ds.rows()).to(torch.float32), offsets[idx[:, 0]] + idx[:, 1], window,
                      idx[:, 0].clone())
    result = fit_reward_model(
        data, labels, ds.layout, scheduler, normalizer=prior_norm, steps=cfg.steps,
        batch_size=cfg.batch_size, lr=cfg.lr, weight_decay=cfg.weight_decay, val_fraction=cfg.val_fraction,
        seed=cfg.seed, device=cfg.device, condition_first_state=cfg.condition_first_state,
        net_kwargs={"channels": cfg.channels, "depth": cfg.depth, "kernel_size": cfg.kernel_size,
                    "emb_dim": cfg.emb_dim},
        progress=cfg.progress)
    metrics = result.metrics
    metrics["wall_s"] = round(time.perf_counter() - t0, 2)
    config = cfg.model_dump(mode="json")
    extra = {
        "training": {"config": config, "config_sha256": json_sha256(config), "steps": cfg.steps,
                     "history": result.history,
                     "dataset": {"path": str(Path(cfg.dataset).resolve()), "sha256": file_sha256(cfg.dataset),
                                 "episodes": len(ds), "windows": int(len(index))},
                     "prior": None if cfg.prior is None else str(Path(cfg.prior).resolve()),
                     "normalizer_from": "prior" if prior_norm is not None else "dataset"},
    }
    out.mkdir(parents=True, exist_ok=True)
    save_reward_model(out, result.model, ds.layout, scheduler, horizon=horizon, dt=dt, label=cfg.label,
                      metrics=metrics, extra=extra)
    if cfg.progress:
        from rich.console import Console

        Console().print(format_metrics(cfg.label, metrics) + f" -> {out}")
    return out


def format_metrics(label: str, metrics: dict[str, Any]) -> str:
    """One line: held-out MAE / RMSE / R^2, clean and pooled over noise levels."""
    units = LABELS.get(label, {}).get("units", "")
    c, z = metrics["clean"], metrics["noisy"]
    return (f"{label}: {metrics.get('split', 'held-out')} ({c.get('n')} of {metrics.get('n_val')} windows): "
            f"clean MAE {c['mae']:.4g} {units}, "
            f"RMSE {c['rmse']:.4g} {units}, R^2 {c['r2']:.3f}; all noise levels MAE {z['mae']:.4g}, "
            f"R^2 {z['r2']:.3f} (label std {metrics.get('label_std', float('nan')):.4g} {units})")


__all__ = [
    "FORMAT",
    "LABELS",
    "SHIPPED_DIR",
    "LoadedRewardModel",
    "RewardModel",
    "RewardModelConfig",
    "RewardNet",
    "evaluate",
    "fit_reward_model",
    "foot_clearance",
    "format_metrics",
    "load_reward_model",
    "read_reward_metadata",
    "regression_metrics",
    "resolve_reward_model_path",
    "save_reward_model",
    "train_reward_model",
    "window_labels",
]
