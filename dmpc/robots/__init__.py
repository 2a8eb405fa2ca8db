"""Robot registry: a robot name maps to its env factory, batched env, config class and layout.

Entries are import strings, resolved on first use, so ``import dmpc.robots`` does not import MuJoCo.
Tests parametrize over :func:`names` (MuJoCo Playground style)::

    env = dmpc.robots.make("go2", terrain="slope")
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any

from dmpc.errors import DmpcError, unknown


@dataclass(frozen=True)
class RobotEntry:
    """Where a robot's pieces live (``"package.module:attribute"`` strings)."""

    name: str
    env: str
    vec_env: str
    config: str
    layout: str
    gym_id: str


_ROBOTS: dict[str, RobotEntry] = {}


def register_robot(entry: RobotEntry) -> None:
    """Add (or replace, when identical) a robot entry."""
    old = _ROBOTS.get(entry.name)
    if old is not None and old != entry:
        raise DmpcError(f"robot '{entry.name}' is already registered with different entry points")
    _ROBOTS[entry.name] = entry


def _resolve(ref: str) -> Any:
    module, _, attr = ref.partition(":")
    return getattr(importlib.import_module(module), attr)


def names() -> list[str]:
    """Registered robot names, sorted."""
    return sorted(_ROBOTS)


def get(name: str) -> RobotEntry:
    if name not in _ROBOTS:
        raise unknown("robot", name, _ROBOTS)
    return _ROBOTS[name]


def env_class(name: str) -> Any:
    return _resolve(get(name).env)


def config_class(name: str) -> Any:
    return _resolve(get(name).config)


def make(name: str, config: Any = None, **overrides: Any) -> Any:
    """A new single env of robot ``name``."""
    return env_class(name)(config, **overrides)


def make_vec(name: str, num_envs: int, config: Any = None, **overrides: Any) -> Any:
    """A batched env of ``num_envs`` copies of robot ``name``."""
    return _resolve(get(name).vec_env)(num_envs, config, **overrides)


def layout(name: str) -> Any:
    """The dmpc :class:`~dmpc.layout.Layout` of robot ``name``'s per-step vector."""
    return _resolve(get(name).layout)()


register_robot(
    RobotEntry(
        name="go2",
        env="dmpc.robots.go2.env:Go2Env",
        vec_env="dmpc.robots.go2.env:Go2VecEnv",
        config="dmpc.robots.go2.env:Go2Config",
        layout="dmpc.robots.go2.constants:layout",
        gym_id="dmpc/Go2-v0",
    )
)
