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
overwrite); otherwise a DmpcError names the fields that differ.

CLI: ``dmpc train`` maps every :class:`TrainConfig` field to a flag of the same name (``--batch-size``
for ``batch_size``; ``model_kwargs`` as JSON); see ``TrainConfig.model_fields`` for the
descriptions.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import torch
from pydantic import AliasChoices, BaseModel, ConfigDict, Field, ValidationError, field_validator
from safetensors.torch import save as st_save
from torch import nn

from dmpc.diffusion.denoiser import DenoiserWrapper
from dmpc.diffusion.normalizer import Normalizer
from dmpc.diffusion.schedulers import DDPMScheduler
from dmpc.diffusion.training import x0_loss
from dmpc.errors import DmpcError
from dmpc.io.checkpoint import (
    FOLDER_STEM,
    CheckpointMeta,
    atomic_write_bytes,
    file_sha256,
    json_sha256,
    read_state_file,
    resolve_device,
    save_checkpoint,
    state_tensors,
    strip_prefix,
    utc_now,
)
from dmpc.layout import Layout
from dmpc.models import build_model, model_arguments, model_names

STATE_FILE = "train_state.safetensors"
LOG_FILE = "train_log.jsonl"
STATE_FORMAT = "dmpc-train-state"
STATE_VERSION = 1

#: Fields that may change between a run and its resumption (they do not change the numbers).
RESUME_FREE_FIELDS = frozenset({"out", "device", "save_every", "log_every", "val_every", "resume", "overwrite"})


class TrainConfig(BaseModel):
    """Settings of one pretraining run; unknown keys are refused. Each field is a `dmpc train` flag."""

    model_config = ConfigDict(extra="forbid", populate_by_name=True)

    dataset: str | None = Field(None, description="HDF5 episode file (dmpc.io.dataset.Dataset); not used by "
                                                  "train_on_windows")
    out: str = Field("runs/train", description="output folder (checkpoint, resumable state, log)")
    horizon: int = Field(11, ge=1, description="H: planned steps after the current one; windows are H + 1 steps")
    steps: int = Field(20_000, ge=1, description="optimizer steps in total (a resumed run continues to this)")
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

    @field_validator("model")
    @classmethod
    def _known_model(cls, v: str) -> str:
        if v not in model_names():
            raise ValueError(f"unknown model '{v}'; valid: {', '.join(model_names())}")
        return v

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
    """Validate a plain dict; a failure is a one-line DmpcError naming the key."""
    try:
        return TrainConfig.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        loc = ".".join(str(p) for p in err["loc"]) or "(top level)"
        msg = err["msg"]
        if err["type"] == "extra_forbidden":
            msg = f"unknown key; valid: {', '.join(TrainConfig.model_fields)}"
        more = f" (and {len(exc.errors()) - 1} more)" if len(exc.errors()) > 1 else ""
        raise DmpcError(f"{source}: {loc}: {msg}{more}") from None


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
def split_windows(
    n: int, episode_ids: torch.Tensor | None, val_fraction: float, seed: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """(train_idx, val_idx) into ``n`` windows: whole episodes are held out when ``episode_ids`` (n,) is given.

    At least one episode (or window) is held out when ``val_fraction > 0`` and there are two or more;
    the choice is a seeded permutation, so it is the same on every run with the same seed.
    """
    g = torch.Generator().manual_seed(int(seed) + 7919)
    all_idx = torch.arange(n)
    if val_fraction <= 0:
        return all_idx, all_idx[:0]
    if episode_ids is None:
        if n < 2:
            return all_idx, all_idx[:0]
        perm = torch.randperm(n, generator=g)
        n_val = min(n - 1, max(1, round(val_fraction * n)))
        return perm[n_val:].sort().values, perm[:n_val].sort().values
    ids = torch.as_tensor(episode_ids).reshape(-1).cpu()
    if ids.shape[0] != n:
        raise DmpcError(f"episode_ids has {ids.shape[0]} entries for {n} windows")
    episodes = torch.unique(ids)
    if episodes.numel() < 2:
        return all_idx, all_idx[:0]
    perm = episodes[torch.randperm(episodes.numel(), generator=g)]
    n_val = min(episodes.numel() - 1, max(1, round(val_fraction * episodes.numel())))
    is_val = torch.isin(ids, perm[:n_val])
    return all_idx[~is_val], all_idx[is_val]


@dataclass
class WindowData:
    """Windows as (start rows into ``rows``): window i is ``rows[starts[i] : starts[i] + length]``.

    Storing the step rows once (not every overlapping window) keeps a dataset's memory at 1/length.
    """

    rows: torch.Tensor  # (R, D) float32, physical units
    starts: torch.Tensor  # (N,) long
    length: int  # L = H + 1
    episode_ids: torch.Tensor | None  # (N,) long, the episode of each window

    @classmethod
    def from_windows(cls, windows: torch.Tensor, episode_ids: torch.Tensor | None = None) -> WindowData:
        n, length, dim = windows.shape
        rows = windows.detach().to("cpu", torch.float32).reshape(n * length, dim)
        ids = None if episode_ids is None else torch.as_tensor(episode_ids, dtype=torch.long).reshape(-1).cpu()
        return cls(rows, torch.arange(n) * length, length, ids)

    @property
    def num_windows(self) -> int:
        return int(self.starts.shape[0])

    def gather(self, starts: torch.Tensor) -> torch.Tensor:
        """(len(starts), L, D) windows (on the device of ``rows``)."""
        return self.rows[starts[:, None] + torch.arange(self.length, device=starts.device)[None, :]]

    def covered_rows(self, starts: torch.Tensor) -> torch.Tensor:
        """The rows that lie in at least one of the windows starting at ``starts`` (each once)."""
        mask = torch.zeros(self.rows.shape[0], dtype=torch.bool)
        for j in range(self.length):
            mask[starts + j] = True
        return self.rows[mask]


@dataclass
class DatasetWindows:
    data: WindowData
    layout: Layout
    dt: float
    path: str
    sha256: str


def _dataset_dt(ds: Any) -> float | None:
    for source in (getattr(ds, "env_config", {}) or {}, getattr(ds, "meta", {}) or {}):
        for key in ("control_dt", "dt"):
            value = source.get(key) if isinstance(source, dict) else None
            if isinstance(value, int | float) and not isinstance(value, bool) and value > 0:
                return float(value)
    return None


def load_dataset_windows(path: str | Path, window: int, dt: float | None = None) -> DatasetWindows:
    """Every window of ``window`` steps in the dataset file (as rows + starts) and each one's episode.

    ``dt``: the control period; None reads ``env_config.control_dt`` (or ``dt``) from the file.
    """
    p = Path(path)
    if not p.is_file():
        raise DmpcError(f"dataset: file not found: {path}")
    from dmpc.io.dataset import Dataset  # imported late: train_on_windows works without it

    ds = Dataset(p)
    index = ds.window_index(window)  # (N, 2): episode position, start step
    if len(index) == 0:
        raise DmpcError(f"dataset {path}: no episode has {window} steps (horizon + 1); nothing to train on")
    lengths = torch.as_tensor(ds.lengths, dtype=torch.long)
    offsets = torch.cat([torch.zeros(1, dtype=torch.long), torch.cumsum(lengths, 0)])
    idx = torch.as_tensor(index, dtype=torch.long)
    rows = torch.from_numpy(ds.rows()).to(torch.float32)
    data = WindowData(rows, offsets[idx[:, 0]] + idx[:, 1], window, idx[:, 0].clone())
    dt = dt if dt is not None else _dataset_dt(ds)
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
def ema_update(ema: nn.Module, model: nn.Module, decay: float) -> None:
    for pe, pm in zip(ema.parameters(), model.parameters(), strict=True):
        pe.lerp_(pm.detach(), 1.0 - decay)
    for be, bm in zip(ema.buffers(), model.buffers(), strict=True):
        be.copy_(bm)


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


def _optimizer_tensors(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    sd = opt.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict[str, Any]] = {}
    for i, st in sd["state"].items():
        for name, v in st.items():
            if isinstance(v, torch.Tensor):
                tensors[f"opt.{i}.{name}"] = v.detach().to("cpu", copy=True).contiguous()
            else:
                scalars.setdefault(str(i), {})[name] = v
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def _load_optimizer(opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], info: dict[str, Any]) -> None:
    state: dict[int, dict[str, Any]] = {}
    for key, v in strip_prefix(tensors, "opt").items():
        i, name = key.split(".", 1)
        state.setdefault(int(i), {})[name] = v
    for i, extra in info.get("scalars", {}).items():
        state.setdefault(int(i), {}).update(extra)
    groups = info["param_groups"]
    for g in groups:
        if "betas" in g:
            g["betas"] = tuple(g["betas"])
    opt.load_state_dict({"state": state, "param_groups": groups})


class _Run:
    """One training run's objects; ``save``/``restore`` go to and from ``train_state.safetensors``."""

    def __init__(self, cfg: TrainConfig, layout: Layout, dt: float, device: torch.device, rows: torch.Tensor,
                 train_starts: torch.Tensor, val_windows: torch.Tensor, normalizer: Normalizer,
                 data_info: dict[str, Any]) -> None:
        self.cfg = cfg
        self.layout = layout
        self.dt = dt
        self.device = device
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
                "rng_device": self.device.type}

    def save(self) -> None:
        tensors = {**state_tensors(self.model, "model"), **state_tensors(self.ema, "ema")}
        tensors.update({f"normalizer.{k}": v for k, v in self.wrapper.normalizer.to_tensors().items()})
        opt_tensors, opt_info = _optimizer_tensors(self.opt)
        tensors.update(opt_tensors)
        tensors["rng.train"] = self.gen.get_state().to("cpu").contiguous()
        doc = self._state_json(opt_info)
        blob = st_save(tensors, metadata={"format": STATE_FORMAT, "json": json.dumps(doc, allow_nan=False)})
        atomic_write_bytes(self.out / STATE_FILE, blob)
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
        tensors, doc = read_state_file(path, STATE_FORMAT, STATE_VERSION, "training state")
        if doc["config_sha256"] != self.cfg.sha256():
            saved = doc["config"]
            mine = self.cfg.model_dump(mode="json")
            diff = [k for k in mine if k not in RESUME_FREE_FIELDS and saved.get(k) != mine[k]]
            detail = ", ".join(f"{k} ({saved.get(k)!r} saved, {mine[k]!r} now)" for k in diff) or "config hash"
            raise DmpcError(f"resume: the config differs from the saved run in {path.parent}: {detail}")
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
            _load_optimizer(self.opt, tensors, doc["optimizer"])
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
        cfg = self.cfg
        n = self.train_starts.shape[0]
        params = [p for p in self.model.parameters() if p.requires_grad]
        self.model.train()
        acc = torch.zeros((), device=self.device)
        acc_n = 0
        bar = _ProgressBar(cfg.steps, self.step, enabled=progress)
        with bar:
            while self.step < cfg.steps:
                lr = learning_rate(cfg, self.step)
                for g in self.opt.param_groups:
                    g["lr"] = lr
                idx = torch.randint(0, n, (cfg.batch_size,), device=self.device, generator=self.gen)
                batch = self.rows[self.train_starts[idx][:, None] + self.steps_in_window]  # (B, L, D)
                loss = x0_loss(self.wrapper, self.scheduler, batch, generator=self.gen, cond_idx=self.cond_idx)
                self.opt.zero_grad(set_to_none=True)
                loss.backward()
                if cfg.grad_clip is not None:
                    torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
                self.opt.step()
                ema_update(self.ema, self.model, min(cfg.ema_decay, (1 + self.step) / (10 + self.step)))
                self.step += 1
                acc += loss.detach()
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
                    bar.update(self.step, mean, self.val_loss)
                elif self.val_data.shape[0] and self.step % cfg.val_every == 0:
                    self.val_loss = validation_loss(self.ema_wrapper, self.scheduler, self.val_data,
                                                    cfg.batch_size, cfg.seed, self.cond_idx)
                    self.history.append({"step": self.step, "val_loss": self.val_loss})
                    bar.update(self.step, None, self.val_loss)
                if self.step % cfg.save_every == 0 or last:
                    self.save()
                if callback is not None:
                    callback(self.step, float(loss.detach()))
                bar.advance(self.step)
        self.model.eval()


class _ProgressBar:
    """A rich progress bar with the latest mean loss and validation loss (a no-op when disabled)."""

    def __init__(self, total: int, start: int, enabled: bool) -> None:
        self.enabled = enabled
        self.total = total
        self.start = start
        self._last = time.monotonic()
        if enabled:
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )

            self.progress = Progress(TextColumn("[bold]train"), BarColumn(), MofNCompleteColumn(),
                                     TextColumn("loss {task.fields[loss]}  val {task.fields[val]}"),
                                     TimeElapsedColumn(), TimeRemainingColumn())
            self.task = self.progress.add_task("train", total=total, completed=start, loss="-", val="-")

    def __enter__(self) -> _ProgressBar:
        if self.enabled:
            self.progress.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        if self.enabled:
            self.progress.__exit__(*exc)

    def update(self, step: int, loss: float | None, val: float | None) -> None:
        if self.enabled:
            fields: dict[str, str] = {}
            if loss is not None:
                fields["loss"] = f"{loss:.4f}"
            if val is not None:
                fields["val"] = f"{val:.4f}"
            self.progress.update(self.task, completed=step, **fields)

    def advance(self, step: int) -> None:
        now = time.monotonic()
        if self.enabled and (now - self._last > 0.1 or step == self.total):
            self._last = now
            self.progress.update(self.task, completed=step)


# -- entry points --------------------------------------------------------------------------------
def _prepare_out(cfg: TrainConfig) -> None:
    out = Path(cfg.out)
    if out.exists() and not out.is_dir():
        raise DmpcError(f"out: {out} exists and is not a folder")
    if cfg.resume and cfg.overwrite:
        raise DmpcError("resume and overwrite exclude each other: resume continues the run in out, "
                        "overwrite starts it afresh")
    owned = [out / STATE_FILE, out / LOG_FILE, out / f"{FOLDER_STEM}.json", out / f"{FOLDER_STEM}.safetensors"]
    held = any(p.exists() for p in owned[:1] + owned[2:3])
    if not cfg.resume and held:
        if not cfg.overwrite:
            raise DmpcError(f"out: {out} already holds a training run; pass resume=True to continue it "
                            "or overwrite=True to start afresh")
        for p in owned:  # a kill before the first save must not leave the old run to be resumed
            p.unlink(missing_ok=True)
    out.mkdir(parents=True, exist_ok=True)


def _check_model_kwargs(cfg: TrainConfig) -> None:
    valid = model_arguments(cfg.model)
    bad = [k for k in cfg.model_kwargs if k not in valid]
    if bad:
        raise DmpcError(f"model_kwargs: model '{cfg.model}' has no argument(s) {', '.join(sorted(bad))}; "
                        f"valid: {', '.join(valid)}")


def train_on_data(
    data: WindowData,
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
    device = resolve_device(cfg.device)
    train_idx, val_idx = split_windows(data.num_windows, data.episode_ids, cfg.val_fraction, cfg.seed)
    if train_idx.numel() == 0:
        raise DmpcError("val_fraction leaves no training windows")
    if val_idx.numel() > cfg.val_max_windows:  # evenly spread over the held-out episodes
        val_idx = val_idx[torch.linspace(0, val_idx.numel() - 1, cfg.val_max_windows).round().long().unique()]
    train_starts = data.starts[train_idx]
    val_windows = data.gather(data.starts[val_idx])
    # statistics of every step that some training window contains (each step once)
    normalizer = Normalizer.fit(data.covered_rows(train_starts), cfg.normalizer)
    sha = dataset_sha256
    if sha is None:  # in-memory data: fingerprint the windows themselves
        h = hashlib.sha256(data.rows.contiguous().numpy().tobytes())
        h.update(data.starts.contiguous().numpy().tobytes())
        sha = h.hexdigest()
    data_info = {"path": dataset_path, "sha256": sha, "n_windows": data.num_windows,
                 "n_train": int(train_idx.numel()), "n_val": int(val_idx.numel())}
    _prepare_out(cfg)
    run = _Run(cfg, layout, float(dt), device, data.rows, train_starts, val_windows, normalizer, data_info)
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
    data = WindowData.from_windows(windows, episode_ids)
    return train_on_data(data, layout, cfg, dt=cfg.dt if cfg.dt is not None else dt, progress=progress,
                         callback=callback)


def train(cfg: TrainConfig, progress: bool = True, callback: Callback | None = None) -> Path:
    """Pretrain on ``cfg.dataset``; returns the output folder (a loadable checkpoint folder)."""
    if cfg.dataset is None:
        raise DmpcError("dataset: required (path of an HDF5 episode file)")
    _check_model_kwargs(cfg)
    ds = load_dataset_windows(cfg.dataset, cfg.window, cfg.dt)
    result = train_on_data(ds.data, ds.layout, cfg, dt=ds.dt, progress=progress, callback=callback,
                           dataset_path=ds.path, dataset_sha256=ds.sha256)
    if progress:
        from rich.console import Console

        val = f", val loss {result.val_loss:.4f}" if result.val_loss is not None else ""
        last = next((h["loss"] for h in reversed(result.history) if "loss" in h), float("nan"))
        Console().print(f"trained {result.step} steps: loss {last:.4f}{val} -> {result.path}")
    return result.path


__all__ = ["RESUME_FREE_FIELDS", "TrainConfig", "TrainResult", "WindowData", "learning_rate",
           "load_dataset_windows", "parse_train_config", "split_windows", "train", "train_on_data",
           "train_on_windows"]
