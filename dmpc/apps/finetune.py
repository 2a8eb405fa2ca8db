"""Interactive finetuning of the diffusion prior by reward-weighted denoising (planner learning with
environment interaction).

Each iteration:

1. **Roll out** the planner -- the task's rewards and constraints, the MPC controller in lockstep -- in
   ``envs`` robot envs for ``rollout_seconds`` under domain randomization (the robot config's
   ``randomization`` block switched on; ``randomize=False`` keeps the task's env as it is). Every
   executed step is recorded as a row ``[state_t, a_t]`` (the action as the env applied it).
2. **Score** every executed window of L = H + 1 rows with its realized return R_r (from the executed
   states, not the planner's reward model)::

       r_t  = return_lin * exp(-||v_xy,t - c_xy,t||^2 / return_sigma)
            + return_yaw * exp(-(w_z,t - c_yaw,t)^2 / return_sigma) + return_alive
       R_r  = mean_{t in window} r_t  -  fall_penalty * [the episode fell within fall_window steps
                                                         after the window's last row]

   (v: ``base_lin_vel``, w: ``base_ang_vel``, c: ``command`` state columns; with the defaults r_t is
   the Go2 env's own per-step reward).
3. **Store** the rollouts in a replay buffer (the newest ``buffer_size`` windows over all iterations);
   with ``dataset`` set, a fraction ``mix_ratio`` of every minibatch comes from the pretraining
   dataset instead (its windows scored the same way). ``max_normalized`` leaves out of training the
   windows with a value beyond that many normalizer scales (:func:`windows_in_range`).
4. **Train** ``steps_per_iteration`` AdamW steps on the reward-weighted x0 loss
   (:func:`dmpc.diffusion.training.x0_loss` with per-window weights): in every minibatch of
   ``batch_size`` windows, ``w = exp(R_r / T)``, all but the ``top_k`` largest set to 0, divided by
   their mean (:func:`reward_weights`). With ``command_bins`` > 0, R_r is replaced by its advantage
   over the replay and dataset windows of the same command cell (:func:`command_advantage`), so a
   backward or turning window competes with windows of its own command, not with forward walking's.
   With ``episode_baseline``, R_r is replaced by R_r minus the mean unpenalized return of its own
   episode's windows (:func:`episode_advantage`): a window competes with how its episode went, so the
   episodes that a hard randomization made worse are not filtered out as a whole.
5. **Save** (atomically) ``finetune_state.safetensors`` -- weights, EMA (when ``ema_decay``), AdamW
   moments, normalizer, the replay buffer, and in its header the iteration count, the config and the
   return history -- then a loadable ``checkpoint.json`` + ``checkpoint.safetensors`` (``dmpc run`` it
   with ``checkpoint=<out>``), ``returns.json`` and the plot ``returns.png``.

A run killed at any moment loses at most the iteration in progress: ``resume=True`` restores the
last saved state and continues to ``iterations`` (which may be raised). Every random stream of an
iteration (env seeds, planner noise, minibatches, diffusion noise) is derived from ``(seed,
iteration)``, so a resumed run repeats what the uninterrupted one would have done. The config must be
the saved one except for ``RESUME_FREE_FIELDS``.

Under ``torchrun --nproc_per_node=W`` (:mod:`dmpc.apps.distributed`) rank r rolls out its block of
the ``envs`` envs (the same env seeds as in one process, a rank-specific planner seed), the ranks
gather every segment so that their replay buffers agree, and the update is data-parallel: every
rank draws the whole minibatch (windows, weights, k, noise), computes its B / W shard, and the
gradients are averaged. Given the same buffer the update equals the one-process update up to float
summation order; the rollouts are not the one-process rollouts (each rank plans its own envs in
its own batch with its own noise), only drawn the same way. Rank 0 writes the files.

``from_scratch``: no demonstrations and no pretrained weights -- the model is built at random from
the checkpoint's model spec (or ``model`` + ``model_kwargs``) for the robot's layout and the task's
horizon; the first iteration plans with an identity normalizer, and its rollouts fit the normalizer,
which stays fixed afterwards.
"""

from __future__ import annotations

import copy
import functools
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pydantic
import torch
from pydantic import Field

from dmpc import robots
from dmpc.apps import distributed
from dmpc.apps.evaluate import MPCPolicy
from dmpc.apps.planner import build_planner
from dmpc.apps.progress import ProgressView, sparkline
from dmpc.apps.rollout import NoisyPolicy
from dmpc.apps.rollout import rollout as run_envs
from dmpc.diffusion.denoiser import DenoiserWrapper
from dmpc.diffusion.normalizer import Normalizer
from dmpc.diffusion.schedulers import DDPMScheduler, scheduler_from_config
from dmpc.diffusion.training import ema_update, x0_loss
from dmpc.errors import DmpcError
from dmpc.io import run_state
from dmpc.io.checkpoint import (
    CheckpointMeta,
    LoadedCheckpoint,
    check_layout,
    checkpoint_paths,
    layout_differences,
    load_checkpoint,
    read_metadata,
    save_checkpoint,
    state_tensors,
    strip_prefix,
)
from dmpc.io.dataset import Dataset
from dmpc.io.files import atomic_write_bytes, json_sha256, utc_now
from dmpc.io.windows import WindowSet
from dmpc.layout import Layout
from dmpc.models import build_model, model_arguments, model_names
from dmpc.mpc.runtime import MPCController
from dmpc.settings import Settings
from dmpc.task import load_task, resolve_layout

STATE_FILE = "finetune_state.safetensors"
RETURNS_FILE = "returns.json"
PLOT_FILE = "returns.png"
STATE_FORMAT = "dmpc-finetune-state"
STATE_VERSION = 1
OWNED_FILES = (STATE_FILE, RETURNS_FILE, PLOT_FILE, "checkpoint.json", "checkpoint.safetensors")

#: Fields that may differ between a run and its resumption (they do not change what an iteration does).
RESUME_FREE_FIELDS = frozenset({"out", "device", "iterations", "resume", "overwrite", "progress"})


# ----------------------------------------------------------------------------------------------
# config


class FinetuneConfig(Settings):
    """Settings of one finetuning run; unknown keys are refused. Each field is a `dmpc finetune` flag.

    Construction errors are one-line DmpcErrors naming the key.
    """

    source: ClassVar[str] = "finetune config"

    checkpoint: str | None = Field(None, description="the prior (a diffusion checkpoint); with from_scratch "
                                                     "only its model spec and scheduler are used")
    task: str = Field("walk", description="task YAML, a path or a packaged task name")
    overrides: list[str] = Field(default_factory=list, description="Hydra overrides of the task (key=value)")
    out: str = Field("runs/finetune", description="output folder (state, checkpoint, returns.json/png)")
    iterations: int = Field(10, ge=1, description="rollout + training iterations in total (resume continues)")
    envs: int = Field(4, ge=1, description="E: envs rolled out in parallel (one batched plan per tick)")
    rollout_seconds: float = Field(5.0, gt=0, description="length of each iteration's rollout, s")
    randomize: bool = Field(True, description="domain randomization in the rollouts (the robot's "
                                              "randomization block, enabled)")
    action_noise: float = Field(0.0, ge=0, description="std of Gaussian noise added to every action the envs apply "
                                                       "in the rollouts (action units; exploration), recorded as "
                                                       "applied; 0: the planner's actions")
    temperature: float = Field(0.1, gt=0, description="T in w = exp(R_r / T)")
    top_k: int = Field(64, ge=1, description="K: the K highest-return windows of each minibatch keep their "
                                             "weight, the others get 0 (K <= batch_size)")
    batch_size: int = Field(128, ge=1, description="windows per training step")
    steps_per_iteration: int = Field(100, ge=1, description="training steps after each rollout")
    lr: float = Field(1e-4, gt=0, description="AdamW learning rate")
    weight_decay: float = Field(0.0, ge=0, description="AdamW weight decay")
    grad_clip: float | None = Field(1.0, gt=0, description="clip the gradient norm (None: no clipping)")
    ema_decay: float | None = Field(None, ge=0, lt=1, description="keep an EMA of the weights (plans and the "
                                                                  "checkpoint use it); None: no EMA")
    buffer_size: int = Field(20_000, ge=1, description="replay buffer capacity in windows (oldest dropped)")
    window_stride: int = Field(1, ge=1, description="stride between the windows cut from a rollout")
    dataset: str | list[str] | None = Field(None, description="pretraining dataset (HDF5) mixed into the "
                                                           "minibatches; a JSON list of several shares the "
                                                           "dataset part of each minibatch evenly")
    mix_ratio: float = Field(0.0, ge=0, le=1, description="fraction of each minibatch drawn from dataset")
    condition_first_state: bool = Field(True, description="train with the first step's state clean, as the "
                                                          "sampler imposes s0")
    max_normalized: float | None = Field(None, gt=0, description="leave out of training the windows with a value "
                                                                 "farther than this many normalizer scales from "
                                                                 "the offset (None: keep all)")
    return_lin: float = Field(1.0, description="weight of the planar velocity-tracking kernel in r_t")
    return_yaw: float = Field(0.5, description="weight of the yaw-rate tracking kernel in r_t")
    return_alive: float = Field(0.2, description="alive bonus per step in r_t")
    return_sigma: float = Field(0.25, gt=0, description="width of the tracking kernels")
    fall_penalty: float = Field(1.0, ge=0, description="subtracted from R_r of windows that end in a fall")
    fall_window: int = Field(25, ge=0, description="a window 'ends in a fall' when the episode fell within "
                                                   "this many steps after its last row")
    command_bins: int = Field(0, ge=0, description="0: weight windows by their return; n > 0: by their advantage "
                                                   "over the windows whose command (vx, vy, yaw) lies in the same "
                                                   "cell of an n-per-component grid (a baseline per command bin)")
    episode_baseline: bool = Field(False, description="weight windows by their return minus their episode's mean "
                                                      "return without the fall penalty (a baseline per episode: "
                                                      "hard randomizations are not filtered out as a whole)")
    from_scratch: bool = Field(False, description="random init, no demonstrations (normalizer from the first "
                                                  "rollouts)")
    model: str | None = Field(None, description="from_scratch without checkpoint: the architecture: "
                                                + ", ".join(model_names()))
    model_kwargs: dict[str, Any] = Field(default_factory=dict, description="constructor arguments of model")
    seed: int = Field(0, ge=0, description="seeds the env resets, the planner, the batches and the noise")
    device: str = Field("auto", description="'auto' (cuda if available), 'cpu', 'cuda' or 'cuda:N'")
    resume: bool = Field(False, description="continue the run saved in out (same config)")
    overwrite: bool = Field(False, description="start afresh even if out already holds a run")
    progress: bool = Field(True, description="show a rich progress view with the return curve")

    @pydantic.field_validator("model")
    @classmethod
    def _known_model(cls, v: str | None) -> str | None:
        if v is not None and v not in model_names():
            raise ValueError(f"unknown model '{v}'; valid: {', '.join(model_names())}")
        return v

    @pydantic.model_validator(mode="after")
    def _consistent(self) -> FinetuneConfig:
        if self.top_k > self.batch_size:
            raise ValueError(f"top_k: {self.top_k} exceeds batch_size {self.batch_size} (the top-K filter keeps "
                             f"K windows of each minibatch)")
        if isinstance(self.dataset, list) and not self.dataset:
            raise ValueError("dataset: an empty list; give one path or several")
        if self.mix_ratio > 0 and self.dataset is None:
            raise ValueError(f"mix_ratio: {self.mix_ratio} needs a dataset to mix in")
        if self.from_scratch:
            if self.checkpoint is None and self.model is None:
                raise ValueError("from_scratch: give checkpoint (its model spec) or model (an architecture)")
            if self.dataset is not None:
                raise ValueError("dataset: from_scratch trains without demonstrations; drop one of the two")
        elif self.checkpoint is None:
            raise ValueError("checkpoint: required (the prior to finetune), unless from_scratch")
        if self.resume and self.overwrite:
            raise ValueError("resume and overwrite exclude each other")
        if self.episode_baseline and self.command_bins:
            raise ValueError("episode_baseline and command_bins: choose one baseline (an episode's command is "
                             "part of what its own baseline accounts for)")
        if self.model is not None and self.model_kwargs:
            bad = [k for k in self.model_kwargs if k not in model_arguments(self.model)]
            if bad:
                raise ValueError(f"model_kwargs: model '{self.model}' has no argument(s) {', '.join(sorted(bad))}")
        return self

    @property
    def datasets(self) -> list[str]:
        """The dataset paths (none, one or several)."""
        if self.dataset is None:
            return []
        return [self.dataset] if isinstance(self.dataset, str) else list(self.dataset)

    def fingerprint(self) -> dict[str, Any]:
        """The fields that determine what an iteration does (everything but RESUME_FREE_FIELDS)."""
        return self.model_dump(mode="json", exclude=set(RESUME_FREE_FIELDS))

    def sha256(self) -> str:
        return json_sha256(self.fingerprint())


# ----------------------------------------------------------------------------------------------
# weights and returns


def reward_weights(returns: torch.Tensor, temperature: float, top_k: int) -> torch.Tensor:
    """(N,) realized returns -> (N,) reward-weighted-denoising weights.

    ``w_i = exp(R_i / T)``; all but the ``top_k`` largest returns get weight 0 (ties at the boundary
    are broken arbitrarily); the result is divided by its mean over the N entries, so it averages 1.
    Computed as exp((R_i - max R) / T), which is the same after the mean normalization and cannot
    overflow. Raises DmpcError for T <= 0, top_k outside 1..N or non-finite returns.
    """
    if isinstance(temperature, bool) or not isinstance(temperature, int | float) or not (
            math.isfinite(temperature) and temperature > 0):
        raise DmpcError(f"temperature: must be a finite number > 0, got {temperature!r}")
    if returns.ndim != 1 or returns.shape[0] == 0:
        raise DmpcError(f"returns must be a non-empty (N,) tensor, got shape {tuple(returns.shape)}")
    n = returns.shape[0]
    if isinstance(top_k, bool) or not isinstance(top_k, int) or not 1 <= top_k <= n:
        raise DmpcError(f"top_k: must be an integer in [1, {n}] (the batch size), got {top_k!r}")
    r = returns.detach().to(torch.float64)
    if not bool(torch.isfinite(r).all()):
        raise DmpcError("returns contain NaN or inf")
    w = torch.exp((r - r.max()) / float(temperature))
    kept = torch.zeros_like(w)
    top = torch.topk(r, top_k).indices
    kept[top] = w[top]
    out = kept / kept.mean()
    return out.to(returns.dtype if returns.dtype.is_floating_point else torch.float32)


@dataclass(frozen=True)
class ReturnSpec:
    """How R_r of a window is scored: the robot's per-step return r_t averaged over the window, minus
    ``fall_penalty`` when the episode fell within ``fall_window`` steps after the window's last row.

    ``step_return(rows (R, W), layout) -> (R,)`` is the robot entry's ``finetune_return`` built from
    the config (for the Go2: its velocity-tracking reward, :mod:`dmpc.robots.go2.returns`).
    """

    step_return: Callable[[torch.Tensor, Layout], torch.Tensor]
    fall_penalty: float = 1.0
    fall_window: int = 25

    @classmethod
    def from_config(cls, cfg: FinetuneConfig, robot: str) -> ReturnSpec:
        """The spec of a run of ``robot`` (its entry's ``finetune_return`` built from ``cfg``)."""
        make = robots.piece(robot, "finetune_return", "dmpc finetune")
        return cls(make(cfg), cfg.fall_penalty, cfg.fall_window)

    def row_rewards(self, rows: torch.Tensor, layout: Layout) -> torch.Tensor:
        """(R, W) executed rows -> (R,) per-step return r_t."""
        return self.step_return(rows, layout)


def cut_windows(rows: torch.Tensor, seg_len: torch.Tensor, seg_fell: torch.Tensor, length: int, stride: int,
                spec: ReturnSpec, layout: Layout) -> WindowSet:
    """Windows of every segment (consecutive rows of one episode) and their realized returns; a window's
    ``episode_ids`` entry is its segment's index."""
    starts, fell, ids = [], [], []
    offset = 0
    for i, (n, f) in enumerate(zip(seg_len.tolist(), seg_fell.tolist(), strict=True)):
        if n >= length:
            s = torch.arange(0, n - length + 1, stride, dtype=torch.long)
            starts.append(s + offset)
            ids.append(torch.full_like(s, i))
            fell.append(torch.full_like(s, False, dtype=torch.bool) if not f
                        else (s + length - 1 >= n - 1 - spec.fall_window))
        offset += n
    st = torch.cat(starts) if starts else torch.zeros(0, dtype=torch.long)
    ep = torch.cat(ids) if ids else torch.zeros(0, dtype=torch.long)
    fl = torch.cat(fell) if fell else torch.zeros(0, dtype=torch.bool)
    r = spec.row_rewards(rows, layout) if rows.shape[0] else torch.zeros(0)
    cs = torch.cat([torch.zeros(1, dtype=torch.float64), torch.cumsum(r.to(torch.float64), 0)])
    ret = (cs[st + length] - cs[st]) / length - spec.fall_penalty * fl.to(torch.float64)
    return WindowSet(rows, st, length, episode_ids=ep, returns=ret.to(torch.float32), fell=fl)


def command_advantage(pools: list[WindowSet], layout: Layout, bins: int, field: str = "command") -> list[WindowSet]:
    """Each pool with every window's return R_r replaced by R_r minus the mean R_r of its command's cell.

    The cells are shared by all ``pools`` (the replay buffer and the datasets) and so are their means:
    a demonstration still outranks a rollout of the same command, but a backward or turning window
    no longer competes with forward walking's higher returns. A window's command is ``field`` at its
    first row; each component is cut into ``bins`` equal-width intervals between its smallest and
    largest value over all pools (a constant component is one interval), the cells are the products
    of those intervals, and over all pools every cell's advantages average 0.
    """
    if bins < 1:
        raise DmpcError(f"command_bins: must be >= 1 here, got {bins}")
    if field not in layout.names:
        raise DmpcError(f"command_bins: the layout has no '{field}' field to bin; fields: {', '.join(layout.names)}")
    scored = [ws for ws in pools if ws.returns is not None and ws.num_windows]
    if not scored:
        return pools
    cmd = torch.cat([ws.rows[ws.starts][:, layout.slice(field)] for ws in scored]).to(torch.float64)  # (N, C)
    r = torch.cat([ws.returns for ws in scored]).to(torch.float64)  # (N,)
    lo, hi = cmd.min(0).values, cmd.max(0).values
    width = (hi - lo).clamp_min(1e-12)
    idx = ((cmd - lo) / width * bins).floor().clamp(0, bins - 1).to(torch.long)  # (N, C), the max in the last bin
    adv = r - _group_means(r, (idx * (bins ** torch.arange(cmd.shape[1]))).sum(1))
    out, parts = [], iter(adv.split([ws.num_windows for ws in scored]))
    for ws in pools:
        keep = ws.returns is not None and ws.num_windows
        out.append(replace(ws, returns=next(parts).to(ws.returns.dtype)) if keep else ws)  # type: ignore[union-attr]
    return out


def episode_advantage(ws: WindowSet, fall_penalty: float) -> WindowSet:
    """``ws`` with every window's return R_r replaced by R_r minus its episode's baseline.

    The baseline is the mean over the episode's windows of the return without the fall penalty,
    ``R_r + fall_penalty * fell``; so a window before a fall keeps its penalty (it still loses), and
    every other window competes with how its own episode went: the windows of an episode whose
    randomization made tracking hard are no longer ranked below every window of an easy one (under
    the top-K filter of absolute returns the pretraining data's randomized windows were kept 10x less
    often than its nominal ones, docs/neural-rewards-and-finetuning.md). Needs ``episode_ids``.
    """
    if ws.returns is None or ws.num_windows == 0:
        return ws
    if ws.episode_ids is None or ws.fell is None:
        raise DmpcError("episode_baseline: these windows carry no episode ids")
    r = ws.returns.to(torch.float64)
    track = r + float(fall_penalty) * ws.fell.to(torch.float64)
    return replace(ws, returns=(r - _group_means(track, ws.episode_ids)).to(ws.returns.dtype))


def _group_means(values: torch.Tensor, keys: torch.Tensor) -> torch.Tensor:
    """(N,) float64 values, (N,) integer keys -> (N,): each entry's mean over the entries with its key."""
    _, group = torch.unique(keys, return_inverse=True)
    return (torch.bincount(group, weights=values) / torch.bincount(group))[group]


def windows_in_range(ws: WindowSet, normalizer: Normalizer, limit: float | None) -> WindowSet:
    """``ws`` without the windows having a value farther than ``limit`` normalizer scales from its offset.

    With meanstd normalization a column that is nearly constant in the demonstrations (gravity z: the
    demonstrator keeps the trunk level, std 0.0025) turns the tilted states of randomized rollouts into
    100-sigma outliers, which then dominate the x0 loss. ``limit=None`` keeps every window.
    """
    if limit is None or ws.num_windows == 0:
        return ws
    off, scale = normalizer.offset.detach().cpu(), normalizer.scale.detach().cpu()
    rows_ok = ((ws.rows - off).abs() <= limit * scale).all(dim=1)
    cs = torch.cat([torch.zeros(1, dtype=torch.long), torch.cumsum((~rows_ok).long(), 0)])
    keep = (cs[ws.starts + ws.length] - cs[ws.starts]) == 0
    return ws.select(keep)


class ReplayBuffer:
    """Executed segments (one per env and iteration), newest last, holding at most ``capacity`` windows.

    When full, whole oldest segments are dropped (the newest segment always stays).
    """

    def __init__(self, length: int, stride: int, capacity: int, dim: int) -> None:
        self.length, self.stride, self.capacity = int(length), int(stride), int(capacity)
        self.rows = torch.zeros((0, dim), dtype=torch.float32)
        self.seg_len = torch.zeros(0, dtype=torch.long)
        self.seg_fell = torch.zeros(0, dtype=torch.bool)
        self.seg_iter = torch.zeros(0, dtype=torch.long)

    def _windows_of(self, n: torch.Tensor) -> torch.Tensor:
        return torch.where(n >= self.length, (n - self.length) // self.stride + 1, torch.zeros_like(n))

    @property
    def num_windows(self) -> int:
        return int(self._windows_of(self.seg_len).sum())

    def add(self, segments: list[tuple[np.ndarray, bool]], iteration: int) -> None:
        parts = [torch.as_tensor(np.asarray(r, dtype=np.float32)) for r, _ in segments if len(r)]
        kept = [(r, f) for r, f in segments if len(r)]
        if not parts:
            return
        self.rows = torch.cat([self.rows, *parts])
        self.seg_len = torch.cat([self.seg_len, torch.tensor([len(r) for r, _ in kept], dtype=torch.long)])
        self.seg_fell = torch.cat([self.seg_fell, torch.tensor([bool(f) for _, f in kept], dtype=torch.bool)])
        self.seg_iter = torch.cat([self.seg_iter, torch.full((len(kept),), int(iteration), dtype=torch.long)])
        self._evict()

    def _evict(self) -> None:
        per_seg = self._windows_of(self.seg_len)
        from_newest = torch.flip(torch.cumsum(torch.flip(per_seg, [0]), 0), [0])  # windows in seg i..end
        drop = int(((from_newest > self.capacity) & (torch.arange(len(per_seg)) < len(per_seg) - 1)).sum())
        if drop:
            n_rows = int(self.seg_len[:drop].sum())
            self.rows = self.rows[n_rows:].clone()
            self.seg_len, self.seg_fell, self.seg_iter = self.seg_len[drop:], self.seg_fell[drop:], self.seg_iter[drop:]

    def windows(self, spec: ReturnSpec, layout: Layout) -> WindowSet:
        return cut_windows(self.rows, self.seg_len, self.seg_fell, self.length, self.stride, spec, layout)

    def to_tensors(self) -> dict[str, torch.Tensor]:
        return {"buffer.rows": self.rows.contiguous(), "buffer.seg_len": self.seg_len.contiguous(),
                "buffer.seg_fell": self.seg_fell.contiguous(), "buffer.seg_iter": self.seg_iter.contiguous()}

    def load_tensors(self, tensors: dict[str, torch.Tensor]) -> None:
        self.rows = tensors["buffer.rows"].to(torch.float32)
        self.seg_len = tensors["buffer.seg_len"].to(torch.long)
        self.seg_fell = tensors["buffer.seg_fell"].to(torch.bool)
        self.seg_iter = tensors["buffer.seg_iter"].to(torch.long)
        if int(self.seg_len.sum()) != self.rows.shape[0]:
            raise DmpcError("resume: the saved replay buffer is inconsistent (segment lengths vs rows)")


def dataset_windows(path: str, length: int, layout: Layout, spec: ReturnSpec) -> WindowSet:
    """Every window of the pretraining dataset, scored like the rollouts (a fall: the episode terminated)."""
    if not Path(path).is_file():
        raise DmpcError(f"dataset: file not found: {path}")
    ds = Dataset(path)
    diffs = layout_differences(ds.layout, layout, ("dataset", "model"))
    if diffs:
        raise DmpcError(f"dataset: {path}: layout does not match the model's: {'; '.join(diffs)}")
    rows = torch.from_numpy(ds.rows()).to(torch.float32)
    lengths = torch.as_tensor(ds.lengths, dtype=torch.long)
    fell = torch.tensor([e.terminated for e in ds.episodes], dtype=torch.bool)
    ws = cut_windows(rows, lengths, fell, length, 1, spec, layout)
    if ws.num_windows == 0:
        raise DmpcError(f"dataset: {path}: no episode has {length} steps (horizon + 1)")
    return ws


# ----------------------------------------------------------------------------------------------
# rollouts


@dataclass
class RolloutResult:
    """One iteration's rollouts: a segment (T_i, W) rows + fell flag per env, and step statistics."""

    segments: list[tuple[np.ndarray, bool]]
    env_steps: int
    env_reward: float  # sum of the envs' own per-step rewards
    falls: int
    wall_s: float
    plans: int = 0
    nonfinite_plans: int = 0


def rollout_planner(planner: Any, task: Any, envs: list[Any], *, seconds: float, seeds: list[int], planner_seed: int,
            on_tick: Callable[[int, int], None] | None = None, action_noise: float = 0.0,
            noise_seed: int = 0) -> RolloutResult:
    """The planner in lockstep MPC on ``envs`` (reset with ``seeds``) for ``seconds``; every step recorded.

    A segment's rows are ``[state the controller saw, action the env applied]``; with ``action_noise`` > 0
    the envs apply the planner's actions plus N(0, action_noise^2) per entry (:class:`NoisyPolicy`, seeded
    by ``noise_seed``), and the rows record those.
    """
    t0 = time.perf_counter()
    steps = int(round(seconds / planner.dt))
    controller = MPCController.from_spec(planner.sampler, planner.layout, task.spec.planner, mode="lockstep",
                                         seed=int(planner_seed))
    try:
        policy = NoisyPolicy(MPCPolicy(controller, planner.device), action_noise, noise_seed)
        out = run_envs(envs, policy, steps, seeds=[int(s) for s in seeds],
                       on_tick=None if on_tick is None else (lambda t: on_tick(t + 1, steps)))
        stats = controller.stats()
    finally:
        controller.close()
    reward = 0.0
    for t in range(max((e.length for e in out.episodes), default=0)):  # the order the envs were stepped in
        for e in out.episodes:
            if t < e.length:
                reward += e.rewards[t]
    segments = [(e.rows("seen", "applied").astype(np.float32), e.terminated) for e in out.episodes]
    return RolloutResult(segments=segments, env_steps=out.env_steps, env_reward=reward, falls=out.falls,
                         wall_s=time.perf_counter() - t0, plans=int(stats["plans"]),
                         nonfinite_plans=int(stats["non_finite_plans"]))


# ----------------------------------------------------------------------------------------------
# the run


@dataclass
class FinetuneResult:
    """What :func:`finetune` leaves behind."""

    path: Path
    iteration: int
    history: list[dict[str, Any]]
    wrapper: DenoiserWrapper  # the trained weights (raw)
    planning_wrapper: DenoiserWrapper  # what plans (EMA when ema_decay, else the same as wrapper)
    buffer_windows: int = 0


def _iteration_seed(seed: int, iteration: int, stream: int) -> int:
    return (int(seed) * 1_000_003 + int(iteration) * 7919 + stream * 104_729) % (2**62)


class _Finetune:
    """One run's objects (model, optimizer, buffer, planner); ``save``/``restore`` use STATE_FILE."""

    def __init__(self, cfg: FinetuneConfig, dist: distributed.Dist | None = None) -> None:
        self.cfg = cfg
        self.dist = dist if dist is not None else distributed.Dist()
        self.out = Path(cfg.out)
        self.device = self.dist.device
        self.task = load_task(cfg.task, cfg.overrides)
        spec = self.task.spec
        self.layout, self.dt = resolve_layout(spec)
        self.H = spec.planner.horizon
        self.returns_spec = ReturnSpec.from_config(cfg, spec.robot)
        self.returns_spec.row_rewards(torch.zeros((1, self.layout.dim)), self.layout)  # the fields exist
        env_cfg = copy.deepcopy(dict(spec.env))
        if cfg.randomize:
            env_cfg["randomization"] = {**dict(env_cfg.get("randomization") or {}), "enabled": True}
        try:
            robots.config_class(spec.robot).coerce(env_cfg)
        except DmpcError as exc:
            raise DmpcError(f"env: {exc}") from None
        self.env_cfg = env_cfg
        self.normalizer_fitted = True
        self._build_model()
        self.opt = torch.optim.AdamW([p for p in self.model.parameters() if p.requires_grad], lr=cfg.lr,
                                     weight_decay=cfg.weight_decay)
        self.cond_idx = self.layout.indices("state") if cfg.condition_first_state else None
        self.buffer = ReplayBuffer(self.H + 1, cfg.window_stride, cfg.buffer_size, self.layout.dim)
        if cfg.command_bins and "command" not in self.layout.names:
            raise DmpcError(f"command_bins: the {spec.robot} layout has no 'command' field to bin; set it to 0")
        self.data = [dataset_windows(p, self.H + 1, self.layout, self.returns_spec) for p in cfg.datasets]
        self.iteration = 0
        self.history: list[dict[str, Any]] = []
        self.env_steps_total = 0
        self.created_utc = utc_now()
        self.planner = self._build_planner()
        self.env_ids = self.dist.split(cfg.envs)  # this rank's envs (all of them in one process)
        self.envs = [robots.make(spec.robot, env_cfg) for _ in self.env_ids]
        self.phase_bar = 0  # the progress view's bar of the current phase (rollout / train)

    # -- setup --------------------------------------------------------------------------------
    def _build_model(self) -> None:
        cfg, D, L = self.cfg, self.layout.dim, self.H + 1
        if not cfg.from_scratch:
            assert cfg.checkpoint is not None
            try:
                loaded = load_checkpoint(cfg.checkpoint, self.device, weights="ema")
            except DmpcError as exc:
                raise DmpcError(f"checkpoint: {exc}") from None
            try:
                check_layout(loaded.layout, self.layout)
            except DmpcError as exc:
                raise DmpcError(f"checkpoint: {cfg.checkpoint}: {exc}") from None
            if loaded.horizon != self.H:
                raise DmpcError(f"planner.horizon: the checkpoint was trained with H = {loaded.horizon}, the task "
                                f"says {self.H}")
            self.model = loaded.wrapper.model.train()
            self.model.requires_grad_(True)
            normalizer = loaded.wrapper.normalizer
            self.scheduler = loaded.scheduler()
            self.prior_meta: dict[str, Any] = {"path": str(Path(cfg.checkpoint).resolve()),
                                               "step": loaded.step, "weights": loaded.weights}
        else:
            scheduler_cfg: dict[str, Any] | None = None
            if cfg.model is not None:
                name, kwargs = cfg.model, dict(cfg.model_kwargs)
            else:
                assert cfg.checkpoint is not None
                doc = read_metadata(cfg.checkpoint)
                try:
                    check_layout(Layout.from_dict(doc["layout"]), self.layout)
                except DmpcError as exc:
                    raise DmpcError(f"checkpoint: {cfg.checkpoint}: {exc}") from None
                name, kwargs = doc["model"]["name"], {**doc["model"]["kwargs"], **cfg.model_kwargs}
                scheduler_cfg = dict(doc["scheduler"])
            if cfg.checkpoint is not None and scheduler_cfg is None:
                scheduler_cfg = dict(read_metadata(cfg.checkpoint)["scheduler"])
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(cfg.seed)
                self.model = build_model(name, L, D, **kwargs).to(self.device).train()
            normalizer = Normalizer(torch.zeros(D), torch.ones(D)).to(self.device)
            self.normalizer_fitted = False
            if scheduler_cfg is not None:
                self.scheduler = scheduler_from_config(scheduler_cfg)
            else:
                self.scheduler = DDPMScheduler(self.task.spec.planner.steps, "cosine")
            self.prior_meta = {"path": None if cfg.checkpoint is None else str(Path(cfg.checkpoint).resolve()),
                               "from_scratch": True, "model": name}
        self.wrapper = DenoiserWrapper(self.model, normalizer).to(self.device)
        self.ema = None
        self.planning_wrapper = self.wrapper
        if cfg.ema_decay is not None:
            self.ema = copy.deepcopy(self.model).requires_grad_(False).eval()
            self.planning_wrapper = DenoiserWrapper(self.ema, self.wrapper.normalizer)

    def _build_planner(self) -> Any:
        loaded = LoadedCheckpoint(wrapper=self.planning_wrapper, layout=self.layout,
                                  scheduler_config=self.scheduler.to_config(), horizon=self.H, dt=self.dt, step=0,
                                  weights="ema" if self.ema is not None else "model", meta={},
                                  paths=checkpoint_paths(self.out))
        return build_planner(self.task, loaded)

    # -- one iteration ------------------------------------------------------------------------
    def run_iteration(self, view: ProgressView) -> dict[str, Any]:
        cfg, it = self.cfg, self.iteration
        t0 = time.perf_counter()
        seeds = [_iteration_seed(cfg.seed, it, 1) % (2**31) + i for i in self.env_ids]
        self.planning_wrapper.model.eval()
        view.reset(self.phase_bar, total=int(round(cfg.rollout_seconds / self.dt)), description="rollout")
        ro = rollout_planner(self.planner, self.task, self.envs, seconds=cfg.rollout_seconds, seeds=seeds,
                     planner_seed=(_iteration_seed(cfg.seed, it, 2) + 1_000_003 * self.dist.rank) % (2**31),
                     on_tick=lambda done, total: view.update(self.phase_bar, completed=done),
                     action_noise=cfg.action_noise,
                     noise_seed=(_iteration_seed(cfg.seed, it, 3) + 1_000_003 * self.dist.rank) % (2**31))
        ro = self._gather(ro)  # every rank's segments, in env order: the replay buffers agree
        if not self.normalizer_fitted:
            rows = [r for r, _ in ro.segments if len(r)]
            if rows:
                fitted = Normalizer.fit(torch.as_tensor(np.concatenate(rows)), "meanstd")
                self.wrapper.normalizer.offset.copy_(fitted.offset.to(self.device))
                self.wrapper.normalizer.scale.copy_(fitted.scale.to(self.device))
                self.normalizer_fitted = True
        new = cut_windows(*_segments_tensors(ro.segments, self.layout.dim), self.H + 1, cfg.window_stride,
                          self.returns_spec, self.layout)
        self.buffer.add(ro.segments, it)
        windows = self._in_range(self.buffer.windows(self.returns_spec, self.layout))
        t1 = time.perf_counter()
        view.reset(self.phase_bar, total=cfg.steps_per_iteration, description="train")
        loss = self._train(*self._weighted(windows), view)
        self.env_steps_total += ro.env_steps
        lengths = [len(r) for r, _ in ro.segments]
        entry = {
            "iteration": it + 1,
            "return_mean": float(new.returns.mean()) if new.num_windows else None,
            "return_max": float(new.returns.max()) if new.num_windows else None,
            "env_reward_per_step": ro.env_reward / max(ro.env_steps, 1),
            "episode_seconds_mean": float(np.mean(lengths)) * self.dt,
            "falls": ro.falls,
            "episodes": len(ro.segments),
            "fall_rate": ro.falls / max(len(ro.segments), 1),
            "env_steps": ro.env_steps,
            "env_steps_total": self.env_steps_total,
            "new_windows": new.num_windows,
            "new_windows_in_range": self._in_range(new).num_windows,
            "buffer_windows": windows.num_windows,
            "loss": loss,
            "plans": ro.plans,
            "nonfinite_plans": ro.nonfinite_plans,
            "rollout_s": round(t1 - t0, 3),
            "train_s": round(time.perf_counter() - t1, 3),
        }
        self.history.append(entry)
        self.iteration = it + 1
        return entry

    def _gather(self, ro: RolloutResult) -> RolloutResult:
        """The rollouts of every rank merged (env order; counts summed; wall time the slowest rank's)."""
        if not self.dist.active:
            return ro
        parts = self.dist.gather(ro)
        return RolloutResult(segments=[seg for p in parts for seg in p.segments],
                             env_steps=sum(p.env_steps for p in parts), env_reward=sum(p.env_reward for p in parts),
                             falls=sum(p.falls for p in parts), wall_s=max(p.wall_s for p in parts),
                             plans=sum(p.plans for p in parts), nonfinite_plans=sum(p.nonfinite_plans for p in parts))

    def _in_range(self, ws: WindowSet) -> WindowSet:
        return windows_in_range(ws, self.wrapper.normalizer, self.cfg.max_normalized)

    @functools.cached_property
    def _data_episode_advantage(self) -> list[WindowSet]:
        """The datasets' windows with their episode advantages: fixed windows and returns, so computed once."""
        return [episode_advantage(d, self.cfg.fall_penalty) for d in self.data]

    def _weighted(self, windows: WindowSet) -> tuple[WindowSet, list[WindowSet]]:
        """The replay windows and the datasets' with the returns the training weights are made of
        (advantages over their episode with ``episode_baseline``, over shared command cells with
        ``command_bins``, else as scored)."""
        if self.cfg.episode_baseline:
            return episode_advantage(windows, self.cfg.fall_penalty), self._data_episode_advantage
        if not self.cfg.command_bins:
            return windows, self.data
        buffer, *data = command_advantage([windows, *self.data], self.layout, self.cfg.command_bins)
        return buffer, data

    def _train(self, windows: WindowSet, datasets: list[WindowSet], view: ProgressView) -> float | None:
        cfg, dev = self.cfg, self.device
        n_ds = int(round(cfg.mix_ratio * cfg.batch_size)) if datasets else 0
        n_buf = cfg.batch_size - n_ds
        if windows.num_windows == 0:
            if not datasets:
                return None  # nothing to learn from yet (every rollout shorter than a window)
            n_ds, n_buf = cfg.batch_size, 0
        # the dataset share of a minibatch, split evenly among the datasets (the first ones take the remainder)
        k = len(datasets)
        n_each = [n_ds // k + (i < n_ds % k) for i in range(k)]
        gen = torch.Generator(device="cpu").manual_seed(_iteration_seed(cfg.seed, self.iteration, 3))
        noise_gen = torch.Generator(device=dev).manual_seed(_iteration_seed(cfg.seed, self.iteration, 4))
        params = [p for p in self.model.parameters() if p.requires_grad]
        shard = self.dist.shard(cfg.batch_size)  # this rank's rows of every minibatch (all in one process)
        self.model.train()
        total = 0.0
        for step in range(cfg.steps_per_iteration):
            parts, rets = [], []
            if n_buf:
                idx = torch.randint(0, windows.num_windows, (n_buf,), generator=gen)
                parts.append(windows.gather(idx))
                rets.append(windows.returns[idx])
            for data, n in zip(datasets, n_each, strict=True):
                if n:
                    idx = torch.randint(0, data.num_windows, (n,), generator=gen)
                    parts.append(data.gather(idx))
                    rets.append(data.returns[idx])
            batch = torch.cat(parts).to(dev)  # the whole minibatch on every rank, and its weights (top-K of all)
            w = reward_weights(torch.cat(rets), cfg.temperature, cfg.top_k).to(dev)
            k = self.scheduler.sample_training_steps(batch.shape[0], dev, noise_gen)  # x0_loss's order: k, noise
            noise = torch.randn(batch.shape, generator=noise_gen, device=dev,
                                dtype=torch.promote_types(batch.dtype, self.wrapper.dtype))
            loss = x0_loss(self.wrapper, self.scheduler, batch[shard], w[shard], cond_idx=self.cond_idx,
                           k=k[shard], noise=noise[shard])
            reduced = self.dist.optimizer_step(self.opt, loss, params, cfg.grad_clip)
            if self.ema is not None:
                ema_update(self.ema, self.model, float(cfg.ema_decay))  # type: ignore[arg-type]
            value = float(reduced[0])  # the loss of the whole minibatch
            if not math.isfinite(value):
                raise DmpcError(f"finetuning diverged at iteration {self.iteration + 1}, step {step}: loss is "
                                f"{value}; lower lr or raise temperature")
            total += value
            view.update(self.phase_bar, completed=step + 1)
        self.model.eval()
        return total / cfg.steps_per_iteration

    # -- persistence --------------------------------------------------------------------------
    def _doc(self, opt_info: dict[str, Any]) -> dict[str, Any]:
        return {"format": STATE_FORMAT, "format_version": STATE_VERSION, "iteration": self.iteration,
                "config": self.cfg.model_dump(mode="json"), "config_sha256": self.cfg.sha256(),
                "optimizer": opt_info, "history": self.history, "env_steps_total": self.env_steps_total,
                "normalizer_fitted": self.normalizer_fitted, "prior": self.prior_meta,
                "created_utc": self.created_utc, "saved_utc": utc_now()}

    def save(self) -> None:
        """Rank 0 writes; under DDP the ranks first check that they hold the same weights and buffer."""
        if self.dist.active:
            self.dist.check_same("the weights and the replay buffer", distributed.tensors_digest(
                [*self.model.state_dict().values(), *self.buffer.to_tensors().values()]))
        self.dist.on_main(self._write)

    def _write(self) -> None:
        tensors = state_tensors(self.model, "model")
        if self.ema is not None:
            tensors.update(state_tensors(self.ema, "ema"))
        tensors.update({f"normalizer.{k}": v for k, v in self.wrapper.normalizer.to_tensors().items()})
        opt_tensors, opt_info = run_state.optimizer_tensors(self.opt)
        tensors.update(opt_tensors)
        tensors.update(self.buffer.to_tensors())
        run_state.write_state(self.out / STATE_FILE, tensors, self._doc(opt_info), STATE_FORMAT)  # all or nothing
        last = self.history[-1] if self.history else {}
        meta = CheckpointMeta(layout=self.layout, horizon=self.H, dt=self.dt, step=self.iteration,
                              train_config=self.cfg.model_dump(mode="json"), train_config_sha256=self.cfg.sha256(),
                              dataset_path=", ".join(self.cfg.datasets) or None, created_utc=self.created_utc,
                              extra={"finetune": {"iterations": self.iteration, "prior": self.prior_meta,
                                                  "env_steps_total": self.env_steps_total,
                                                  "last_return_mean": last.get("return_mean")}})
        save_checkpoint(self.out, self.wrapper, self.scheduler, meta, ema=self.ema)
        write_returns(self.out, self.history)

    def restore(self) -> None:
        path = self.out / STATE_FILE
        tensors, doc = run_state.read_state(path, STATE_FORMAT, STATE_VERSION, "finetuning state")
        self.dist.check_same(f"the state read from {path} (is out on a shared file system?)",
                             str(doc.get("tensors_sha256")))
        run_state.check_same_config(doc, self.cfg.model_dump(mode="json"), self.cfg.sha256(), RESUME_FREE_FIELDS,
                                    path.parent, defaults=FinetuneConfig.json_defaults())
        try:
            self.model.load_state_dict(strip_prefix(tensors, "model"))
            if self.ema is not None:
                self.ema.load_state_dict(strip_prefix(tensors, "ema"))
            norm = strip_prefix(tensors, "normalizer")
            self.wrapper.normalizer.offset.copy_(norm["offset"])
            self.wrapper.normalizer.scale.copy_(norm["scale"])
            run_state.load_optimizer(self.opt, tensors, doc["optimizer"])
            self.buffer.load_tensors(tensors)
        except (RuntimeError, KeyError, ValueError) as exc:
            raise DmpcError(f"resume: {path} does not fit this model ({exc})") from None
        self.iteration = int(doc["iteration"])
        self.history = list(doc.get("history", []))
        self.env_steps_total = int(doc.get("env_steps_total", 0))
        self.normalizer_fitted = bool(doc.get("normalizer_fitted", True))
        self.created_utc = doc.get("created_utc", self.created_utc)

    def close(self) -> None:
        for env in self.envs:
            env.close()


def _segments_tensors(segments: list[tuple[np.ndarray, bool]], dim: int) -> tuple[torch.Tensor, torch.Tensor,
                                                                                 torch.Tensor]:
    kept = [(r, f) for r, f in segments if len(r)]
    rows = torch.as_tensor(np.concatenate([r for r, _ in kept]) if kept else np.zeros((0, dim), np.float32))
    return (rows, torch.tensor([len(r) for r, _ in kept], dtype=torch.long),
            torch.tensor([bool(f) for _, f in kept], dtype=torch.bool))


def write_returns(out: Path, history: list[dict[str, Any]]) -> None:
    """``returns.json`` (the per-iteration history) and ``returns.png`` (the return curve), atomically."""
    atomic_write_bytes(out / RETURNS_FILE, (json.dumps(history, indent=1, allow_nan=False) + "\n").encode())
    if not history:
        return
    import io

    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    it = [h["iteration"] for h in history]
    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=100)
    ret = [np.nan if h["return_mean"] is None else h["return_mean"] for h in history]
    ax.plot(it, ret, "o-", label="mean realized return R_r of the new windows")
    ax.plot(it, [h["env_reward_per_step"] for h in history], "s--", label="env reward per step")
    ax.set_xlabel("iteration")
    ax.set_ylabel("return")
    ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
    ax2 = ax.twinx()
    ax2.bar(it, [h["fall_rate"] for h in history], alpha=0.2, color="tab:red", label="fall rate")
    ax2.set_ylim(0, 1)
    ax2.set_ylabel("fall rate")
    lines = ax.get_legend_handles_labels()
    bars = ax2.get_legend_handles_labels()
    ax.legend(lines[0] + bars[0], lines[1] + bars[1], fontsize=7, loc="lower right")
    ax.set_title("dmpc finetune: return curve")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    atomic_write_bytes(out / PLOT_FILE, buf.getvalue())


# ----------------------------------------------------------------------------------------------
# entry point


def _report(view: ProgressView, bar: int, history: list[dict[str, Any]]) -> None:
    """The iteration bar's return curve and one line per finished iteration."""
    h = history[-1]
    curve = sparkline([e["return_mean"] for e in history])
    ret = "n/a" if h["return_mean"] is None else f"{h['return_mean']:.3f}"
    view.update(bar, completed=h["iteration"], info=f"return {ret}  falls {h['falls']}/{h['episodes']}  curve {curve}")
    loss = "n/a" if h["loss"] is None else f"{h['loss']:.4f}"
    view.print(f"iteration {h['iteration']}: return {ret}, env reward/step {h['env_reward_per_step']:.3f}, "
               f"falls {h['falls']}/{h['episodes']}, loss {loss}, {h['env_steps']} env steps, "
               f"{h['rollout_s'] + h['train_s']:.1f} s")


def finetune(cfg: FinetuneConfig | dict[str, Any]) -> FinetuneResult:
    """Run (or resume) the finetuning ``cfg`` describes; see the module docstring."""
    if isinstance(cfg, dict):
        cfg = FinetuneConfig(**cfg)
    if not isinstance(cfg, FinetuneConfig):
        raise DmpcError("finetune: cfg must be a FinetuneConfig")
    if cfg.resume and not (Path(cfg.out) / STATE_FILE).is_file():
        raise DmpcError(f"resume: no saved run to resume: {Path(cfg.out) / STATE_FILE} not found")
    dist = distributed.context(cfg.device)  # torchrun's world (one process outside it); nothing joined yet
    dist.check_batch(cfg.batch_size, cfg.envs, "envs (each process rolls out at least one)")
    run = _Finetune(cfg, dist)
    try:
        with dist.connect("dmpc finetune"):
            dist.on_main(lambda: run_state.prepare_run_folder(
                Path(cfg.out), state_file=STATE_FILE, owned=OWNED_FILES, resume=cfg.resume, overwrite=cfg.overwrite,
                what="finetuning run"))
            if cfg.resume:
                run.restore()
            with ProgressView(cfg.progress and dist.is_main()) as view:
                bar = view.add("finetune", total=cfg.iterations, completed=run.iteration)
                run.phase_bar = view.add("rollout", total=1)
                if run.iteration >= cfg.iterations:
                    run.save()  # nothing left to do; make sure the outputs reflect the state
                while run.iteration < cfg.iterations:
                    run.run_iteration(view)
                    run.save()
                    _report(view, bar, run.history)
    finally:
        run.close()
    return FinetuneResult(path=Path(cfg.out), iteration=run.iteration, history=run.history, wrapper=run.wrapper,
                          planning_wrapper=run.planning_wrapper, buffer_windows=run.buffer.num_windows)


__all__ = [
    "RESUME_FREE_FIELDS",
    "FinetuneConfig",
    "FinetuneResult",
    "ReplayBuffer",
    "ReturnSpec",
    "WindowSet",
    "command_advantage",
    "episode_advantage",
    "cut_windows",
    "dataset_windows",
    "finetune",
    "reward_weights",
    "rollout_planner",
    "windows_in_range",
    "write_returns",
]
