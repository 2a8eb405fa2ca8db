"""Checkpoints: safetensors weights plus a JSON description; loading never unpickles anything.

A checkpoint is two files side by side::

    <name>.safetensors   tensors "model.*" (raw weights), "ema.*" (EMA weights, optional),
                         "normalizer.offset", "normalizer.scale"
    <name>.json          everything else (see below), including the sha256 of the .safetensors file

``path`` may name either file, the common stem (``ckpt/go2`` -> ``ckpt/go2.json`` +
``ckpt/go2.safetensors``) or a folder, which then holds ``checkpoint.json`` +
``checkpoint.safetensors`` (this is what ``dmpc train`` writes into its ``out`` folder); when
reading, a folder without ``checkpoint.json`` but with exactly one ``<name>.json`` +
``<name>.safetensors`` pair means that pair.

The JSON (``format: "dmpc-checkpoint"``, ``format_version: 2``) records: how to rebuild the model
(``model``: name, trajectory length L as ``length``, dim and every constructor argument), the layout
(``Layout.to_dict()``), the planner horizon H (the model sees H + 1 steps) and control period dt,
the normalizer (mode and stats, also as tensors), the scheduler config (``Scheduler.to_config()``:
class, K, beta schedule), the training step, config and its sha256, the dataset path and its
file's sha256, and UTC timestamps. No git information is stored.

Version 1 (the shipped assets, older runs) differs only in the model's key for L: ``model.horizon``
(which meant L = H + 1 there, not H); readers take ``model.length`` or, failing that, that key.
The top-level ``horizon`` (H) and ``trajectory_length`` (L) mean the same in both versions.

Both files are written to a temporary name and moved into place with ``os.replace``, weights first,
so a reader never sees a half-written file; a JSON whose weights hash does not match is refused.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import torch
from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save
from torch import nn

from dmpc.device import resolve_device
from dmpc.diffusion.denoiser import DenoiserWrapper
from dmpc.diffusion.normalizer import Normalizer
from dmpc.diffusion.schedulers import Scheduler, scheduler_from_config
from dmpc.errors import DmpcError
from dmpc.io.files import atomic_write_bytes, utc_now
from dmpc.layout import Layout
from dmpc.models import build_model

FORMAT = "dmpc-checkpoint"
FORMAT_VERSION = 2  # 2: the build spec says length (L), 1 said horizon for it
FOLDER_STEM = "checkpoint"
_SUFFIXES = (".safetensors", ".json")


# -- safetensors helpers (checkpoints, reward models, resumable state) --------------------------------
def state_tensors(module: nn.Module, prefix: str) -> dict[str, torch.Tensor]:
    """The module's state dict as contiguous CPU tensors named ``prefix.<key>`` (ready for safetensors)."""
    return {f"{prefix}.{k}": v.detach().to("cpu", copy=True).contiguous() for k, v in module.state_dict().items()}


def safetensors_metadata(blob: bytes) -> dict[str, str]:
    """The ``__metadata__`` of a safetensors file's header (8-byte little-endian length, then JSON)."""
    if len(blob) < 8:
        raise ValueError("file too short for a safetensors header")
    n = int.from_bytes(blob[:8], "little")
    if n > len(blob) - 8:
        raise ValueError("safetensors header length exceeds the file")
    header = json.loads(blob[8:8 + n].decode("utf-8"))
    meta = header.get("__metadata__", {}) if isinstance(header, dict) else {}
    return dict(meta) if isinstance(meta, dict) else {}


def strip_prefix(tensors: dict[str, torch.Tensor], prefix: str) -> dict[str, torch.Tensor]:
    p = prefix + "."
    return {k[len(p):]: v for k, v in tensors.items() if k.startswith(p)}


# -- paths ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CheckpointPaths:
    weights: Path
    meta: Path


def checkpoint_paths(path: str | Path) -> CheckpointPaths:
    """The (weights, meta) files that ``path`` (a folder, a stem, or either file) stands for."""
    p = Path(path)
    if p.is_dir():
        if not (p / f"{FOLDER_STEM}.json").exists():  # a folder holding one other <name>.json + .safetensors pair
            pairs = [j for j in sorted(p.glob("*.json")) if j.with_suffix(".safetensors").is_file()]
            if len(pairs) == 1:
                return CheckpointPaths(pairs[0].with_suffix(".safetensors"), pairs[0])
        return CheckpointPaths(p / f"{FOLDER_STEM}.safetensors", p / f"{FOLDER_STEM}.json")
    name = p.name
    for suffix in _SUFFIXES:
        if name.endswith(suffix) and len(name) > len(suffix):
            name = name[: -len(suffix)]
            break
    return CheckpointPaths(p.with_name(name + ".safetensors"), p.with_name(name + ".json"))


# -- metadata ------------------------------------------------------------------------------------
@dataclass
class CheckpointMeta:
    """What a checkpoint records besides the weights.

    ``horizon`` is the planner's H (steps after the current one); the model sees H + 1 steps.
    """

    layout: Layout
    horizon: int
    dt: float
    step: int = 0
    train_config: dict[str, Any] | None = None
    train_config_sha256: str | None = None
    dataset_path: str | None = None
    dataset_sha256: str | None = None
    created_utc: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)


SchedulerLike = Scheduler | dict[str, Any]


def _scheduler_config(scheduler: SchedulerLike) -> dict[str, Any]:
    cfg = dict(scheduler) if isinstance(scheduler, dict) else scheduler.to_config()
    scheduler_from_config(cfg)  # must be rebuildable
    return cfg


def save_checkpoint(
    path: str | Path,
    wrapper: DenoiserWrapper,
    scheduler: SchedulerLike,
    meta: CheckpointMeta,
    *,
    ema: nn.Module | None = None,
    include_raw: bool = True,
) -> CheckpointPaths:
    """Write ``wrapper`` (model + normalizer), the optional EMA copy of its model and ``meta``.

    ``scheduler``: the training scheduler or its ``to_config()`` dict. ``include_raw=False`` keeps
    only the EMA weights (a smaller file to ship); at least one set of weights is always written.
    Returns the two paths written.
    """
    model = wrapper.model
    spec = getattr(model, "build_spec", None)
    if not isinstance(spec, dict):
        raise DmpcError("save_checkpoint: the model was not built by dmpc.models.build_model, "
                        "so the checkpoint could not say how to rebuild it")
    if wrapper.dim != meta.layout.dim:
        raise DmpcError(f"save_checkpoint: the model has width {wrapper.dim} but the layout has {meta.layout.dim}")
    if wrapper.length != meta.horizon + 1:
        raise DmpcError(f"save_checkpoint: the model sees {wrapper.length} steps but horizon H={meta.horizon} "
                        f"needs H + 1 = {meta.horizon + 1}")
    if ema is None and not include_raw:
        raise DmpcError("save_checkpoint: include_raw=False needs EMA weights")
    sched_cfg = _scheduler_config(scheduler)
    paths = checkpoint_paths(path)

    tensors: dict[str, torch.Tensor] = {}
    if include_raw:
        tensors.update(state_tensors(model, "model"))
    if ema is not None:
        tensors.update(state_tensors(ema, "ema"))
    tensors.update({f"normalizer.{k}": v for k, v in wrapper.normalizer.to_tensors().items()})
    blob = st_save(tensors, metadata={"format": FORMAT, "format_version": str(FORMAT_VERSION)})

    norm = wrapper.normalizer
    doc = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "created_utc": meta.created_utc or utc_now(),
        "saved_utc": utc_now(),
        "weights_file": paths.weights.name,
        "weights_sha256": hashlib.sha256(blob).hexdigest(),
        "weights": {"model": include_raw, "ema": ema is not None},
        "model": spec,
        "num_parameters": sum(p.numel() for p in model.parameters()),
        "layout": meta.layout.to_dict(),
        "horizon": int(meta.horizon),
        "trajectory_length": int(meta.horizon) + 1,
        "dt": float(meta.dt),
        "normalizer": {**norm.to_config(), "offset": norm.offset.detach().cpu().tolist(),
                       "scale": norm.scale.detach().cpu().tolist()},
        "scheduler": sched_cfg,
        "training": {
            "step": int(meta.step),
            "config": meta.train_config,
            "config_sha256": meta.train_config_sha256,
            "dataset": {"path": meta.dataset_path, "sha256": meta.dataset_sha256},
        },
        "extra": meta.extra,
    }
    write_pair(paths, blob, doc, "save_checkpoint")
    return paths


def write_pair(paths: CheckpointPaths, blob: bytes, doc: dict[str, Any], what: str, indent: int = 2) -> None:
    """Write a safetensors ``blob`` and its JSON ``doc`` side by side, atomically, weights first."""
    try:
        text = json.dumps(doc, indent=indent, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise DmpcError(f"{what}: metadata is not JSON-serializable: {exc}") from None
    atomic_write_bytes(paths.weights, blob)
    atomic_write_bytes(paths.meta, (text + "\n").encode())


# -- loading -------------------------------------------------------------------------------------
@dataclass
class LoadedCheckpoint:
    """A loaded checkpoint; ``wrapper`` is in eval mode on the requested device."""

    wrapper: DenoiserWrapper
    layout: Layout
    scheduler_config: dict[str, Any]
    horizon: int
    dt: float
    step: int
    weights: Literal["ema", "model"]
    meta: dict[str, Any]
    paths: CheckpointPaths

    def scheduler(self) -> Scheduler:
        """The training scheduler, rebuilt from its config."""
        return scheduler_from_config(self.scheduler_config)


def read_format_json(path: str | Path, fmt: str, max_version: int, what: str) -> dict[str, Any]:
    """The JSON beside a safetensors file, checked to carry ``"format": fmt`` and a version this dmpc
    reads (1..``max_version``); ``what`` names the kind of file in errors ("checkpoint", ...)."""
    paths = checkpoint_paths(path)
    if not paths.meta.is_file():
        raise DmpcError(f"{what} file not found: {paths.meta}")
    try:
        doc = json.loads(paths.meta.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise DmpcError(f"{paths.meta}: not a dmpc {what} (not valid JSON)") from None
    found = doc.get("format") if isinstance(doc, dict) else None
    if found != fmt:
        hint = " (it is a diffusion checkpoint)" if found == FORMAT else ""
        raise DmpcError(f"{paths.meta}: not a dmpc {what} (format {found!r}, expected '{fmt}'){hint}")
    version = doc.get("format_version")
    if not isinstance(version, int) or version < 1:
        raise DmpcError(f"{paths.meta}: bad format_version {version!r}")
    if version > max_version:
        raise DmpcError(f"{paths.meta}: written by a newer dmpc (format version {version}; "
                        f"this dmpc reads up to {max_version})")
    return doc


def read_metadata(path: str | Path) -> dict[str, Any]:
    """The checkpoint's JSON, checked to be ours and of a readable version (weights not read)."""
    return read_format_json(path, FORMAT, FORMAT_VERSION, "checkpoint")


def read_state_file(path: Path, fmt: str, version: int, what: str) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """A resumable run's state: safetensors tensors plus the JSON document in its header, checked to be
    ``fmt`` at ``version``; ``what`` ("training state", ...) names it in the one-line errors."""
    if not path.is_file():
        raise DmpcError(f"resume: no saved run to resume: {path} not found")
    try:
        blob = path.read_bytes()
        tensors = st_load(blob)
        header = safetensors_metadata(blob)
        doc = json.loads(header["json"])
    except (SafetensorError, KeyError, ValueError, OSError) as exc:
        raise DmpcError(f"resume: {path} is not a readable {what} ({exc})") from None
    if header.get("format") != fmt or doc.get("format_version") != version:
        raise DmpcError(f"resume: {path} is not a dmpc {what} of version {version}")
    return tensors, doc


def read_weights(paths: CheckpointPaths, expected_sha256: str | None, fmt: str = FORMAT,
                 what: str = "checkpoint") -> dict[str, torch.Tensor]:
    """The safetensors file's tensors (on CPU), checked against the recorded sha256 and the header's
    ``format`` (``fmt``; ``what`` names the kind of file in errors)."""
    if not paths.weights.is_file():
        raise DmpcError(f"{what} file not found: {paths.weights}")
    blob = paths.weights.read_bytes()
    if expected_sha256 is not None and hashlib.sha256(blob).hexdigest() != expected_sha256:
        raise DmpcError(f"{paths.weights}: contents do not match the sha256 in {paths.meta.name} "
                        "(corrupt, replaced, or the save was interrupted)")
    try:
        tensors = st_load(blob)
        header = safetensors_metadata(blob)
    except (SafetensorError, ValueError, RuntimeError) as exc:
        raise DmpcError(f"{paths.weights}: not a readable safetensors file ({exc})") from None
    if header.get("format") != fmt:
        raise DmpcError(f"{paths.weights}: not a dmpc {what}'s weights (no format '{fmt}' in the header)")
    return tensors


@dataclass(frozen=True)
class ModelDoc:
    """What every model file's JSON says about the network: how to build it and what it reads."""

    name: str
    length: int  # L = H + 1 rows the network reads
    dim: int  # W, the row width
    kwargs: dict[str, Any]
    layout: Layout
    horizon: int  # H
    dt: float
    scheduler: dict[str, Any]
    normalizer: dict[str, Any]
    weights_sha256: str


def spec_length(spec: dict[str, Any]) -> int:
    """L from a model's build spec: ``length`` (format version 2), else the version-1 key ``horizon``."""
    return int(spec["length"] if "length" in spec or "horizon" not in spec else spec["horizon"])


def model_doc(doc: dict[str, Any], where: Path, what: str) -> ModelDoc:
    """The :class:`ModelDoc` of a checkpoint's or reward model's JSON ``doc`` (``what`` names it in errors)."""
    try:
        spec = doc["model"]
        out = ModelDoc(name=str(spec.get("name", "")), length=spec_length(spec), dim=int(spec["dim"]),
                       kwargs=dict(spec["kwargs"]), layout=Layout.from_dict(doc["layout"]),
                       horizon=int(doc["horizon"]), dt=float(doc["dt"]), scheduler=dict(doc["scheduler"]),
                       normalizer=dict(doc["normalizer"]), weights_sha256=str(doc["weights_sha256"]))
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise DmpcError(f"{where}: malformed {what} metadata ({type(exc).__name__}: {exc})") from None
    if out.length != out.horizon + 1 or out.dim != out.layout.dim:
        raise DmpcError(f"{where}: the network ({out.length} x {out.dim}) does not fit horizon {out.horizon} + 1 "
                        f"and layout width {out.layout.dim}")
    scheduler_from_config(out.scheduler)
    return out


def load_checkpoint(
    path: str | Path,
    device: str | torch.device = "auto",
    *,
    weights: Literal["ema", "model"] = "ema",
) -> LoadedCheckpoint:
    """Load a checkpoint: the model with EMA weights (``weights="model"``: the raw ones) on ``device``.

    If the checkpoint holds no EMA weights the raw ones are used (``LoadedCheckpoint.weights`` says
    which). Missing files, foreign or corrupt files and mismatched tensors raise :class:`DmpcError`.
    """
    if weights not in ("ema", "model"):
        raise DmpcError(f"load_checkpoint: weights must be 'ema' or 'model', got {weights!r}")
    dev = resolve_device(device)
    paths = checkpoint_paths(path)
    doc = read_metadata(path)
    m = model_doc(doc, paths.meta, "checkpoint")
    try:
        step = int(doc.get("training", {}).get("step", 0))
    except (TypeError, ValueError, AttributeError) as exc:
        raise DmpcError(f"{paths.meta}: malformed checkpoint metadata ({type(exc).__name__}: {exc})") from None
    tensors = read_weights(paths, m.weights_sha256)
    name = m.name
    model = build_model(name, m.length, m.dim, **m.kwargs)
    chosen: Literal["ema", "model"] = weights
    state = strip_prefix(tensors, chosen)
    if not state and chosen == "ema":
        chosen, state = "model", strip_prefix(tensors, "model")
    if not state:
        raise DmpcError(f"{paths.weights}: holds no '{weights}' weights")
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()
        raise DmpcError(f"{paths.weights}: weights do not fit model '{name}': "
                        f"{' '.join(s.strip() for s in first[:3])}") from None
    norm = Normalizer.from_tensors(strip_prefix(tensors, "normalizer"), m.normalizer)
    wrapper = DenoiserWrapper(model, norm).to(dev).eval()
    return LoadedCheckpoint(wrapper=wrapper, layout=m.layout, scheduler_config=m.scheduler, horizon=m.horizon,
                            dt=m.dt, step=step, weights=chosen, meta=doc, paths=paths)


# -- layout compatibility ------------------------------------------------------------------------
def layout_differences(a: Layout, b: Layout, names: tuple[str, str] = ("checkpoint", "task")) -> list[str]:
    """Human-readable differences between layouts ``a`` and ``b`` (empty when they are equal)."""
    na, nb = names
    fa = {f.name: f for f in a.fields}
    fb = {f.name: f for f in b.fields}
    out: list[str] = []
    for f in a.fields:
        if f.name not in fb:
            out.append(f"field '{f.name}' only in the {na}")
    for f in b.fields:
        if f.name not in fa:
            out.append(f"field '{f.name}' only in the {nb}")
    for f in a.fields:
        g = fb.get(f.name)
        if g is None:
            continue
        if f.width != g.width:
            out.append(f"field '{f.name}' width {f.width} ({na}) vs {g.width} ({nb})")
        if f.kind != g.kind:
            out.append(f"field '{f.name}' kind {f.kind} ({na}) vs {g.kind} ({nb})")
        if f.elements != g.elements and f.width == g.width:
            if f.elements is None or g.elements is None:
                out.append(f"field '{f.name}' element names {'missing' if f.elements is None else 'present'} "
                           f"in the {na}, {'missing' if g.elements is None else 'present'} in the {nb}")
            else:
                diff = [i for i, (x, y) in enumerate(zip(f.elements, g.elements, strict=True)) if x != y]
                i = diff[0]
                out.append(f"field '{f.name}' element {i} is '{f.elements[i]}' ({na}) vs '{g.elements[i]}' ({nb})"
                           + (f" and {len(diff) - 1} more" if len(diff) > 1 else ""))
    common_a = [n for n in a.names if n in fb]
    common_b = [n for n in b.names if n in fa]
    if common_a != common_b:
        out.append(f"field order differs ({na}: {', '.join(common_a)}; {nb}: {', '.join(common_b)})")
    return out


def check_layout(ckpt_layout: Layout, task_layout: Layout) -> None:
    """Raise DmpcError naming every difference unless the checkpoint's layout equals the task's."""
    diffs = layout_differences(ckpt_layout, task_layout)
    if diffs:
        raise DmpcError("checkpoint layout does not match the task's: " + "; ".join(diffs))


__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "CheckpointMeta",
    "CheckpointPaths",
    "LoadedCheckpoint",
    "check_layout",
    "checkpoint_paths",
    "layout_differences",
    "load_checkpoint",
    "read_metadata",
    "resolve_device",
    "save_checkpoint",
]
