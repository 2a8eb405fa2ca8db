"""Robot registry: one :class:`RobotEntry` per robot, defined in the robot's own folder.

A robot is a folder (``dmpc/robots/go2/``, or a package or file of your own) whose import calls
:func:`register_robot` with an entry that says where each of its pieces lives: the env, its config,
the layout, the default checkpoint, the demonstrator recipe, reward-model labels, summary metrics
and the finetuning return. Nothing outside the folder names the robot. Pieces are given as
``"package.module:attribute"`` strings (resolved on first use, so listing robots imports no
MuJoCo) or as the objects themselves.

Robots come from the built-in packages below, from the entry-point group ``dmpc.robots`` of any
installed package (the entry point names a module to import), and from a task's ``plugins:``
(a plugin file may call :func:`register_robot`). Tests parametrize over :func:`names`::

    env = dmpc.robots.make("go2", {"terrain": "slope"})
"""

from __future__ import annotations

import importlib
import importlib.metadata
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dmpc.errors import DmpcError, unknown

#: The built-in robot packages; importing one registers its entry.
BUILTIN_ROBOTS = ("dmpc.robots.go2", "dmpc.robots.point_mass")
ENTRY_POINT_GROUP = "dmpc.robots"

Ref = str | Callable[..., Any] | type | object


@dataclass(frozen=True)
class FieldDoc:
    """What a layout field means: its ``units``, the ``frame`` it is expressed in, a description."""

    units: str
    frame: str
    description: str


@dataclass(frozen=True)
class RewardLabel:
    """A scalar per trajectory window computed from a dataset's per-step labels (higher is better).

    ``compute(ds, window, dt, index) -> (N,) float64`` for the windows ``index`` of
    ``ds.window_index(window)``; ``sources`` are the dataset labels it reads.
    """

    sources: tuple[str, ...]
    units: str
    description: str
    compute: Ref


@dataclass(frozen=True)
class RobotEntry:
    """Where one robot's pieces live; each piece is a ``"module:attr"`` string or the object.

    Required:
        env: ``env(config)`` -> a gymnasium-style env whose ``info["state"]`` is the layout's state.
        config: the env's config class (pydantic; ``coerce(dict)`` validates, ``control_dt`` is the
            control period).
        layout: ``layout()`` -> :class:`~dmpc.layout.Layout` of the per-step vector.
    Optional (a command that needs a missing one says so):
        vec_env: ``vec_env(num_envs, config)`` -> a batched env.
        checkpoint: the default prior (a checkpoint folder) when a task names none.
        recipe: ``recipe()`` -> the demonstrator recipe used by ``dmpc collect``.
        reward_labels: ``reward_labels()`` -> ``{name: RewardLabel}`` for ``dmpc train-reward``.
        metrics: ``metrics(dt)`` -> the summary measures and ``steps.csv`` columns of ``dmpc run``.
        finetune_return: ``finetune_return(config)`` -> ``(rows (R, W), layout) -> (R,)`` per-step
            return of executed rows for ``dmpc finetune``.
        render: ``render(env, policy, seconds, path, *, fps, width, height, quality)`` -> the clip's path,
            for ``dmpc run --video`` (``quality``: "fast" or "high", ``run.video_quality``).
        field_docs: ``{field: FieldDoc(units, frame, description)}``, for ``dmpc layout``.
        policy_obs: the state fields a Diffusion Policy baseline observes (None: every state field).
        gym_id: the gymnasium id the env is registered under.
    """

    name: str
    env: Ref
    config: Ref
    layout: Ref
    vec_env: Ref | None = None
    checkpoint: str | Path | None = None
    recipe: Ref | None = None
    reward_labels: Ref | None = None
    metrics: Ref | None = None
    finetune_return: Ref | None = None
    render: Ref | None = None
    field_docs: Ref | None = None
    policy_obs: tuple[str, ...] | None = None
    gym_id: str | None = None
    description: str = ""
    extra: dict[str, Any] = field(default_factory=dict)


_ROBOTS: dict[str, RobotEntry] = {}
_LOADED = False


def register_robot(entry: RobotEntry) -> None:
    """Add (or replace, when identical) a robot entry."""
    old = _ROBOTS.get(entry.name)
    if old is not None and old != entry:
        raise DmpcError(f"robot '{entry.name}' is already registered with different pieces")
    _ROBOTS[entry.name] = entry


def _load_builtins() -> None:
    global _LOADED
    if _LOADED:
        return
    _LOADED = True
    for module in BUILTIN_ROBOTS:
        importlib.import_module(module)
    for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
        try:
            ep.load()
        except Exception as exc:  # a broken third-party package must not hide the others
            raise DmpcError(f"robot plugin '{ep.name}' ({ep.value}) failed to load: {exc}") from None


def resolve(ref: Ref, what: str = "piece") -> Any:
    """The object a ``"module:attr"`` string names (objects are returned as they are)."""
    if not isinstance(ref, str):
        return ref
    module, _, attr = ref.partition(":")
    try:
        return getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as exc:
        raise DmpcError(f"{what}: cannot import '{ref}': {exc}") from None


def names() -> list[str]:
    """Registered robot names, sorted."""
    _load_builtins()
    return sorted(_ROBOTS)


def get(name: str) -> RobotEntry:
    _load_builtins()
    if name not in _ROBOTS:
        raise unknown("robot", name, _ROBOTS)
    return _ROBOTS[name]


def piece(name: str, key: str, needed_by: str) -> Any:
    """Robot ``name``'s optional piece ``key`` (resolved), or a one-line error saying who needs it."""
    ref = getattr(get(name), key)
    if ref is None:
        raise DmpcError(f"robot '{name}' has no {key.replace('_', ' ')} ({needed_by} needs one); add "
                        f"{key}= to its RobotEntry")
    return resolve(ref, f"robot '{name}' {key}")


def env_class(name: str) -> Any:
    return resolve(get(name).env, f"robot '{name}' env")


def config_class(name: str) -> Any:
    return resolve(get(name).config, f"robot '{name}' config")


def make(name: str, config: Any = None, **overrides: Any) -> Any:
    """A new single env of robot ``name``."""
    return env_class(name)(config, **overrides)


def make_vec(name: str, num_envs: int, config: Any = None, **overrides: Any) -> Any:
    """A batched env of ``num_envs`` copies of robot ``name``."""
    return piece(name, "vec_env", "a batched env")(num_envs, config, **overrides)


def layout(name: str) -> Any:
    """The dmpc :class:`~dmpc.layout.Layout` of robot ``name``'s per-step vector."""
    return resolve(get(name).layout, f"robot '{name}' layout")()


def control_dt(name: str) -> float:
    """Robot ``name``'s control period in seconds (its config's ``control_dt``)."""
    return float(config_class(name)().control_dt)


def field_docs(name: str) -> dict[str, FieldDoc]:
    """Robot ``name``'s field descriptions (empty when its entry gives none)."""
    ref = get(name).field_docs
    return {} if ref is None else dict(resolve(ref, f"robot '{name}' field_docs"))


def default_checkpoint(name: str) -> Path:
    """The prior robot ``name`` ships (used when a task names no checkpoint)."""
    ref = get(name).checkpoint
    if ref is None:
        raise DmpcError(f"checkpoint: robot '{name}' ships no checkpoint; set checkpoint: PATH")
    return Path(ref)
