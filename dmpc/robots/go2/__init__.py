"""Go2-class quadruped: MJCF model, constants, env, randomization, scripted demonstrator.

Importing this package registers the gymnasium id ``dmpc/Go2-v0``
(``gymnasium.make("dmpc/Go2-v0", terrain="rough")``; without importing it first, use
``gymnasium.make("dmpc.robots.go2:dmpc/Go2-v0")``). ``Go2Env``, ``Go2VecEnv``, ``Go2Config``,
``Demonstrator`` and ``layout`` are importable from here (loaded on first access).
"""

from __future__ import annotations

import importlib
from typing import Any

import gymnasium

GYM_ID = "dmpc/Go2-v0"

if GYM_ID not in gymnasium.registry:
    gymnasium.register(id=GYM_ID, entry_point="dmpc.robots.go2.env:Go2Env")

_LAZY = {
    "Go2Env": "dmpc.robots.go2.env",
    "Go2VecEnv": "dmpc.robots.go2.env",
    "Go2Config": "dmpc.robots.go2.env",
    "Demonstrator": "dmpc.robots.go2.demonstrator",
    "BatchedDemonstrator": "dmpc.robots.go2.demonstrator",
    "layout": "dmpc.robots.go2.constants",
}

__all__ = ["GYM_ID", *_LAZY]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'dmpc.robots.go2' has no attribute '{name}'")
