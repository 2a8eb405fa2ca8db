"""Pretraining the trajectory prior: x0-prediction denoising on windows of H + 1 steps.

``train(cfg)`` reads the dataset, cuts every episode into windows of ``horizon + 1`` steps (the
current step plus H), holds out whole episodes for validation, fits the normalizer on the training
windows, and minimizes the x0 loss (:func:`dmpc.diffusion.x0_loss`) with AdamW while keeping an EMA
copy of the weights. ``train_on_windows(windows, layout, cfg)`` is the same loop on an in-memory
(N, H + 1, D) tensor.

Output folder ``cfg.out``::

    checkpoint.json + checkpoint.safetensors   the loadable checkpoint (dmpc.io.checkpoint; EMA + raw weights)
    train_state.safetensors                    everything needed to resume (weights, EMA, normalizer,
                                               AdamW moments, RNG state, step, history; JSON in the header)
    train_log.jsonl                            one line per log_every steps: step, loss, lr, val_loss

Both are rewritten every ``save_every`` steps and at the end, each atomically (temporary file +
``os.replace``), so a killed run can always be resumed from its last save: ``resume=True`` restores
the weights, optimizer moments and RNG state and continues to ``steps``. On the same device this
reproduces an uninterrupted run bit for bit. The config must be the same as the saved one except for
the operational fields (``RESUME_FREE_FIELDS``: out, device, logging/saving cadence, resume,
overwrite, progress); otherwise a DmpcError names the fields that differ.

Under ``torchrun --nproc_per_node=W`` the same run is data-parallel (:mod:`dmpc.apps.distributed`):
``batch_size`` stays the global minibatch, every rank draws it (indices, k, noise) from the same
generator and computes B / W of it, the gradients are averaged, rank 0 writes the files. The result
equals the one-process run up to float summation order, and a run saved under one world size
resumes under another.

CLI: ``dmpc train`` maps every :class:`TrainConfig` field to a flag of the same name (``--batch-size``
for ``batch_size``; ``model_kwargs`` as JSON); see ``TrainConfig.model_fields`` for the
descriptions.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Literal

import torch
from pydantic import AliasChoices, ConfigDict, Field, field_validator, model_validator

from dmpc.apps import distributed
from dmpc.apps.distributed import Dist, tensors_digest
from dmpc.apps.progress import ProgressView
from dmpc.apps.signals import StopFlag
from dmpc.diffusion.denoiser import DenoiserWrapper
from dmpc.diffusion.normalizer import Normalizer
from dmpc.diffusion.schedulers import DDPMScheduler
from dmpc.diffusion.training import ema_update, x0_loss
from dmpc.errors import DmpcError
from dmpc.io.checkpoint import CheckpointMeta, save_checkpoint, state_tensors, strip_prefix
from dmpc.io.dataset import Dataset, dataset_dt
from dmpc.io.files import atomic_write_bytes, file_sha256, json_sha256, utc_now
from dmpc.io.run_state import (
    check_same_config,
    load_optimizer,
    optimizer_tensors,
    prepare_run_folder,
    read_state,
    write_state,
)
from dmpc.io.windows import WindowSet, split_windows
from dmpc.layout import Layout
from dmpc.models import build_model, model_arguments, model_names
from dmpc.settings import Settings

STATE_FILE = "train_state.safetensors"
LOG_FILE = "train_log.jsonl"
STATE_FORMAT = "dmpc-train-state"
STATE_VERSION = 1

#: Fields that may change between a run and its resumption (they do not change the numbers).
RESUME_FREE_FIELDS = frozenset({"out", "device", "save_every", "log_every", "val_every", "resume", "overwrite",
                                "progress"})


class TrainConfig(Settings):
    """Settings of one pretraining run; unknown keys are refused. Each field is a `dmpc train` flag."""

    model_config = ConfigDict(extra="forbid", populate_by_name=True, allow_inf_nan=False)
    source: ClassVar[str] = "train config"

    dataset: str | None = Field(None, description="HDF5 episode file (dmpc.io.dataset.Dataset); not used by "
                                                  "train_on_windows")
    out: str = Field("runs/train", description="output folder (checkpoint, resumable state, log)")
    horizon: int = Field(11, ge=1, description="H: planned steps after the current one; windows are H + 1 steps")
    steps: int = Field(20_000, ge=1, description="optimizer steps in total; a resumed run continues to the same "
                                                "total (it sets the learning-rate schedule, so resume refuses another)")
    batch_size: int = Field(256, ge=1, description="windows per step, drawn uniformly with replacement")
    lr: float = Field(5e-4, gt=0, description="peak AdamW learning rate")
    lr_schedule: Literal["cosine", "constant"] = Field("cosine", description="after warmup: cosine decay to "
                                                                            "min_lr_ratio * lr, or constant")
    warmup_steps: int = Field(500, ge=0, description="linear learning-rate warmup steps")
    min_lr_ratio: float = Field(0.1, ge=0, le=1, description="final learning rate / lr for the cosine schedule")
    weight_decay: float = Field(1e-4, ge=0, description="AdamW weight decay")
    grad_clip: float | None = Field(1.0, gt=0, description="clip the gradient norm to this (None: no clipping)")
    ema_decay: float = Field(0.995, ge=0, lt=1, description="EMA decay of the saved weights (warmed up as "
                                                            "min(decay, (1 + t) / (10 + t)))")
    diffusion_steps: int = Field(10, ge=1, validation_alias=AliasChoices("diffusion_steps", "K"),
                                 description="K: diffusion steps of the DDPM forward process")
    beta_schedule: Literal["cosine", "linear"] = Field("cosine", description="variance schedule of the forward "
                                                                             "process")
    normalizer: Literal["meanstd", "minmax"] = Field("meanstd", description="per-column normalization of the "
                                                                            "trajectories")
    condition_first_state: bool = Field(True, description="train with the first step's state columns clean, "
                                                          "as the sampler imposes s0 there")
    model: str = Field("unet", description="denoiser architecture: " + ", ".join(model_names()))
    model_kwargs: dict[str, Any] = Field(default_factory=dict, description="constructor arguments of the model")
    dt: float | None = Field(None, gt=0, description="control period in seconds; None: the dataset's "
                                                     "env_config.control_dt")
    seed: int = Field(0, description="seeds the weights, the split, the batches and the noise")
    device: str = Field("auto", description="'auto' (cuda if available), 'cpu', 'cuda' or 'cuda:N'")
    save_every: int = Field(1000, ge=1, description="write checkpoint + resumable state every this many steps")
    log_every: int = Field(100, ge=1, description="log the mean training loss every this many steps")
    val_every: int = Field(1000, ge=1, description="validation loss (EMA weights) every this many steps")
    val_fraction: float = Field(0.1, ge=0, lt=1, description="fraction of episodes held out for validation")
    val_max_windows: int = Field(4096, ge=1, description="at most this many held-out windows per validation")
    resume: bool = Field(False, description="continue the run saved in out (same config) instead of starting")
    overwrite: bool = Field(False, description="start afresh even if out already holds a run")
    progress: bool = Field(True, description="show a progress bar (loss, val loss) and a closing line")

    @field_validator("model")
    @classmethod
    def _known_model(cls, v: str) -> str:
        if v not in model_names():
            raise ValueError(f"unknown model '{v}'; valid: {', '.join(model_names())}")
        return v

    @model_validator(mode="after")
    def _resume_or_overwrite(self) -> TrainConfig:
        if self.resume and self.overwrite:
            raise ValueError("resume and overwrite exclude each other: resume continues the run in out, "
                             "overwrite starts it afresh")
        return self

    @property
    def window(self) -> int:
        """Trajectory length the model sees: H + 1."""
        return self.horizon + 1

    def fingerprint(self) -> dict[str, Any]:
        """The fields that determine the numbers (everything but ``RESUME_FREE_FIELDS``)."""
        return self.model_dump(mode="json", exclude=set(RESUME_FREE_FIELDS))

    def sha256(self) -> str:
        return json_sha256(self.fingerprint())


def parse_train_config(data: dict[str, Any], source: str = "train config") -> TrainConfig:
    """Validate a plain dict; a failure is a one-line DmpcError naming the key (and ``source``)."""
    try:
        return TrainConfig.parse(data)
    except DmpcError as exc:
        text = str(exc)
        raise DmpcError(source + text[len(TrainConfig.source):] if text.startswith(TrainConfig.source)
                        else text) from None


@dataclass
class TrainResult:
    """What a run leaves behind (``wrapper``: raw weights; ``ema_wrapper``: EMA weights, as saved)."""

    path: Path
    step: int
    wrapper: DenoiserWrapper
    ema_wrapper: DenoiserWrapper
    history: list[dict[str, Any]] = field(default_factory=list)
    val_loss: float | None = None


Callback = Callable[[int, float], None]


# -- data ----------------------------------------------------------------------------------------
@dataclass
class DatasetWindows:
    """A dataset file's windows and what the checkpoint records about it."""

    data: WindowSet
    layout: Layout
    dt: float
    path: str
    sha256: str


def load_dataset_windows(path: str | Path, window: int, dt: float | None = None) -> DatasetWindows:
    """Every window of ``window`` steps in the dataset file (as rows + starts) and each one's episode.

    ``dt``: the control period; None reads ``env_config.control_dt`` (or ``dt``) from the file.
    """
    p = Path(path)
    if p.is_dir():
        raise DmpcError(f"dataset: {path} is a folder; give the dataset file (.h5)")
    if not p.is_file():
        raise DmpcError(f"dataset: file not found: {path}")
    ds = Dataset(p)
    data = WindowSet.from_dataset(ds, window)
    if data.num_windows == 0:
        raise DmpcError(f"dataset {path}: no episode has {window} steps (horizon + 1); nothing to train on")
    dt = dt if dt is not None else dataset_dt(ds)
    if dt is None:
        raise DmpcError(f"dataset {path}: records no control period (env_config.control_dt); pass dt")
    return DatasetWindows(data, ds.layout, float(dt), str(p.resolve()), file_sha256(p))


# -- training loop -------------------------------------------------------------------------------
def learning_rate(cfg: TrainConfig, step: int) -> float:
    """Learning rate of optimizer step ``step`` (0-based): linear warmup, then cosine or constant."""
    if cfg.warmup_steps > 0 and step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    if cfg.lr_schedule == "constant":
        return cfg.lr
    span = max(1, cfg.steps - cfg.warmup_steps)
    progress = min(1.0, (step - cfg.warmup_steps) / span)
    return cfg.lr * (cfg.min_lr_ratio + (1.0 - cfg.min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress)))


@torch.no_grad()
def validation_loss(wrapper: DenoiserWrapper, scheduler: DDPMScheduler, data: torch.Tensor, batch_size: int,
                    seed: int, cond_idx: Sequence[int] | None) -> float:
    """Mean x0 loss on ``data`` with fixed noise and steps (the same draw at every evaluation)."""
    gen = torch.Generator(device=data.device).manual_seed(int(seed) + 104729)
    total, count = 0.0, 0
    was_training = wrapper.model.training
    wrapper.model.eval()
    for start in range(0, data.shape[0], batch_size):
        batch = data[start:start + batch_size]
        total += float(x0_loss(wrapper, scheduler, batch, generator=gen, cond_idx=cond_idx)) * batch.shape[0]
        count += batch.shape[0]
    wrapper.model.train(was_training)
    return total / max(count, 1)


class _Run:
    """One training run's objects; ``save``/``restore`` go to and from ``train_state.safetensors``."""

    def __init__(self, cfg: TrainConfig, layout: Layout, dt: float, dist: Dist, rows: torch.Tensor,
                 train_starts: torch.Tensor, val_windows: torch.Tensor, normalizer: Normalizer,
                 data_info: dict[str, Any]) -> None:
        self.cfg = cfg
        self.layout = layout
        self.dt = dt
        self.dist = dist
        self.device = device = dist.device
        self.rows = rows.to(device)  # (R, D) every step row, physical
        self.train_starts = train_starts.to(device)  # (N_train,)
        self.steps_in_window = torch.arange(cfg.window, device=device)
        self.val_data = val_windows.to(device)  # (N_val, L, D)
        self.data_info = data_info
        self.out = Path(cfg.out)
        self.cond_idx = layout.indices("state") if cfg.condition_first_state else None
        self.scheduler = DDPMScheduler(cfg.diffusion_steps, cfg.beta_schedule)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(cfg.seed)
            model = build_model(cfg.model, cfg.window, layout.dim, **cfg.model_kwargs)
        self.model = model.to(self.device)
        self.ema = copy.deepcopy(self.model).requires_grad_(False).eval()
        self.wrapper = DenoiserWrapper(self.model, normalizer).to(self.device)
        self.ema_wrapper = DenoiserWrapper(self.ema, self.wrapper.normalizer)
        self.opt = torch.optim.AdamW(self.model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.gen = torch.Generator(device=self.device).manual_seed(cfg.seed)
        self.step = 0
        self.history: list[dict[str, Any]] = []
        self.val_loss: float | None = None
        self.created_utc = utc_now()

    # -- persistence -------------------------------------------------------------------------
    def _state_json(self, opt_info: dict[str, Any]) -> dict[str, Any]:
        return {"format": STATE_FORMAT, "format_version": STATE_VERSION, "step": self.step,
                "config": self.cfg.model_dump(mode="json"), "config_sha256": self.cfg.sha256(),
                "data": self.data_info, "optimizer": opt_info, "history": self.history,
                "val_loss": self.val_loss, "created_utc": self.created_utc, "saved_utc": utc_now(),
                "rng_device": self.device.type, "world_size": self.dist.world_size}

    def save(self) -> None:
        """Rank 0 writes the state, the checkpoint and the log; under DDP the ranks first check that they
        hold the same weights and RNG state (so the one saved state is every rank's)."""
        if self.dist.active:
            self.dist.check_same("the weights and the RNG state", tensors_digest(
                [*self.model.state_dict().values(), *self.ema.state_dict().values(), self.gen.get_state()]))
        self.dist.on_main(self._write)

    def _write(self) -> None:
        tensors = {**state_tensors(self.model, "model"), **state_tensors(self.ema, "ema")}
        tensors.update({f"normalizer.{k}": v for k, v in self.wrapper.normalizer.to_tensors().items()})
        opt_tensors, opt_info = optimizer_tensors(self.opt)
        tensors.update(opt_tensors)
        tensors["rng.train"] = self.gen.get_state().to("cpu").contiguous()
        write_state(self.out / STATE_FILE, tensors, self._state_json(opt_info), STATE_FORMAT)
        meta = CheckpointMeta(layout=self.layout, horizon=self.cfg.horizon, dt=self.dt, step=self.step,
                              train_config=self.cfg.model_dump(mode="json"),
                              train_config_sha256=self.cfg.sha256(), dataset_path=self.data_info.get("path"),
                              dataset_sha256=self.data_info.get("sha256"), created_utc=self.created_utc,
                              extra={"val_loss": self.val_loss,
                                     "train_loss": next((h["loss"] for h in reversed(self.history)
                                                         if "loss" in h), None),
                                     "n_train_windows": self.data_info.get("n_train"),
                                     "n_val_windows": self.data_info.get("n_val")})
        save_checkpoint(self.out, self.wrapper, self.scheduler, meta, ema=self.ema)
        lines = "".join(json.dumps(h) + "\n" for h in self.history)
        atomic_write_bytes(self.out / LOG_FILE, lines.encode())

    def restore(self) -> None:
        path = self.out / STATE_FILE
        tensors, doc = read_state(path, STATE_FORMAT, STATE_VERSION, "training state")
        self.dist.check_same(f"the state read from {path} (is out on a shared file system?)",
                             str(doc.get("tensors_sha256")))
        check_same_config(doc, self.cfg.model_dump(mode="json"), self.cfg.sha256(), RESUME_FREE_FIELDS, path.parent,
                          defaults=type(self.cfg).json_defaults())
        for key in ("sha256", "n_train", "n_val"):
            if doc["data"].get(key) != self.data_info.get(key):
                raise DmpcError(f"resume: the training data differ from the saved run's ({key}: "
                                f"{doc['data'].get(key)!r} saved, {self.data_info.get(key)!r} now)")
        try:
            self.model.load_state_dict(strip_prefix(tensors, "model"))
            self.ema.load_state_dict(strip_prefix(tensors, "ema"))
            norm = strip_prefix(tensors, "normalizer")
            self.wrapper.normalizer.offset.copy_(norm["offset"])
            self.wrapper.normalizer.scale.copy_(norm["scale"])
            load_optimizer(self.opt, tensors, doc["optimizer"])
        except (RuntimeError, KeyError, ValueError) as exc:
            raise DmpcError(f"resume: {path} does not fit this model ({exc})") from None
        if doc.get("rng_device") == self.device.type:
            self.gen.set_state(tensors["rng.train"])
        else:  # RNG streams are device-specific: continue with a fresh, step-dependent seed
            self.gen.manual_seed(self.cfg.seed + 1_000_003 * int(doc["step"]))
        self.step = int(doc["step"])
        self.history = list(doc.get("history", []))
        self.val_loss = doc.get("val_loss")
        self.created_utc = doc.get("created_utc", self.created_utc)

    # -- the loop ----------------------------------------------------------------------------
    def run(self, progress: bool, callback: Callback | None) -> None:
        cfg, dist, B = self.cfg, self.dist, self.cfg.batch_size
        n = self.train_starts.shape[0]
        shard = dist.shard(B)  # this rank's rows of every minibatch (all of them in one process)
        noise_shape = (B, cfg.window, self.layout.dim)
        noise_dtype = torch.promote_types(self.rows.dtype, self.wrapper.dtype)
        params = [p for p in self.model.parameters() if p.requires_grad]
        self.model.train()
        acc = torch.zeros((), device=self.device)
        acc_n = 0
        stop_agreed = False  # under DDP the ranks agree on a stop through the gradient all_reduce
        with ProgressView(progress and dist.is_main()) as view, StopFlag() as stop:
            bar = view.add("train", total=cfg.steps, completed=self.step, info="loss -  val -")
            while self.step < cfg.steps:
                if stop_agreed or (not dist.active and stop()):  # Ctrl-C / SIGTERM between two steps: save,
                    self.save()                                     # so --resume continues from here
                    raise KeyboardInterrupt(f"training interrupted at step {self.step}; saved in {self.out}")
                lr = learning_rate(cfg, self.step)
                for g in self.opt.param_groups:
                    g["lr"] = lr
                # the whole minibatch's draws on every rank, in x0_loss's order: indices, k, noise
                idx = torch.randint(0, n, (B,), device=self.device, generator=self.gen)
                k = self.scheduler.sample_training_steps(B, self.device, self.gen)
                noise = torch.randn(noise_shape, generator=self.gen, device=self.device, dtype=noise_dtype)
                batch = self.rows[self.train_starts[idx[shard]][:, None] + self.steps_in_window]  # (B / W, L, D)
                loss = x0_loss(self.wrapper, self.scheduler, batch, cond_idx=self.cond_idx, k=k[shard],
                               noise=noise[shard])
                reduced = dist.optimizer_step(self.opt, loss, params, cfg.grad_clip,
                                              [float(stop())] if dist.active else [])
                stop_agreed = dist.active and bool(reduced[1] > 0)
                ema_update(self.ema, self.model, min(cfg.ema_decay, (1 + self.step) / (10 + self.step)))
                self.step += 1
                acc += reduced[0]  # the loss of the whole minibatch
                acc_n += 1
                last = self.step == cfg.steps
                if self.step % cfg.log_every == 0 or last:
                    mean = float(acc) / acc_n
                    if not math.isfinite(mean):
                        raise DmpcError(f"training diverged at step {self.step}: loss is {mean}; "
                                        "lower lr or enable grad_clip")
                    entry: dict[str, Any] = {"step": self.step, "loss": mean, "lr": lr}
                    if self.val_data.shape[0] and (self.step % cfg.val_every == 0 or last):
                        self.val_loss = validation_loss(self.ema_wrapper, self.scheduler, self.val_data,
                                                        cfg.batch_size, cfg.seed, self.cond_idx)
                        entry["val_loss"] = self.val_loss
                    self.history.append(entry)
                    acc.zero_()
                    acc_n = 0
                    view.update(bar, completed=self.step, info=_loss_text(mean, self.val_loss))
                elif self.val_data.shape[0] and self.step % cfg.val_every == 0:
                    self.val_loss = validation_loss(self.ema_wrapper, self.scheduler, self.val_data,
                                                    cfg.batch_size, cfg.seed, self.cond_idx)
                    self.history.append({"step": self.step, "val_loss": self.val_loss})
                    view.update(bar, completed=self.step, info=_loss_text(None, self.val_loss))
                if self.step % cfg.save_every == 0 or last:
                    self.save()
                if callback is not None:
                    callback(self.step, float(reduced[0]))
                view.update(bar, completed=self.step)
        self.model.eval()


def _loss_text(loss: float | None, val: float | None) -> str:
    return f"loss {'-' if loss is None else f'{loss:.4f}'}  val {'-' if val is None else f'{val:.4f}'}"


# -- entry points --------------------------------------------------------------------------------
OWNED_FILES = (STATE_FILE, LOG_FILE, "checkpoint.json", "checkpoint.safetensors")


def _check_model_kwargs(cfg: TrainConfig) -> None:
    valid = model_arguments(cfg.model)
    bad = [k for k in cfg.model_kwargs if k not in valid]
    if bad:
        raise DmpcError(f"model_kwargs: model '{cfg.model}' has no argument(s) {', '.join(sorted(bad))}; "
                        f"valid: {', '.join(valid)}")


def train_on_data(
    data: WindowSet,
    layout: Layout,
    cfg: TrainConfig,
    *,
    dt: float,
    progress: bool = False,
    callback: Callback | None = None,
    dataset_path: str | None = None,
    dataset_sha256: str | None = None,
) -> TrainResult:
    """The training run behind :func:`train` and :func:`train_on_windows` (see there)."""
    if not isinstance(cfg, TrainConfig):
        raise DmpcError("train: cfg must be a TrainConfig")
    if data.length != cfg.window or data.rows.ndim != 2 or data.rows.shape[1] != layout.dim:
        raise DmpcError(f"training windows must be (N, {cfg.window}, {layout.dim}) for horizon {cfg.horizon} "
                        f"(H + 1 steps) and the layout's width; got windows of {data.length} steps x "
                        f"{data.rows.shape[-1]}")
    if data.num_windows == 0:
        raise DmpcError("no training windows (episodes shorter than horizon + 1?)")
    if not dt > 0:
        raise DmpcError(f"dt: the control period must be positive, got {dt}")
    _check_model_kwargs(cfg)
    if not bool(torch.isfinite(data.rows).all()):
        raise DmpcError("training windows contain NaN or inf")
    dist = distributed.context(cfg.device)  # torchrun's world (one process outside it); nothing joined yet
    train_idx, val_idx = split_windows(data.num_windows, data.episode_ids, cfg.val_fraction, cfg.seed)
    if train_idx.numel() == 0:
        raise DmpcError("val_fraction leaves no training windows")
    dist.check_batch(cfg.batch_size, int(train_idx.numel()), "training windows")
    if val_idx.numel() > cfg.val_max_windows:  # evenly spread over the held-out episodes
        val_idx = val_idx[torch.linspace(0, val_idx.numel() - 1, cfg.val_max_windows).round().long().unique()]
    train_starts = data.starts[train_idx]
    val_windows = data.gather(val_idx)
    # statistics of every step that some training window contains (each step once)
    normalizer = Normalizer.fit(data.covered_rows(train_idx), cfg.normalizer)
    sha = dataset_sha256
    if sha is None:  # in-memory data: fingerprint the windows themselves
        h = hashlib.sha256(data.rows.contiguous().numpy().tobytes())
        h.update(data.starts.contiguous().numpy().tobytes())
        sha = h.hexdigest()
    data_info = {"path": dataset_path, "sha256": sha, "n_windows": data.num_windows,
                 "n_train": int(train_idx.numel()), "n_val": int(val_idx.numel())}
    with dist.connect("dmpc train"):
        dist.on_main(lambda: prepare_run_folder(Path(cfg.out), state_file=STATE_FILE, owned=OWNED_FILES,
                                                resume=cfg.resume, overwrite=cfg.overwrite, what="training run",
                                                markers=("checkpoint.json",)))
        run = _Run(cfg, layout, float(dt), dist, data.rows, train_starts, val_windows, normalizer, data_info)
        if cfg.resume:
            run.restore()
        if run.step >= cfg.steps:  # nothing left to do; make sure the checkpoint reflects the state
            run.save()
        else:
            run.run(progress, callback)
    return TrainResult(path=Path(cfg.out), step=run.step, wrapper=run.wrapper, ema_wrapper=run.ema_wrapper,
                       history=run.history, val_loss=run.val_loss)


def train_on_windows(
    windows: torch.Tensor,
    layout: Layout,
    cfg: TrainConfig,
    *,
    dt: float = 0.02,
    episode_ids: torch.Tensor | None = None,
    progress: bool = False,
    callback: Callback | None = None,
) -> TrainResult:
    """Train on in-memory windows (N, H + 1, D) in physical units (D = ``layout.dim``); no dataset file.

    ``episode_ids`` (N,): the episode each window comes from, so validation holds out whole episodes
    (without it, single windows are held out). ``callback(step, loss)`` runs after every step (after
    the periodic save of that step); an exception from it stops the run like a kill would.
    ``cfg.dt`` (when set) overrides ``dt``.
    """
    if windows.ndim != 3 or windows.shape[1] != cfg.window or windows.shape[2] != layout.dim:
        raise DmpcError(f"training windows must be (N, {cfg.window}, {layout.dim}) for horizon {cfg.horizon} "
                        f"(H + 1 steps) and the layout's width; got {tuple(windows.shape)}")
    data = WindowSet.from_windows(windows, episode_ids)
    return train_on_data(data, layout, cfg, dt=cfg.dt if cfg.dt is not None else dt, progress=progress,
                         callback=callback)


def train(cfg: TrainConfig, progress: bool | None = None, callback: Callback | None = None) -> Path:
    """Pretrain on ``cfg.dataset``; returns the output folder (a loadable checkpoint folder).
    ``progress`` (default: ``cfg.progress``) shows the progress bar."""
    progress = cfg.progress if progress is None else progress
    if cfg.dataset is None:
        raise DmpcError("dataset: required (path of an HDF5 episode file)")
    _check_model_kwargs(cfg)
    ds = load_dataset_windows(cfg.dataset, cfg.window, cfg.dt)
    result = train_on_data(ds.data, ds.layout, cfg, dt=ds.dt, progress=progress, callback=callback,
                           dataset_path=ds.path, dataset_sha256=ds.sha256)
    if progress and distributed.is_main_process():
        from rich.console import Console

        val = f", val loss {result.val_loss:.4f}" if result.val_loss is not None else ""
        last = next((h["loss"] for h in reversed(result.history) if "loss" in h), float("nan"))
        Console().print(f"trained {result.step} steps: loss {last:.4f}{val} -> {result.path}")
    return result.path


__all__ = ["RESUME_FREE_FIELDS", "TrainConfig", "TrainResult", "WindowSet", "learning_rate",
           "load_dataset_windows", "parse_train_config", "split_windows", "train", "train_on_data",
           "train_on_windows"]
