"""dmpc: Diffusion-MPC, a trajectory-diffusion prior as the planner of a model-predictive controller.

The names below load on first use, so ``import dmpc`` (and ``dmpc --help``) does not import torch.
"""

from __future__ import annotations

import importlib
from typing import Any

from dmpc.errors import DmpcError

__version__ = "0.1.0"

_LAZY = {
    "BuildContext": "dmpc.registry",
    "register_constraint": "dmpc.registry",
    "register_reward": "dmpc.registry",
    "Field": "dmpc.layout",
    "Layout": "dmpc.layout",
    "Trajectory": "dmpc.layout",
}
__all__ = ["DmpcError", *sorted(_LAZY)]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'dmpc' has no attribute '{name}'")
