"""Denoiser architectures and the factory that builds them by name (as checkpoints record them).

Every model implements :class:`dmpc.diffusion.Denoiser`:
``forward(x_k (B, L, D) normalized, k (B,) long) -> x0_pred (B, L, D)``, where ``L`` (the model's
``length`` attribute) is the trajectory length it sees: the planner's H plus the current step.

    model = build_model("unet", length=12, dim=60, channels=32)
    model.build_spec   # {"name": "unet", "length": 12, "dim": 60, "kwargs": {... all arguments ...}}

A model class takes L and D as its first two parameters, in that order, whatever it names them
(``build_model`` passes them positionally); every further parameter is a keyword argument.

``build_spec`` holds every constructor argument (defaults filled in), JSON-able, so that a
checkpoint can rebuild exactly the same network with ``build_model(**spec)``-style calls.
"""

from __future__ import annotations

import inspect
from typing import Any

import torch
from torch import nn

from dmpc.diffusion.denoiser import MLPDenoiser
from dmpc.errors import DmpcError, unknown
from dmpc.models.transformer import TrajectoryTransformer
from dmpc.models.unet import TemporalUNet

MODELS: dict[str, type[nn.Module]] = {
    "unet": TemporalUNet,
    "transformer": TrajectoryTransformer,
    "mlp": MLPDenoiser,
}


def model_names() -> list[str]:
    return sorted(MODELS)


def _jsonable(value: Any) -> Any:
    if isinstance(value, tuple | list):
        return [_jsonable(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if value is None or isinstance(value, bool | int | float | str):
        return value
    raise DmpcError(f"model argument value {value!r} is not JSON-serializable")


def _shape_parameters(cls: type[nn.Module]) -> tuple[str, ...]:
    """The names of the first two constructor parameters, L and D (a plugin may call them anything)."""
    return tuple(list(inspect.signature(cls).parameters)[:2])


def model_arguments(name: str) -> dict[str, Any]:
    """The keyword arguments model ``name`` accepts (besides L and D, its first two), with their defaults."""
    if name not in MODELS:
        raise unknown("model", name, MODELS)
    params = inspect.signature(MODELS[name]).parameters
    shape = _shape_parameters(MODELS[name])
    return {p: v.default for p, v in params.items() if p not in shape}


#: The largest model build_model makes (2e9 parameters: 8 GB of float32 weights).
MAX_PARAMETERS = 2_000_000_000


def build_model(name: str, length: int, dim: int, **kwargs: Any) -> nn.Module:
    """Build denoiser ``name`` for trajectories of ``length`` rows (L = H + 1) and width ``dim``.

    Unknown names or arguments raise :class:`DmpcError` listing the valid ones. The returned module
    carries ``build_spec`` (name, L, dim and every argument, defaults included).
    """
    if name not in MODELS:
        raise unknown("model", str(name), MODELS)
    cls = MODELS[name]
    valid = model_arguments(name)
    bad = [k for k in kwargs if k not in valid]
    if bad:
        raise DmpcError(f"model '{name}' has no argument(s) {', '.join(sorted(bad))}; valid: {', '.join(valid)}")
    try:
        bound = inspect.signature(cls).bind(int(length), int(dim), **kwargs)
    except TypeError as exc:
        raise DmpcError(f"model '{name}': {exc}") from None
    bound.apply_defaults()
    shape = _shape_parameters(cls)
    full = {k: _jsonable(v) for k, v in bound.arguments.items() if k not in shape}
    try:
        # count the parameters first, so a huge width fails here, not in malloc; the random state is kept,
        # as a module may draw a small tensor on the CPU even under the meta device
        with torch.random.fork_rng(devices=[]), torch.device("meta"):
            probe = cls(int(length), int(dim), **full)
        n = sum(p.numel() for p in probe.parameters())
        if n > MAX_PARAMETERS:
            raise DmpcError(f"model '{name}': {n:,} parameters with {full}; dmpc builds at most "
                            f"{MAX_PARAMETERS:,} (a typo in a width?)")
        model = cls(int(length), int(dim), **full)
    except (TypeError, ValueError, RuntimeError) as exc:  # e.g. a string where a number belongs
        raise DmpcError(f"model '{name}': {type(exc).__name__}: {exc}") from None
    model.build_spec = {"name": name, "length": int(length), "dim": int(dim), "kwargs": full}
    return model


def num_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


__all__ = ["MODELS", "TemporalUNet", "TrajectoryTransformer", "build_model", "model_arguments", "model_names",
           "num_parameters"]
