"""Reward-model files: ``reward_model.safetensors`` + ``reward_model.json``; loading never unpickles.

The folder written by ``dmpc train-reward`` holds ``reward_model.safetensors`` (tensors ``model.*``,
``normalizer.offset``, ``normalizer.scale``, ``label.mean``, ``label.std``) and ``reward_model.json``
(format ``dmpc-reward-model``: the network spec, layout, H, dt, label, normalizers, scheduler, held-out
error, training config, dataset path + sha256, the weights' sha256). Both are written atomically
(weights first). Format version 2; version 1 (the shipped reward models) names the net's L ``horizon``
in its spec instead of ``length`` and is read as well.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import save as st_save

from dmpc.assets import REWARD_MODELS
from dmpc.device import resolve_device
from dmpc.diffusion.normalizer import Normalizer
from dmpc.diffusion.schedulers import Scheduler, scheduler_from_config
from dmpc.errors import DmpcError
from dmpc.io.checkpoint import (
    CheckpointPaths,
    checkpoint_paths,
    model_doc,
    read_format_json,
    read_weights,
    state_tensors,
    strip_prefix,
    write_pair,
)
from dmpc.io.files import user_path, utc_now
from dmpc.layout import Layout
from dmpc.models.reward_net import RewardModel, RewardNet

FORMAT = "dmpc-reward-model"
FORMAT_VERSION = 2  # 2: the net's spec says length (L), 1 said horizon (see dmpc.io.checkpoint)
FILE_STEM = "reward_model"
#: Where the shipped reward models live; a term's ``checkpoint: NAME`` falls back to ``SHIPPED_DIR / NAME``.
SHIPPED_DIR = REWARD_MODELS


def resolve_reward_model_path(ref: str | Path) -> Path:
    """Where ``ref`` is: as written (absolute, or relative to the working directory), else a shipped model
    ``SHIPPED_DIR / ref`` (so ``checkpoint: base_height`` finds ``dmpc/assets/reward_models/base_height``)."""
    p = user_path(ref, "reward model")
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

    def scheduler(self) -> Scheduler:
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
    m = model_doc(doc, paths.meta, "reward-model")
    try:
        label = str(doc["label"]["name"])
    except (KeyError, TypeError) as exc:
        raise DmpcError(f"{paths.meta}: malformed reward-model metadata ({type(exc).__name__}: {exc})") from None
    cond = doc.get("condition_first_state", False)
    layout, horizon, dt, sched_cfg = m.layout, m.horizon, m.dt, m.scheduler
    scheduler = scheduler_from_config(sched_cfg)
    tensors = read_weights(paths, m.weights_sha256, FORMAT, "reward model")
    try:
        net = RewardNet(m.length, m.dim, **m.kwargs)
        net.load_state_dict(strip_prefix(tensors, "model"), strict=True)
        norm = Normalizer.from_tensors(strip_prefix(tensors, "normalizer"), m.normalizer)
        mean, std = float(tensors["label.mean"]), float(tensors["label.std"])
    except (RuntimeError, KeyError, TypeError) as exc:
        first = " ".join(str(exc).strip().splitlines()[:2])
        raise DmpcError(f"{paths.weights}: weights do not fit the recorded reward net: {first}") from None
    cond_idx = layout.indices("state") if cond else None
    model = RewardModel(net, norm, mean, std, scheduler.num_train_steps, cond_idx).to(dev).eval()
    model.requires_grad_(False)
    return LoadedRewardModel(model=model, layout=layout, horizon=horizon, dt=dt, label=label,
                             scheduler_config=sched_cfg, metrics=dict(doc.get("metrics", {})), meta=doc, paths=paths)


def save_reward_model(path: str | Path, model: RewardModel, layout: Layout,
                      scheduler: Scheduler, *, horizon: int, dt: float, label: str,
                      metrics: dict[str, Any], extra: dict[str, Any] | None = None, units: str = "",
                      description: str = "") -> CheckpointPaths:
    """Write ``model`` as ``<path>/reward_model.{safetensors,json}`` (``path`` a folder) or ``<stem>.*``.

    ``label``, ``units`` and ``description`` say what the model predicts (higher is better).
    """
    p = Path(path)
    paths = checkpoint_paths(p / FILE_STEM if (p.is_dir() or not p.suffix) else p)
    if model.length != horizon + 1 or model.dim != layout.dim:
        raise DmpcError(f"save_reward_model: the net reads {model.length} x {model.dim}, the layout and horizon "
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
        "label": {"name": label, "units": units, "description": description,
                  "higher_is_better": True, "mean": float(model.label_mean), "std": float(model.label_std)},
        "normalizer": {**norm.to_config(), "offset": norm.offset.detach().cpu().tolist(),
                       "scale": norm.scale.detach().cpu().tolist()},
        "scheduler": scheduler.to_config(),
        "condition_first_state": model.cond_idx is not None,
        "metrics": metrics,
        **(extra or {}),
    }
    write_pair(paths, blob, doc, "save_reward_model", indent=1)
    return paths




__all__ = ["FILE_STEM", "FORMAT", "SHIPPED_DIR", "LoadedRewardModel", "load_reward_model", "read_reward_metadata",
           "resolve_reward_model_path", "save_reward_model"]
