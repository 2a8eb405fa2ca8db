"""Neural reward models: f_phi(tau_k, k) -> (B,), the reward of the CLEAN trajectory read from a noisy one.

The paper plans towards quantities that the planner's state does not contain (the base height) or
that are expensive to model analytically (mechanical energy) with a learned, trajectory-level reward
model that sees the *noisy* trajectory of the current denoising step, so that its gradient can guide
every step of the sampler. This module trains and loads such models::

    cfg = RewardModelConfig(dataset="data/go2.h5", out="runs/rm/base_height", label="base_height")
    path = train_reward_model(cfg)                      # -> the output folder (a loadable reward model)
    rm = load_reward_model(path)                        # dmpc.io.reward_model: LoadedRewardModel
    value = rm.model(tau, k)                            # (B, L, D) physical, (B,) long -> (B,) label units

and :class:`dmpc.rewards.neural.NeuralReward` (term ``neural_reward``) plugs one into a task.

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

Labels are the dataset robot's (its registry entry's ``reward_labels``; the Go2's are in
:mod:`dmpc.robots.go2.labels`): one scalar per window of L = H + 1 steps, higher is better.

Files (:mod:`dmpc.io.reward_model`). ``out`` is a folder holding ``reward_model.safetensors`` (tensors ``model.*``,
``normalizer.offset``, ``normalizer.scale``, ``label.mean``, ``label.std``) and ``reward_model.json``
(format ``dmpc-reward-model``: the network spec, layout, H, dt, label, normalizers, scheduler, held-out
error, training config, dataset path + sha256, the weights' sha256). Both are written atomically
(weights first); nothing is unpickled when loading.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np
import pydantic
import torch
from pydantic import Field

from dmpc import robots
from dmpc.apps import distributed
from dmpc.apps.progress import ProgressView
from dmpc.diffusion.normalizer import Normalizer
from dmpc.diffusion.schedulers import DDPMScheduler, Scheduler, scheduler_from_config
from dmpc.errors import DmpcError, unknown
from dmpc.io.checkpoint import layout_differences, load_checkpoint
from dmpc.io.dataset import Dataset, dataset_dt
from dmpc.io.files import ensure_dir, file_sha256, json_sha256
from dmpc.io.reward_model import FILE_STEM, save_reward_model
from dmpc.io.windows import WindowSet, split_windows
from dmpc.layout import Layout
from dmpc.models.reward_net import RewardModel, RewardNet
from dmpc.settings import Settings

# ----------------------------------------------------------------------------------------------
# config


class RewardModelConfig(Settings):
    """Settings of one reward-model training run; unknown keys are refused. Each field is a flag of
    `dmpc train-reward`. Construction errors are one-line DmpcErrors naming the key."""

    source: ClassVar[str] = "reward model config"

    dataset: str = Field(description="HDF5 episode file (dmpc.io.dataset.Dataset) with the label's source labels")
    out: str = Field("runs/reward_model", description="output folder (reward_model.json + .safetensors)")
    label: str = Field("base_height", description="what to predict: a reward label of the dataset's robot (the "
                                                   "Go2's: base_height, mech_energy, foot_clearance)")
    robot: str | None = Field(None, description="whose labels; None: the robot the dataset was collected with")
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
# labels


def dataset_robot(path: str | Path) -> str:
    """The robot a dataset was collected with (its ``collect.robot`` metadata), or ``go2`` when unreadable."""
    try:
        meta = Dataset(path).meta
    except (DmpcError, OSError):
        return "go2"
    robot = (meta.get("collect") or {}).get("robot") if isinstance(meta, dict) else None
    return str(robot) if robot else "go2"


def robot_labels(robot: str) -> dict[str, robots.RewardLabel]:
    """The reward labels robot ``robot`` defines (its registry entry's ``reward_labels``)."""
    return robots.piece(robot, "reward_labels", "dmpc train-reward")()


def window_labels(ds: Any, labels: dict[str, robots.RewardLabel], label: str, window: int, dt: float,
                  index: np.ndarray | None = None) -> np.ndarray:
    """(N,) float64: label ``label`` of every window of ``window`` steps (or of the windows in ``index``).

    ``ds`` is a :class:`dmpc.io.dataset.Dataset`; windows are in ``ds.window_index(window)`` order. A
    label whose source labels the dataset lacks raises DmpcError naming it and the labels it can give.
    """
    if label not in labels:
        raise unknown("label", label, labels)
    present = set(ds.label_names())
    missing = [s for s in labels[label].sources if s not in present]
    if missing:
        possible = [n for n, v in labels.items() if all(s in present for s in v.sources)]
        raise DmpcError(f"{ds.path}: label '{label}' needs the dataset label '{missing[0]}', which it does not "
                        f"hold; valid labels for this dataset: {', '.join(possible) or '(none)'}")
    idx = ds.window_index(window) if index is None else index
    return np.asarray(robots.resolve(labels[label].compute, f"label {label}")(ds, window, dt, idx), dtype=np.float64)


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


def _noised(model: RewardModel, scheduler: Scheduler, tau: torch.Tensor, k: torch.Tensor,
            generator: torch.Generator | None, noise: torch.Tensor | None = None) -> torch.Tensor:
    """(B, L, D) physical windows -> their normalized x_k (first state clean when the model says so).

    ``noise`` (B, L, D): use it instead of a draw from ``generator`` (a data-parallel rank's rows of the
    minibatch's draw)."""
    x0 = model.normalizer.normalize(tau)
    if noise is None:
        noise = torch.randn(x0.shape, generator=generator, device=x0.device, dtype=x0.dtype)
    x = scheduler.add_noise(x0, noise, k)
    if model.cond_idx:
        x = x.clone()
        x[:, 0, model.cond_idx] = x0[:, 0, model.cond_idx]
    return x


@torch.no_grad()
def evaluate(model: RewardModel, scheduler: Scheduler, windows: torch.Tensor,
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
    scheduler: Scheduler,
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
    """Fit a reward model on windows (N, L, W) physical (or a :class:`~dmpc.io.windows.WindowSet`) and labels (N,).

    Whole episodes are held out when ``episode_ids`` (N,) is given (or the WindowSet has them; else
    single windows). The normalizer is fitted on the steps of the training windows unless one is given
    (the prior's). Returns the model (eval mode, frozen) and its metrics (:func:`evaluate`) on at most
    ``val_max_windows`` held-out windows, evenly spread (on the training windows when ``val_fraction``
    is 0).

    Under torchrun the fit is data-parallel (:mod:`dmpc.apps.distributed`): every rank draws the whole
    minibatch (windows, k, noise) and computes its shard; the gradients are averaged; ``batch_size`` is
    the global minibatch. The result equals the one-process fit up to float summation order.
    """
    data = windows if isinstance(windows, WindowSet) else None
    if data is None:
        if not isinstance(windows, torch.Tensor) or windows.ndim != 3 or windows.shape[-1] != layout.dim:
            shape = tuple(windows.shape) if isinstance(windows, torch.Tensor) else type(windows).__name__
            raise DmpcError(f"reward-model windows must be (N, L, {layout.dim}), got {shape}")
        data = WindowSet.from_windows(windows, episode_ids)
    n, dim = data.num_windows, data.rows.shape[1]
    if dim != layout.dim:
        raise DmpcError(f"reward-model windows have width {dim} but the layout has {layout.dim}")
    if n == 0:
        raise DmpcError("no reward-model training windows")
    if labels.shape != (n,):
        raise DmpcError(f"labels must be shaped ({n},), got {tuple(labels.shape)}")
    if not (bool(torch.isfinite(data.rows).all()) and bool(torch.isfinite(labels).all())):
        raise DmpcError("reward-model windows or labels contain NaN or inf")
    dist = distributed.context(device)  # torchrun's world (one process outside it)
    train_idx, val_idx = split_windows(n, data.episode_ids, val_fraction, seed)
    if train_idx.numel() == 0:
        raise DmpcError("val_fraction leaves no training windows")
    dist.check_batch(batch_size, int(train_idx.numel()), "training windows")
    with dist.connect("dmpc train-reward"):
        return _fit(dist, data, labels, layout, scheduler, train_idx, val_idx, normalizer=normalizer, steps=steps,
                    batch_size=batch_size, lr=lr, weight_decay=weight_decay, val_max_windows=val_max_windows,
                    seed=seed, condition_first_state=condition_first_state, net_kwargs=net_kwargs,
                    progress=progress)


def _fit(dist: distributed.Dist, data: WindowSet, labels: torch.Tensor, layout: Layout, scheduler: Scheduler,
         train_idx: torch.Tensor, val_idx: torch.Tensor, *, normalizer: Normalizer | None, steps: int,
         batch_size: int, lr: float, weight_decay: float, val_max_windows: int, seed: int,
         condition_first_state: bool, net_kwargs: dict[str, Any] | None, progress: bool) -> RewardTrainResult:
    """The loop of :func:`fit_reward_model` on its checked inputs (every rank of a data-parallel fit)."""
    dev, length, dim = dist.device, data.length, data.rows.shape[1]
    labels = labels.to(dtype=torch.float32)
    y_train = labels[train_idx]
    mean = float(y_train.mean())
    std = float(y_train.std(unbiased=False))
    std = std if std > 1e-12 else 1.0
    norm = normalizer if normalizer is not None else Normalizer.fit(data.covered_rows(train_idx))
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
    shard = dist.shard(batch_size)  # this rank's rows of every minibatch (all of them in one process)
    noise_dtype = torch.promote_types(rows.dtype, model.normalizer.offset.dtype)
    with ProgressView(progress and dist.is_main()) as view:
        bar = view.add("reward model", total=steps)
        for step in range(steps):
            # the whole minibatch's draws on every rank, in the one-process order: windows, k, noise
            pick = torch.randint(0, train_starts.numel(), (batch_size,), device=dev, generator=gen)
            k = torch.randint(0, K + 1, (batch_size,), device=dev, generator=gen)
            noise = torch.randn((batch_size, length, dim), generator=gen, device=dev, dtype=noise_dtype)
            pick, k, noise = pick[shard], k[shard], noise[shard]
            batch = rows[train_starts[pick][:, None] + offsets[None, :]]  # (B / W, L, D)
            x = _noised(model, scheduler, batch, k, None, noise)
            target = (train_y[pick] - mean) / std
            loss = (model.net(x, k) - target).pow(2).mean()
            reduced = dist.optimizer_step(opt, loss, list(model.net.parameters()), 1.0)
            sched.step()
            value = float(reduced[0])  # the loss of the whole minibatch
            if not math.isfinite(value):
                raise DmpcError(f"reward-model training diverged at step {step}: loss is {value}; lower lr")
            acc += value
            acc_n += 1
            if (step + 1) % 100 == 0 or step + 1 == steps:
                history.append({"step": step + 1, "loss": acc / acc_n})
                view.update(bar, completed=step + 1, info=f"loss {acc / acc_n:.4f}")
                acc, acc_n = 0.0, 0
    model.eval()
    model.requires_grad_(False)

    def spread(idx: torch.Tensor) -> torch.Tensor:
        if idx.numel() <= val_max_windows:
            return idx
        return idx[torch.linspace(0, idx.numel() - 1, val_max_windows).round().long().unique()]

    eval_idx = spread(val_idx if val_idx.numel() else train_idx)
    metrics = evaluate(model, scheduler, data.gather(eval_idx).to(dev), labels[eval_idx].to(dev), seed)
    metrics["split"] = "held-out episodes" if val_idx.numel() else "training windows (val_fraction = 0)"
    tr = spread(train_idx)
    metrics["train_clean"] = evaluate(model, scheduler, data.gather(tr).to(dev), labels[tr].to(dev),
                                      seed)["clean"]
    metrics["n_train"], metrics["n_val"] = int(train_idx.numel()), int(val_idx.numel())
    metrics["n_eval"] = int(eval_idx.numel())
    metrics["label_mean"], metrics["label_std"] = mean, std
    return RewardTrainResult(model=model, metrics=metrics, history=history)


def _prior_settings(cfg: RewardModelConfig) -> tuple[dict[str, Any] | None, Normalizer | None]:
    if cfg.prior is None:
        return None, None
    try:
        doc = load_checkpoint(cfg.prior, "cpu").meta  # the weights too: a prior without them is refused here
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

    Prints the held-out MAE / RMSE / R^2 when ``cfg.progress``. Under torchrun the fit is data-parallel
    and rank 0 alone writes the model (after the fit, when the ranks no longer talk to each other).
    """
    if not isinstance(cfg, RewardModelConfig):
        raise DmpcError("train_reward_model: cfg must be a RewardModelConfig")
    t0 = time.perf_counter()
    labels_of = robot_labels(cfg.robot or dataset_robot(cfg.dataset))
    if cfg.label not in labels_of:
        raise unknown("label", cfg.label, labels_of)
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
        scheduler: Scheduler = DDPMScheduler(
            train_sched.num_train_steps, train_sched.beta_schedule, beta_start=train_sched.beta_start,
            beta_end=train_sched.beta_end)
    else:
        scheduler = DDPMScheduler(cfg.diffusion_steps or 10, cfg.beta_schedule or "cosine")
    window = horizon + 1
    dt = dataset_dt(ds)
    if dt is None:
        raise DmpcError(f"dataset {cfg.dataset}: records no control period (env_config.control_dt)")
    index = ds.window_index(window)
    if len(index) == 0:
        raise DmpcError(f"dataset {cfg.dataset}: no episode has {window} steps (horizon + 1)")
    labels = torch.from_numpy(window_labels(ds, labels_of, cfg.label, window, dt, index))
    data = WindowSet.from_dataset(ds, window)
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
    if not distributed.is_main_process():
        return out
    ensure_dir(out)
    info = labels_of[cfg.label]
    save_reward_model(out, result.model, ds.layout, scheduler, horizon=horizon, dt=dt, label=cfg.label,
                      metrics=metrics, extra=extra, units=info.units, description=info.description)
    if cfg.progress:
        from rich.console import Console

        Console().print(format_metrics(cfg.label, metrics, info.units) + f" -> {out}")
    return out


def format_metrics(label: str, metrics: dict[str, Any], units: str = "") -> str:
    """One line: held-out MAE / RMSE / R^2, clean and pooled over noise levels."""
    c, z = metrics["clean"], metrics["noisy"]
    return (f"{label}: {metrics.get('split', 'held-out')} ({c.get('n')} of {metrics.get('n_val')} windows): "
            f"clean MAE {c['mae']:.4g} {units}, "
            f"RMSE {c['rmse']:.4g} {units}, R^2 {c['r2']:.3f}; all noise levels MAE {z['mae']:.4g}, "
            f"R^2 {z['r2']:.3f} (label std {metrics.get('label_std', float('nan')):.4g} {units})")


__all__ = ["RewardModelConfig", "RewardTrainResult", "evaluate", "fit_reward_model", "format_metrics",
           "regression_metrics", "robot_labels", "train_reward_model", "window_labels"]
