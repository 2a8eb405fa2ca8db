"""Resumable runs: the output folder, and the one state file a resumed run reads.

A run (``dmpc train``, ``dmpc finetune``) keeps everything it needs to continue in one safetensors
file: tensors (weights, EMA, optimizer moments, RNG, buffers) plus a JSON document in its header
(step, config and its sha256, history). :func:`write_state` stores the sha256 of the tensors in
that document and :func:`read_state` checks it, so flipped bytes are refused instead of resumed.
The file is replaced atomically, so a kill at any moment leaves the previous save.

    prepare_run_folder(out, state_file="train_state.safetensors", owned=[...], resume=False, overwrite=False)
    write_state(out / "train_state.safetensors", tensors, doc, fmt="dmpc-train-state")
    tensors, doc = read_state(out / "train_state.safetensors", "dmpc-train-state", 1, "training state")
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from dmpc.errors import DmpcError
from dmpc.io.checkpoint import safetensors_metadata, strip_prefix
from dmpc.io.files import atomic_write_bytes, clean_stale_tmp, disk_errors, ensure_dir


def tensors_sha256(tensors: dict[str, torch.Tensor]) -> str:
    """sha256 over every tensor's name, dtype, shape and bytes, in sorted name order."""
    h = hashlib.sha256()
    for name in sorted(tensors):
        t = tensors[name].detach().to("cpu").contiguous()
        h.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def write_state(path: Path, tensors: dict[str, torch.Tensor], doc: dict[str, Any], fmt: str) -> None:
    """Write ``tensors`` with ``doc`` (JSON, plus the tensors' sha256) in the header, atomically."""
    doc = {**doc, "tensors_sha256": tensors_sha256(tensors)}
    blob = st_save(tensors, metadata={"format": fmt, "json": json.dumps(doc, allow_nan=False)})
    atomic_write_bytes(path, blob)


def read_state(path: Path, fmt: str, version: int, what: str) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """A run's saved tensors and document, checked to be ``fmt`` at ``version`` and intact.

    ``what`` ("training state", ...) names the file in the one-line errors.
    """
    if not path.is_file():
        raise DmpcError(f"resume: no saved run to resume: {path} not found")
    try:
        with disk_errors(path):
            blob = path.read_bytes()
        tensors = st_load(blob)
        header = safetensors_metadata(blob)
        doc = json.loads(header["json"])
    except (SafetensorError, KeyError, ValueError) as exc:
        raise DmpcError(f"resume: {path} is not a readable {what} ({exc})") from None
    if header.get("format") != fmt or doc.get("format_version") != version:
        raise DmpcError(f"resume: {path} is not a dmpc {what} of version {version}")
    expected = doc.get("tensors_sha256")
    if expected is not None and tensors_sha256(tensors) != expected:
        raise DmpcError(f"resume: {path}: its tensors do not match the sha256 recorded in it (corrupt or "
                        f"edited); start afresh with overwrite, or restore the file")
    return tensors, doc


def prepare_run_folder(out: Path, *, state_file: str, owned: Iterable[str], resume: bool, overwrite: bool,
                       what: str, markers: Iterable[str] = ()) -> None:
    """Make ``out`` ready: refuse to overwrite a run unless asked; on overwrite remove the old run's files.

    ``owned`` are the file names the run writes (the state file among them); ``out`` holds a run when
    the state file or one of ``markers`` exists there. Stale temporary files of interrupted saves are
    removed.
    """
    if resume and overwrite:
        raise DmpcError("resume and overwrite exclude each other: resume continues the run in out, "
                        "overwrite starts it afresh")
    ensure_dir(out)
    clean_stale_tmp(out)
    if resume and not (out / state_file).is_file():
        raise DmpcError(f"resume: no saved run to resume: {out / state_file} not found")
    if not resume and any((out / name).exists() for name in (state_file, *markers)):
        if not overwrite:
            raise DmpcError(f"out: {out} already holds a {what}; pass resume=True to continue it "
                            "or overwrite=True to start afresh")
        with disk_errors(out):
            for name in owned:  # a kill before the first save must not leave the old run to be resumed
                (out / name).unlink(missing_ok=True)


def check_same_config(doc: dict[str, Any], config: dict[str, Any], sha256: str, free: Iterable[str],
                      folder: Path, defaults: Mapping[str, Any] | None = None) -> None:
    """Refuse to resume when the config differs from the saved one outside the ``free`` fields.

    ``defaults`` (JSON values): a field the saved config lacks (a version that did not have it yet)
    counts as saved at its default, so adding a field does not orphan the runs saved before it.
    """
    if doc.get("config_sha256") == sha256:
        return
    saved = {**dict(defaults or {}), **doc.get("config", {})}
    free = set(free)
    diff = [k for k in config if k not in free and saved.get(k) != config[k]]
    if not diff and saved.keys() >= config.keys():
        return
    detail = ", ".join(f"{k} ({saved.get(k)!r} saved, {config[k]!r} now)" for k in diff) or "config hash"
    raise DmpcError(f"resume: the config differs from the saved run in {folder}: {detail}")


def optimizer_tensors(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """An optimizer's state as ``opt.<param>.<name>`` tensors plus a JSON-able rest (groups, scalars)."""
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


def load_optimizer(opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], info: dict[str, Any]) -> None:
    """The inverse of :func:`optimizer_tensors`."""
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
