"""Demonstration recipes: how `dmpc collect` turns episode spec ``i`` into an env and a demonstrator.

A robot's entry names its recipe (``RobotEntry.recipe``). The collect app draws the spec list,
runs each :class:`DemoEpisode` through its rollout loop and writes the dataset; a recipe only says
what an episode is. A recipe must pickle (a module-level class) to run in worker processes.

:class:`ScriptedRecipe` is the recipe of any gymnasium-style env with a scripted policy:
``make_env(spec) -> env``, ``make_policy(env, spec) -> policy(obs, info) -> action``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from dmpc.errors import DmpcError
from dmpc.io.files import to_jsonable
from dmpc.layout import Layout
from dmpc.robots import resolve
from dmpc.settings import Settings


class NoOptions(Settings):
    """A recipe without options of its own."""

    source = "collect option"


@dataclass
class DemoEpisode:
    """One episode to roll out: the env, its reset, the demonstrator, the number of steps.

    ``params()`` is called after the rollout and stored in the episode (e.g. the domain sample the
    env drew and the demonstrator's parameters); ``close`` says the env is not reused.
    """

    env: Any
    policy: Callable[[Any, dict[str, Any]], Any]
    steps: int
    seed: int | None = None
    reset_options: Mapping[str, Any] | None = None
    params: Callable[[], dict[str, Any]] = field(default=dict)
    close: bool = False


@runtime_checkable
class Recipe(Protocol):
    """How one robot's demonstration episodes are made.

    ``options`` is a :class:`~dmpc.settings.Settings` model of the recipe's own knobs (they become
    ``dmpc collect`` flags); ``opts`` below is the validated collect options, recipe knobs included.
    """

    name: str
    options: type[Settings]
    label_keys: tuple[str, ...]

    def layout(self) -> Layout: ...

    def env_config(self, opts: Any) -> dict[str, Any]:
        """The env config shared by every episode (stored in the file, compared on resume)."""
        ...

    def validate(self, opts: Any) -> None:
        """Raise DmpcError for options this robot cannot run."""
        ...

    # Optional: ``notes(opts) -> list[str]``, one line each about options that run but are likely not
    # what was meant; ``dmpc collect`` prints them to stderr before it starts (:func:`recipe_notes`).

    def spec(self, opts: Any, index: int) -> dict[str, Any]:
        """Spec ``index`` (JSON-able), a function of ``opts.seed`` and ``index`` only."""
        ...

    def episode(self, opts: Any, spec: dict[str, Any]) -> DemoEpisode:
        """The env and demonstrator of one spec (in a worker or in-process)."""
        ...


def recipe_notes(recipe: Recipe, opts: Any) -> list[str]:
    """The recipe's ``notes`` on these options (none when it has no ``notes`` method)."""
    notes = getattr(recipe, "notes", None)
    return list(notes(opts)) if callable(notes) else []


def spec_rng(seed: int, index: int) -> np.random.Generator:
    """The generator spec ``index`` of a run seeded ``seed`` is drawn from (prefix-stable)."""
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, int(index)])


def merge(base: dict[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` with ``over`` merged in recursively (mappings merge, other values replace)."""
    out = dict(base)
    for k, v in over.items():
        out[k] = merge(out[k], v) if isinstance(v, Mapping) and isinstance(out.get(k), dict) else v
    return out


class ScriptedRecipe:
    """Any gymnasium env + scripted policy: ``make_env(spec) -> env``, ``make_policy(env, spec) -> policy``.

    Both may be ``"module:attr"`` strings (resolved in each worker) or module-level callables (they
    must pickle for worker processes). Specs carry only the env seed; ``seconds / dt`` steps per
    episode (``dt`` in seconds per env step). Info keys in ``label_keys`` become labels.
    """

    options: type[Settings] = NoOptions

    def __init__(
        self, make_env: str | Callable[..., Any], make_policy: str | Callable[..., Any], layout: Layout, *,
        dt: float, name: str = "gym", label_keys: tuple[str, ...] = (), env_config: Mapping[str, Any] | None = None,
    ) -> None:
        self.make_env, self.make_policy, self._layout = make_env, make_policy, layout
        self.dt, self.name, self.label_keys = float(dt), name, tuple(label_keys)
        self._config = to_jsonable(dict(env_config or {}))

    def layout(self) -> Layout:
        return self._layout

    def env_config(self, opts: Any) -> dict[str, Any]:
        """The recipe's env config with ``opts.env`` merged in, and the control period ``control_dt``
        (training reads it from the dataset)."""
        return merge({"control_dt": self.dt, **self._config}, opts.env)

    def validate(self, opts: Any) -> None:
        if opts.seconds < self.dt:
            raise DmpcError(f"collect option 'seconds': {opts.seconds} is shorter than one env step ({self.dt} s)")

    def spec(self, opts: Any, index: int) -> dict[str, Any]:
        rng = spec_rng(opts.seed, index)
        return {"index": int(index), "env_seed": int(rng.integers(0, 2**31 - 1))}

    def episode(self, opts: Any, spec: dict[str, Any]) -> DemoEpisode:
        env = resolve(self.make_env, "make_env")(spec)
        policy = resolve(self.make_policy, "make_policy")(env, spec)
        return DemoEpisode(env=env, policy=policy, steps=max(1, int(round(opts.seconds / self.dt))),
                           seed=spec["env_seed"], close=True)

    def action_bounds(self, opts: Any) -> tuple[np.ndarray, np.ndarray] | None:
        return None


GymRecipe = ScriptedRecipe  # the name the collect docs used first
