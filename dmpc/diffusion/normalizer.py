"""Per-column affine normalizer between physical units and the diffusion model's space.

    physical = offset + scale * normalized        (per column of the per-step vector, shape (D,))

``meanstd``: offset = mean, scale = std (normalized data has zero mean, unit variance).
``minmax``:  offset = (max + min) / 2, scale = (max - min) / 2 (normalized data lies in [-1, 1]).
A column whose spread is below ``eps`` (a constant in the data) gets scale 1, so it is shifted
but never blown up.

Because the map is affine and diagonal, a covariance Sigma (times I) in normalized space is the
diagonal covariance ``scale**2 * Sigma`` in physical units; reward guidance relies on this.

Serialization: ``to_tensors()`` (a dict of tensors, e.g. for safetensors) plus ``to_config()``
(JSON-able); ``Normalizer.from_tensors(tensors, config)`` restores it.
"""

from __future__ import annotations

import json
from typing import Any, Literal

import torch
from torch import nn

from dmpc.errors import DmpcError, unknown

NormMode = Literal["meanstd", "minmax"]
NORM_MODES: tuple[str, ...] = ("meanstd", "minmax")


class Normalizer(nn.Module):
    """Affine per-column normalizer; an ``nn.Module`` so ``.to(device)`` moves its buffers."""

    offset: torch.Tensor
    scale: torch.Tensor

    def __init__(self, offset: torch.Tensor, scale: torch.Tensor, mode: str = "meanstd") -> None:
        super().__init__()
        if mode not in NORM_MODES:
            raise unknown("normalizer mode", str(mode), NORM_MODES)
        offset = torch.as_tensor(offset)
        scale = torch.as_tensor(scale)
        if offset.ndim != 1 or offset.shape != scale.shape:
            raise DmpcError(f"normalizer offset and scale must both be (D,); got {tuple(offset.shape)} "
                            f"and {tuple(scale.shape)}")
        if not bool(torch.isfinite(offset).all() and torch.isfinite(scale).all() and (scale > 0).all()):
            raise DmpcError("normalizer offset must be finite and scale finite and positive")
        self.mode = mode
        self.register_buffer("offset", offset.clone())
        self.register_buffer("scale", scale.clone())

    @classmethod
    def fit(cls, data: torch.Tensor, mode: str = "meanstd", eps: float = 1e-6) -> Normalizer:
        """Fit from physical data (..., D): every leading dimension is pooled (e.g. (N, L, D))."""
        if mode not in NORM_MODES:
            raise unknown("normalizer mode", str(mode), NORM_MODES)
        if data.ndim < 2 or data.shape[0] == 0:
            raise DmpcError(f"normalizer needs data shaped (..., D) with at least one row, got {tuple(data.shape)}")
        flat = data.detach().reshape(-1, data.shape[-1]).to(torch.float64)
        if not bool(torch.isfinite(flat).all()):
            raise DmpcError("normalizer: the data contains NaN or inf")
        if mode == "meanstd":
            offset = flat.mean(0)
            scale = flat.std(0, unbiased=False)
        else:
            lo, hi = flat.min(0).values, flat.max(0).values
            offset = (hi + lo) / 2
            scale = (hi - lo) / 2
        scale = torch.where(scale < eps, torch.ones_like(scale), scale)
        dtype = data.dtype if data.dtype.is_floating_point else torch.float32
        return cls(offset.to(dtype), scale.to(dtype), mode).to(data.device)

    @property
    def dim(self) -> int:
        return self.offset.shape[0]

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """(..., D) physical -> normalized."""
        return (x - self.offset) / self.scale

    def unnormalize(self, x: torch.Tensor) -> torch.Tensor:
        """(..., D) normalized -> physical."""
        return x * self.scale + self.offset

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.normalize(x)

    # -- serialization -----------------------------------------------------------------------
    def to_tensors(self) -> dict[str, torch.Tensor]:
        return {"offset": self.offset.detach().cpu().contiguous(), "scale": self.scale.detach().cpu().contiguous()}

    def to_config(self) -> dict[str, Any]:
        return {"mode": self.mode, "dim": self.dim}

    def to_json(self) -> str:
        return json.dumps(self.to_config())

    @classmethod
    def from_tensors(cls, tensors: dict[str, torch.Tensor], config: dict[str, Any] | str) -> Normalizer:
        cfg = json.loads(config) if isinstance(config, str) else dict(config)
        try:
            norm = cls(tensors["offset"], tensors["scale"], cfg.get("mode", "meanstd"))
        except KeyError as exc:
            raise DmpcError(f"normalizer tensors lack {exc}") from None
        if "dim" in cfg and int(cfg["dim"]) != norm.dim:
            raise DmpcError(f"normalizer config says dim {cfg['dim']} but the tensors have {norm.dim}")
        return norm

    def extra_repr(self) -> str:
        return f"mode={self.mode}, dim={self.dim}"
