"""Demonstration collection: run a demonstrator in parallel workers, write one kill-safe dataset file.

Use from Python::

    from dmpc.apps.collect import collect
    result = collect("data/go2.h5", episodes=200, seconds=20, workers=2, seed=0)

or from the CLI: ``dmpc collect --out data/go2.h5 -n 200 --seconds 20 -j 2``. dmpc/cli.py registers
the command with :func:`add_collect_arguments` as its argument builder and :func:`cli_main` as its
handler (or :func:`options_from_args` + :func:`collect_with` + :func:`print_result` for a custom one).

How it works
------------
* The run is a deterministic list of **episode specs**: spec ``i`` is drawn from
  ``numpy.random.default_rng([seed, i])`` alone, so the list for ``--episodes 400`` starts with the
  list for ``--episodes 200``. A spec fixes the env seed, the command (fixed, or a schedule of
  segments), the demonstrator parameters (base height, step height, gait frequency, action
  noise), an optional push and whether domain randomization is on.
* A :class:`Recipe` turns a spec into an :class:`~dmpc.io.dataset.Episode`: build the env and the
  policy, :func:`rollout`, return the arrays. :class:`Go2Recipe` is the Go2 quadruped with its
  scripted demonstrator; :class:`GymRecipe` wraps any gymnasium env factory + policy factory +
  Layout.
* ``workers`` > 1 runs specs in that many worker processes; they send finished episodes back over
  a pipe and the **main process alone writes** the file, in spec order. ``workers=1`` runs
  in-process. ``start_method="auto"`` forks on Linux (workers start in milliseconds because the
  parent already imported everything; they are started before the dataset file is opened and before
  the progress thread, so no HDF5 handle or lock crosses the fork) and spawns elsewhere (each
  spawned worker re-imports dmpc, torch and MuJoCo: 2-8 s, measured, depending on machine load).
* **Interrupts.** Ctrl-C or SIGTERM: in-flight episodes are dropped (workers are terminated; a
  20 s episode would otherwise delay the exit by seconds, and resume re-runs it identically),
  episodes already finished are written (also those that finished ahead of an earlier spec; the
  reader orders by spec index), the file is closed, then :class:`KeyboardInterrupt` is raised (the
  CLI exits 130). A second Ctrl-C interrupts at once. Workers ignore SIGINT (the collector decides)
  and die with the collector even when it is SIGKILLed (Linux ``PR_SET_PDEATHSIG``, plus a parent
  check elsewhere). A SIGKILL at any moment leaves a readable file (see :mod:`dmpc.io.dataset`).
* **Errors.** An exception in an episode (a DmpcError from the demonstrator, a crash of a worker)
  stops the run the same way and is re-raised; what was finished stays in the file.
* **Resume.** ``resume=True`` opens the existing file, deletes any half-written episode, checks that
  the layout, the env config and every spec-defining option match (a mismatch is a DmpcError naming
  the option), and runs only the specs whose index is not in the file yet, up to ``episodes``.

Options that define the specs (and so must match on resume): everything in
:class:`CollectOptions` except ``out``, ``episodes``, ``workers``, ``resume``, ``progress`` and
``start_method``.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import math
import multiprocessing as mp
import multiprocessing.connection as mpc
import os
import re
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterator, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal, Protocol, runtime_checkable

import numpy as np
import pydantic

from dmpc.errors import DmpcError, unknown
from dmpc.io.dataset import Dataset, DatasetWriter, Episode, first_difference, to_jsonable
from dmpc.layout import Layout

Range = tuple[float, float]
Policy = Callable[[Any, dict[str, Any]], Any]

# Privileged info keys a Go2 episode stores as labels (per time point, T+1 rows).
GO2_LABELS: tuple[str, ...] = (
    "base_height", "base_lin_vel", "base_ang_vel", "joint_torque", "foot_pos", "foot_contact", "mech_power",
    "base_pos", "base_quat",
)
# Options that do not change which episodes a run produces (free to differ on resume).
NON_IDENTITY = frozenset({"out", "episodes", "workers", "resume", "progress", "start_method"})


# ----------------------------------------------------------------------------------------------
# options


def _format_validation_error(exc: pydantic.ValidationError) -> DmpcError:
    err = exc.errors()[0]
    key = ".".join(str(p) for p in err["loc"]) or "(options)"
    if err["type"] == "extra_forbidden":
        valid = ", ".join(sorted(CollectOptions.model_fields))
        return DmpcError(f"collect option '{key}': unknown; valid: {valid}")
    msg = str(err["msg"]).removeprefix("Value error, ")
    return DmpcError(f"collect option '{key}': {msg}")


class CollectOptions(pydantic.BaseModel):
    """Everything ``dmpc collect`` takes. CLI flag ``--some-name`` maps to field ``some_name``.

    Ranges are ``(low, high)`` with ``low <= high``; fractions are probabilities per episode.
    """

    model_config = pydantic.ConfigDict(extra="forbid")

    out: Path
    episodes: int = pydantic.Field(description="number of episodes the dataset should hold")
    seconds: float = pydantic.Field(20.0, description="episode length in seconds (shorter when the robot falls)")
    workers: int = pydantic.Field(1, description="worker processes (1: run in this process)")
    seed: int = pydantic.Field(0, description="seed of the episode spec list")
    resume: bool = pydantic.Field(False, description="continue an existing dataset up to --episodes")
    robot: str = pydantic.Field("go2", description="robot whose recipe runs the episodes")
    # commands
    command: tuple[float, float, float] | None = pydantic.Field(
        None, description="one fixed command (vx, vy, yaw) for every episode instead of sampled ones")
    vx: Range = pydantic.Field((-1.0, 1.0), description="forward velocity command range, m/s")
    vy: Range = pydantic.Field((-0.5, 0.5), description="lateral velocity command range, m/s")
    yaw: Range = pydantic.Field((-1.0, 1.0), description="yaw-rate command range, rad/s")
    schedule_fraction: float = pydantic.Field(0.4, description="episodes whose command changes in segments")
    segment_seconds: Range = pydantic.Field((2.0, 5.0), description="duration range of a schedule segment, s")
    stand_fraction: float = pydantic.Field(0.05, description="episodes (or segments) commanded to stand still")
    # demonstrator
    base_height: Range = pydantic.Field((0.18, 0.30), description="demonstrator base height range, m")
    step_height: Range = pydantic.Field((0.04, 0.10), description="demonstrator swing height range, m")
    gait_freq: Range = pydantic.Field((2.2, 3.0), description="demonstrator trot frequency range, Hz")
    action_noise: Range = pydantic.Field((0.0, 0.1), description="demonstrator action noise std range")
    # perturbations
    push_fraction: float = pydantic.Field(0.2, description="episodes with 1-2 pushes (recovery data)")
    push_speed: Range = pydantic.Field((0.3, 0.8), description="push velocity kick range, m/s")
    randomize: float = pydantic.Field(0.0, description="episodes with domain randomization (0 off, 1 all)")
    env: dict[str, Any] = pydantic.Field(default_factory=dict, description="robot env-config overrides")
    # running
    progress: bool = pydantic.Field(True, description="show a rich progress bar")
    start_method: Literal["auto", "fork", "spawn", "forkserver"] = pydantic.Field(
        "auto", description="how worker processes start (auto: fork on Linux, else spawn)")

    @pydantic.field_validator("episodes", "workers")
    @classmethod
    def _positive(cls, value: int) -> int:
        if value <= 0:
            raise ValueError(f"must be a positive integer, got {value}")
        return value

    @pydantic.field_validator("seconds")
    @classmethod
    def _seconds(cls, value: float) -> float:
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"must be a positive number of seconds, got {value}")
        return value

    @pydantic.field_validator(
        "vx", "vy", "yaw", "segment_seconds", "base_height", "step_height", "gait_freq", "action_noise", "push_speed"
    )
    @classmethod
    def _range(cls, value: Range) -> Range:
        lo, hi = float(value[0]), float(value[1])
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise ValueError(f"range bounds must be finite, got [{lo}, {hi}]")
        if lo > hi:
            raise ValueError(f"inverted range [{lo}, {hi}]: low must not exceed high")
        return (lo, hi)

    @pydantic.field_validator("schedule_fraction", "stand_fraction", "push_fraction", "randomize")
    @classmethod
    def _fraction(cls, value: float) -> float:
        if not 0.0 <= value <= 1.0:
            raise ValueError(f"must be a fraction in [0, 1], got {value}")
        return value

    @pydantic.field_validator("segment_seconds")
    @classmethod
    def _segment(cls, value: Range) -> Range:
        if value[0] <= 0:
            raise ValueError(f"segment durations must be positive, got [{value[0]}, {value[1]}]")
        return value

    @classmethod
    def build(cls, **values: Any) -> CollectOptions:
        """Validate keyword options; errors are one-line DmpcErrors naming the option."""
        try:
            return cls.model_validate(values)
        except pydantic.ValidationError as exc:
            raise _format_validation_error(exc) from None

    def identity(self) -> dict[str, Any]:
        """The options that define the spec list (stored in the file, compared on resume)."""
        return to_jsonable({k: v for k, v in self.model_dump(mode="json").items() if k not in NON_IDENTITY})


# ----------------------------------------------------------------------------------------------
# rollout


class CollectInterrupted(Exception):
    """Raised inside a rollout when a stop was requested; the episode is dropped."""


def rollout(
    env: Any,
    policy: Policy,
    steps: int,
    *,
    layout: Layout,
    seed: int | None = None,
    reset_options: Mapping[str, Any] | None = None,
    label_keys: tuple[str, ...] = (),
    state_key: str = "state",
    action_key: str = "action",
    command_key: str | None = "command",
    should_stop: Callable[[], bool] | None = None,
) -> Episode:
    """Run ``policy(obs, info) -> action`` in a gymnasium ``env`` for up to ``steps`` steps.

    The planner state of time point t is ``info[state_key]`` when the env provides it, else the
    observation (its width must then be ``layout.state_dim``). The planner action of step t is
    ``info[action_key]`` of the info that step returned (the action as applied) when present, else the
    action clipped to the action space. ``label_keys`` name info values stored per time point (T+1
    rows). The last step is marked truncated when the episode ran out of ``steps`` without
    terminating.
    """
    obs, info = env.reset(seed=seed, options=dict(reset_options) if reset_options else None)
    space = getattr(env, "action_space", None)
    low, high = (getattr(space, "low", None), getattr(space, "high", None))
    observations, states = [np.asarray(obs)], [_state(obs, info, layout, state_key)]
    labels: dict[str, list[Any]] = {k: [_label(info, k)] for k in label_keys}
    actions, plan_actions, rewards, terms, truncs, commands = [], [], [], [], [], []
    for _ in range(int(steps)):
        if should_stop is not None and should_stop():
            raise CollectInterrupted
        a = np.asarray(policy(obs, info))
        if command_key is not None and command_key in info:
            commands.append(np.asarray(info[command_key], dtype=np.float64))
        obs, reward, terminated, truncated, info = env.step(a)
        actions.append(a)
        if action_key in info:
            plan_actions.append(np.asarray(info[action_key], dtype=np.float64))
        else:
            plan_actions.append(np.clip(a, low, high) if low is not None else a)
        rewards.append(float(reward))
        terms.append(bool(terminated))
        truncs.append(bool(truncated))
        observations.append(np.asarray(obs))
        states.append(_state(obs, info, layout, state_key))
        for k in label_keys:
            labels[k].append(_label(info, k))
        if terminated or truncated:
            break
    if not actions:
        raise DmpcError(f"rollout: steps must be at least 1, got {steps}")
    if not terms[-1]:
        truncs[-1] = True
    return Episode(
        observations=np.stack(observations),
        actions=np.stack(actions).reshape(len(actions), -1),
        rewards=np.asarray(rewards),
        terminations=np.asarray(terms),
        truncations=np.asarray(truncs),
        state=np.stack(states),
        action=np.stack(plan_actions).reshape(len(actions), -1),
        labels={k: np.stack([np.asarray(x) for x in v]) for k, v in labels.items()},
        commands=np.stack(commands) if len(commands) == len(actions) else None,
        seed=seed,
    )


def _state(obs: Any, info: Mapping[str, Any], layout: Layout, key: str) -> np.ndarray:
    value = np.asarray(info.get(key, obs), dtype=np.float64).reshape(-1)
    if value.shape[0] != layout.state_dim:
        where = f"info['{key}']" if key in info else "the observation (the env gives no info['state'])"
        raise DmpcError(f"rollout: {where} has {value.shape[0]} values; the layout's state has {layout.state_dim}")
    return value


def _label(info: Mapping[str, Any], key: str) -> Any:
    if key not in info:
        raise DmpcError(f"rollout: label '{key}' is not in the env's info; keys: {', '.join(sorted(info))}")
    return info[key]


# ----------------------------------------------------------------------------------------------
# recipes


@runtime_checkable
class Recipe(Protocol):
    """How one robot's episodes are made. Must pickle (module-level class) for worker processes."""

    name: str

    def layout(self) -> Layout: ...

    def env_config(self, opts: CollectOptions) -> dict[str, Any]:
        """The env config shared by every episode (stored in the file, compared on resume)."""
        ...

    def validate(self, opts: CollectOptions) -> None:
        """Raise DmpcError for options this robot cannot run."""
        ...

    def spec(self, opts: CollectOptions, index: int) -> dict[str, Any]:
        """Spec ``index`` (JSON-able), a function of ``opts.seed`` and ``index`` only."""
        ...

    def run(self, opts: CollectOptions, spec: dict[str, Any], should_stop: Callable[[], bool] | None) -> Episode:
        """Roll out one spec (in a worker or in-process)."""
        ...


def spec_rng(seed: int, index: int) -> np.random.Generator:
    """The generator spec ``index`` of a run seeded ``seed`` is drawn from (prefix-stable)."""
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, int(index)])


def _uniform(rng: np.random.Generator, r: Range) -> float:
    return float(rng.uniform(r[0], r[1])) if r[1] > r[0] else float(r[0])


def _merge(base: dict[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, Mapping) and isinstance(out.get(k), dict) else v
    return out


class Go2Recipe:
    """Go2 quadruped + the scripted trotting demonstrator (``dmpc.robots.go2``).

    Spec diversity: commands sampled in the ``vx``/``vy``/``yaw`` ranges (a third of the moving
    commands keep only one axis: pure forward, sideways or turning), ``schedule_fraction`` of the
    episodes change command every ``segment_seconds``; ``stand_fraction`` stand still; demonstrator
    base height, step height, gait frequency and action noise uniform in their ranges;
    ``push_fraction`` of the episodes get 1-2 pushes (world-frame kick of ``push_speed`` m/s, random
    direction, at random times); ``randomize`` of them sample the env's domain randomization (mass,
    CoM, friction, motor strength, latency, initial joints). The env's randomization sample and the
    demonstrator parameters are stored in each episode's ``params``.
    """

    name = "go2"
    label_keys = GO2_LABELS

    def __init__(self) -> None:
        self._env_cache: tuple[str, Any] | None = None

    def __getstate__(self) -> dict[str, Any]:
        return {}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self._env_cache = None

    def layout(self) -> Layout:
        from dmpc.robots.go2.constants import layout

        return layout()

    def _config_class(self) -> Any:
        from dmpc.robots.go2.env import Go2Config

        return Go2Config

    def env_config(self, opts: CollectOptions) -> dict[str, Any]:
        cfg_cls = self._config_class()
        try:
            cfg = cfg_cls.coerce(_merge({"episode_length_s": opts.seconds}, opts.env))
        except DmpcError as exc:
            raise DmpcError(f"collect option 'env': {exc}") from None
        return to_jsonable(cfg.model_dump(mode="json"))

    def validate(self, opts: CollectOptions) -> None:
        from dmpc.robots.go2 import demonstrator as D

        self.env_config(opts)  # DmpcError naming the bad env key
        limits = dict(zip(("vx", "vy", "yaw"), D.COMMAND_LIMITS.tolist(), strict=True))
        for key, lim in limits.items():
            lo, hi = getattr(opts, key)
            if lo < -lim - 1e-9 or hi > lim + 1e-9:
                raise DmpcError(f"collect option '{key}': range [{lo}, {hi}] leaves the demonstrator's range +-{lim:g}")
        if opts.command is not None:
            D.check_command(np.asarray(opts.command))
        for key in ("base_height", "step_height", "gait_freq", "action_noise"):
            lo, hi = getattr(opts, key)
            vlo, vhi = D.RANGES[key]
            if lo < vlo - 1e-12 or hi > vhi + 1e-12:
                raise DmpcError(
                    f"collect option '{key}': range [{lo}, {hi}] leaves the demonstrator's validated range "
                    f"[{vlo}, {vhi}]"
                )

    def _command(self, opts: CollectOptions, rng: np.random.Generator) -> list[float]:
        if rng.uniform() < opts.stand_fraction:
            return [0.0, 0.0, 0.0]
        cmd = [_uniform(rng, opts.vx), _uniform(rng, opts.vy), _uniform(rng, opts.yaw)]
        if rng.uniform() < 1.0 / 3.0:  # a single-axis motion: pure forward/back, sideways or turning
            keep = int(rng.integers(0, 3))
            cmd = [c if i == keep else 0.0 for i, c in enumerate(cmd)]
        return [round(c, 4) for c in cmd]

    def spec(self, opts: CollectOptions, index: int) -> dict[str, Any]:
        rng = spec_rng(opts.seed, index)
        spec: dict[str, Any] = {
            "index": int(index),
            "env_seed": int(rng.integers(0, 2**31 - 1)),
            "demo_seed": int(rng.integers(0, 2**31 - 1)),
        }
        if opts.command is not None:
            spec["command"] = {"mode": "fixed", "value": [float(c) for c in opts.command]}
        elif rng.uniform() < opts.schedule_fraction:
            segments, total = [], 0.0
            while total < opts.seconds:
                dur = round(_uniform(rng, opts.segment_seconds), 3)
                segments.append([dur, *self._command(opts, rng)])
                total += dur
            spec["command"] = {"mode": "schedule", "schedule": segments}
        else:
            spec["command"] = {"mode": "fixed", "value": self._command(opts, rng)}
        spec["demo"] = {
            "base_height": round(_uniform(rng, opts.base_height), 4),
            "step_height": round(_uniform(rng, opts.step_height), 4),
            "gait_freq": round(_uniform(rng, opts.gait_freq), 3),
            "action_noise": round(_uniform(rng, opts.action_noise), 4),
        }
        push = None
        if rng.uniform() < opts.push_fraction and opts.seconds > 2.0:
            n = int(rng.integers(1, 3))
            times = sorted(round(float(t), 2) for t in rng.uniform(1.0, opts.seconds - 1.0, size=n))
            ang = float(rng.uniform(0, 2 * math.pi))
            push = {"times_s": times, "speed": round(_uniform(rng, opts.push_speed), 3),
                    "direction": [round(math.cos(ang), 4), round(math.sin(ang), 4)], "frame": "world"}
        spec["push"] = push
        spec["randomize"] = bool(rng.uniform() < opts.randomize)
        return spec

    def _env(self, config: dict[str, Any]) -> Any:
        from dmpc.robots.go2.env import Go2Env

        key = json.dumps(config, sort_keys=True)
        if self._env_cache is None or self._env_cache[0] != key:
            self._env_cache = (key, Go2Env(config))
        return self._env_cache[1]

    def run(self, opts: CollectOptions, spec: dict[str, Any], should_stop: Callable[[], bool] | None) -> Episode:
        from dmpc.robots.go2.demonstrator import Demonstrator

        config = self.env_config(opts)
        cmd = spec["command"]
        over: dict[str, Any] = {"randomization": {"enabled": bool(spec["randomize"])}}
        reset_options = None
        if cmd["mode"] == "schedule":
            over["command"] = {"mode": "schedule", "schedule": cmd["schedule"]}
        else:
            reset_options = {"command": cmd["value"]}
        if spec.get("push"):
            over["push"] = spec["push"]
        config = _merge(config, over)
        env = self._env(config)
        demo = Demonstrator(env.config)
        demo_params = demo.reset(spec["demo_seed"], **spec["demo"])
        steps = int(round(opts.seconds / env.config.control_dt))
        domain: dict[str, Any] = {}

        def policy(obs: Any, info: dict[str, Any]) -> Any:
            if not domain:
                domain.update(info.get("domain", {}))
            return demo.act(obs, info)

        ep = rollout(
            env, policy, steps, layout=env.layout, seed=spec["env_seed"], reset_options=reset_options,
            label_keys=self.label_keys, should_stop=should_stop,
        )
        ep.params = {"domain": to_jsonable(domain), "demonstrator": asdict(demo_params),
                     "randomized": bool(spec["randomize"])}
        ep.spec = spec
        ep.spec_index = int(spec["index"])
        return ep

    def action_bounds(self, opts: CollectOptions) -> tuple[np.ndarray, np.ndarray]:
        clip = float(self.env_config(opts)["action_clip"])
        return np.full(12, -clip, np.float32), np.full(12, clip, np.float32)


def _resolve(ref: str | Callable[..., Any]) -> Callable[..., Any]:
    if callable(ref):
        return ref
    module, _, attr = ref.partition(":")
    try:
        return getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as exc:
        raise DmpcError(f"cannot import '{ref}': {exc}") from None


class GymRecipe:
    """Any gymnasium env + policy: ``make_env(spec) -> env``, ``make_policy(env, spec) -> policy(obs, info)``.

    Both may be ``"module:attr"`` strings (resolved in each worker) or module-level callables (they
    must pickle for worker processes). Specs carry only the env seed; ``seconds / dt`` steps per
    episode (``dt`` in seconds per env step). Info keys in ``label_keys`` become labels.
    """

    def __init__(
        self, make_env: str | Callable[..., Any], make_policy: str | Callable[..., Any], layout: Layout, *,
        dt: float, name: str = "gym", label_keys: tuple[str, ...] = (), env_config: Mapping[str, Any] | None = None,
    ) -> None:
        self.make_env, self.make_policy, self._layout = make_env, make_policy, layout
        self.dt, self.name, self.label_keys = float(dt), name, tuple(label_keys)
        self._config = to_jsonable(dict(env_config or {}))

    def layout(self) -> Layout:
        return self._layout

    def env_config(self, opts: CollectOptions) -> dict[str, Any]:
        return _merge(dict(self._config), opts.env)

    def validate(self, opts: CollectOptions) -> None:
        if opts.seconds < self.dt:
            raise DmpcError(f"collect option 'seconds': {opts.seconds} is shorter than one env step ({self.dt} s)")

    def spec(self, opts: CollectOptions, index: int) -> dict[str, Any]:
        rng = spec_rng(opts.seed, index)
        return {"index": int(index), "env_seed": int(rng.integers(0, 2**31 - 1))}

    def run(self, opts: CollectOptions, spec: dict[str, Any], should_stop: Callable[[], bool] | None) -> Episode:
        env = _resolve(self.make_env)(spec)
        policy = _resolve(self.make_policy)(env, spec)
        try:
            ep = rollout(env, policy, max(1, int(round(opts.seconds / self.dt))), layout=self._layout,
                         seed=spec["env_seed"], label_keys=self.label_keys, should_stop=should_stop)
        finally:
            env.close()
        ep.spec, ep.spec_index = spec, int(spec["index"])
        return ep

    def action_bounds(self, opts: CollectOptions) -> tuple[np.ndarray, np.ndarray] | None:
        return None


RECIPES: dict[str, str] = {"go2": "dmpc.apps.collect:Go2Recipe"}


def get_recipe(robot: str) -> Recipe:
    if robot not in RECIPES:
        raise unknown("collect robot", robot, RECIPES)
    return _resolve(RECIPES[robot])()


# ----------------------------------------------------------------------------------------------
# workers


def _die_with_parent(parent_pid: int) -> None:
    """Linux: have the kernel SIGKILL this worker when the collector dies (even by SIGKILL)."""
    if parent_pid <= 0:  # forkserver: our OS parent is the server, not the collector
        return
    if sys.platform.startswith("linux"):
        with contextlib.suppress(Exception):
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, int(signal.SIGKILL), 0, 0, 0)  # PR_SET_PDEATHSIG
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        os._exit(0)


def _worker_main(conn: mpc.Connection, recipe: Recipe, opts: CollectOptions, parent_pid: int) -> None:
    """Worker loop: receive (index, spec), send back ("ok", index, Episode) or ("error", index, exc, tb).

    A worker exits when told (None), when the pipe closes, or when the collector process is gone (a
    forked sibling may hold the collector's end of this pipe, so EOF alone cannot be relied on).
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the main process decides what an interrupt means
    _die_with_parent(parent_pid)
    try:
        while True:
            while not conn.poll(1.0):
                if parent_pid > 0 and os.getppid() != parent_pid:
                    return
            msg = conn.recv()
            if msg is None:
                return
            index, spec = msg
            try:
                conn.send(("ok", index, recipe.run(opts, spec, None)))
            except Exception as exc:  # sent to the main process, which re-raises it
                try:
                    conn.send(("error", index, exc, traceback.format_exc()))
                except Exception:
                    conn.send(("error", index, RuntimeError(repr(exc)), traceback.format_exc()))
    except (EOFError, BrokenPipeError, KeyboardInterrupt):
        return  # the main process went away


class _Worker:
    def __init__(self, ctx: Any, recipe: Recipe, opts: CollectOptions, number: int) -> None:
        self.conn, child = ctx.Pipe(duplex=True)
        parent = 0 if ctx.get_start_method() == "forkserver" else os.getpid()
        self.process = ctx.Process(target=_worker_main, args=(child, recipe, opts, parent), daemon=True,
                                   name=f"dmpc-collect-{number}")
        self.process.start()
        child.close()
        self.busy: int | None = None

    def stop(self, graceful: bool) -> None:
        if graceful and self.process.is_alive():
            with contextlib.suppress(Exception):
                self.conn.send(None)
            self.process.join(timeout=2.0)
        if self.process.is_alive():
            self.process.terminate()
            self.process.join(timeout=2.0)
        if self.process.is_alive():
            self.process.kill()
            self.process.join(timeout=2.0)
        with contextlib.suppress(Exception):
            self.conn.close()


def _start_method(name: str) -> str:
    if name != "auto":
        return name
    return "fork" if "fork" in mp.get_all_start_methods() and sys.platform.startswith("linux") else "spawn"


class _Pool:
    """Worker processes that run specs; started before the dataset file is opened (see collect_with)."""

    def __init__(self, recipe: Recipe, opts: CollectOptions, count: int) -> None:
        method = _start_method(opts.start_method)
        ctx = mp.get_context(method)
        if method == "forkserver":
            ctx.set_forkserver_preload(["dmpc.apps.collect", type(recipe).__module__])
        self.workers: list[_Worker] = []
        try:
            for i in range(count):
                self.workers.append(_Worker(ctx, recipe, opts, i))
        except BaseException:
            self.close(graceful=False)
            raise

    def run(self, todo: list[int], specs: dict[int, dict[str, Any]], stop: Callable[[], bool]
            ) -> Iterator[tuple[int, Episode]]:
        """Yield (spec index, episode) as workers finish them, in completion order."""
        workers = self.workers
        pending = list(todo)
        while pending or any(w.busy is not None for w in workers):
            if stop():
                return
            for w in workers:
                if w.busy is None and pending:
                    w.busy = pending.pop(0)
                    w.conn.send((w.busy, specs[w.busy]))
            busy = [w for w in workers if w.busy is not None]
            ready = mpc.wait([w.conn for w in busy] + [w.process.sentinel for w in busy], timeout=0.2)
            for w in busy:
                if w.conn in ready:
                    try:
                        msg = w.conn.recv()
                    except (EOFError, OSError):
                        msg = None
                    if msg is None:
                        self._died(w, stop)
                        return
                    w.busy = None
                    if msg[0] == "error":
                        _, index, exc, tb = msg
                        if isinstance(exc, DmpcError):
                            raise exc
                        raise RuntimeError(f"episode spec {index} failed in a worker:\n{tb}") from exc
                    yield msg[1], msg[2]
                elif w.process.sentinel in ready and not w.process.is_alive():
                    self._died(w, stop)
                    return

    @staticmethod
    def _died(w: _Worker, stop: Callable[[], bool]) -> None:
        """A worker is gone: part of an interrupt (a signal to the whole process group) or a crash."""
        time.sleep(0.2)  # let this process's own signal handler run first
        if not stop():
            raise RuntimeError(f"collect worker {w.process.name} died on episode spec {w.busy} "
                               f"(exit code {w.process.exitcode})")

    def close(self, graceful: bool) -> None:
        """Stop every worker: graceful ones finish their loop, others are terminated (in-flight work dropped)."""
        for w in self.workers:
            w.stop(graceful and w.busy is None)
        self.workers = []


def _run_inline(
    recipe: Recipe, opts: CollectOptions, todo: list[int], specs: dict[int, dict[str, Any]],
    stop: Callable[[], bool],
) -> Iterator[tuple[int, Episode]]:
    for index in todo:
        if stop():
            return
        try:
            episode = recipe.run(opts, specs[index], stop)
        except CollectInterrupted:  # stop requested mid-episode: drop it
            return
        yield index, episode


# ----------------------------------------------------------------------------------------------
# the run


@dataclass
class CollectResult:
    """What a collection did."""

    path: Path
    episodes: int  # complete episodes in the file now
    written: int  # written by this run
    skipped: int  # requested specs already in the file (resume)
    dropped: int  # half-written episodes of a killed run that were deleted
    steps: int  # env steps written by this run
    falls: int  # episodes of this run that ended terminated
    seconds: float
    interrupted: bool

    @property
    def steps_per_s(self) -> float:
        return self.steps / self.seconds if self.seconds > 0 else 0.0

    @property
    def episodes_per_min(self) -> float:
        return 60.0 * self.written / self.seconds if self.seconds > 0 else 0.0


class _StopFlag:
    """SIGINT/SIGTERM -> request a stop; a second SIGINT raises KeyboardInterrupt at once."""

    def __init__(self) -> None:
        self.requested = False
        self.signal: int | None = None
        self._old: dict[int, Any] = {}

    def __call__(self) -> bool:
        return self.requested

    def _handle(self, signum: int, frame: Any) -> None:
        if self.requested and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.requested, self.signal = True, signum

    def __enter__(self) -> _StopFlag:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)


def _progress(enabled: bool) -> Any:
    if not enabled:
        return contextlib.nullcontext(None)
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    return Progress(
        TextColumn("[bold]collect[/bold]"), BarColumn(), MofNCompleteColumn(), TextColumn("episodes"),
        TextColumn("{task.fields[rate]}"), TimeElapsedColumn(), TextColumn("eta"), TimeRemainingColumn(),
    )


def collect(
    out: str | Path,
    episodes: int,
    seconds: float = 20.0,
    workers: int = 1,
    seed: int = 0,
    *,
    resume: bool = False,
    recipe: Recipe | None = None,
    **options: Any,
) -> CollectResult:
    """Collect ``episodes`` demonstration episodes of ``seconds`` each into the dataset file ``out``.

    ``options`` are the other :class:`CollectOptions` fields (commands, demonstrator ranges, pushes,
    ``randomize``, ``env``, ``progress``, ``robot``, ``start_method``); ``recipe`` replaces the
    robot's recipe (e.g. a :class:`GymRecipe`). Returns a :class:`CollectResult`; raises
    :class:`KeyboardInterrupt` after closing the file when interrupted.
    """
    opts = CollectOptions.build(out=out, episodes=episodes, seconds=seconds, workers=workers, seed=seed,
                                resume=resume, **options)
    return collect_with(opts, recipe)


def collect_with(opts: CollectOptions, recipe: Recipe | None = None) -> CollectResult:
    """:func:`collect` with validated options (what the CLI calls)."""
    recipe = recipe if recipe is not None else get_recipe(opts.robot)
    recipe.validate(opts)
    layout = recipe.layout()
    env_config = json.loads(json.dumps(to_jsonable(recipe.env_config(opts))))
    path = Path(opts.out)
    identity = {"recipe": recipe.name, **opts.identity()}
    have: set[int] = set()
    if path.exists():  # checked read-only before any worker starts or the file is opened for writing
        stored = Dataset(path)
        if stored.layout.to_dict() != layout.to_dict():
            raise DmpcError(f"{path}: holds a dataset with another layout (fields {stored.layout.names}, "
                            f"D={stored.layout.dim}; {recipe.name} needs {layout.names}, D={layout.dim})")
        if not opts.resume:
            raise DmpcError(f"{path}: already exists ({len(stored)} episodes); pass --resume to continue it "
                            "or choose another --out")
        stored_identity = stored.meta.get("collect")
        if stored_identity is not None:
            key = first_difference(stored_identity, identity)
            if key is not None:
                top = re.split(r"[.\[]", key)[0]
                raise DmpcError(f"{path}: cannot resume with {top}={identity.get(top)!r}; the dataset was "
                                f"collected with {top}={stored_identity.get(top)!r}")
        have = {i for i in stored.spec_indices if i >= 0}
    todo = [i for i in range(opts.episodes) if i not in have]
    skipped = opts.episodes - len(todo)
    specs = {i: recipe.spec(opts, i) for i in todo}
    bounds = getattr(recipe, "action_bounds", lambda o: None)(opts)
    meta = {"collect": identity, "policy": f"{recipe.name}-demonstrator", "requested_episodes": opts.episodes}

    t0 = time.perf_counter()
    written = steps = falls = 0
    interrupted = False
    # Workers start before the file is opened, so a forked worker never holds the HDF5 file.
    pool = _Pool(recipe, opts, min(opts.workers, len(todo))) if opts.workers > 1 and len(todo) > 1 else None
    try:
        with DatasetWriter(path, layout, env_config, mode="resume" if opts.resume else "create", meta=meta,
                           action_bounds=bounds) as writer:
            old = writer.meta
            writer.set_meta({**old, "collect": identity, "policy": meta["policy"],
                             "requested_episodes": max(opts.episodes, int(old.get("requested_episodes", 0)))})

            def write(ep: Episode) -> None:
                nonlocal written, steps, falls
                writer.add_episode(ep)
                written, steps, falls = written + 1, steps + ep.length, falls + int(bool(ep.terminations[-1]))

            buffer: dict[int, Episode] = {}
            order = list(todo)
            with _StopFlag() as stop, _progress(opts.progress) as bar:
                task = bar.add_task("collect", total=opts.episodes, completed=skipped, rate="") if bar else None
                gen = pool.run(todo, specs, stop) if pool is not None else _run_inline(recipe, opts, todo, specs, stop)
                try:
                    for index, ep in gen:
                        buffer[index] = ep
                        while order and order[0] in buffer:  # write in spec order
                            write(buffer.pop(order.pop(0)))
                            if bar is not None:
                                rate = steps / max(time.perf_counter() - t0, 1e-9)
                                bar.update(task, advance=1, rate=f"{rate:,.0f} steps/s")
                finally:
                    gen.close()
                    if pool is not None:  # terminate workers still running an episode (it is dropped)
                        pool.close(graceful=not stop.requested)
                    for index in sorted(buffer, key=todo.index):  # finished but out of order: keep them
                        write(buffer.pop(index))
                interrupted = stop.requested
            episodes_now, dropped = len(writer), writer.dropped
    finally:
        if pool is not None:
            pool.close(graceful=False)
    result = CollectResult(path=path, episodes=episodes_now, written=written, skipped=skipped, dropped=dropped,
                           steps=steps, falls=falls, seconds=time.perf_counter() - t0, interrupted=interrupted)
    if interrupted:
        raise KeyboardInterrupt(f"collect interrupted: {path} holds {episodes_now} complete episodes")
    return result


# ----------------------------------------------------------------------------------------------
# CLI glue (dmpc/cli.py owns the `dmpc collect` command and calls these)


def _range_arg(text: str) -> Range:
    parts = text.replace(":", ",").split(",")
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"expected LOW,HIGH, got {text!r}")
    try:
        return float(parts[0]), float(parts[1])
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected two numbers LOW,HIGH, got {text!r}") from None


def _command_arg(text: str) -> tuple[float, float, float]:
    parts = text.split(",")
    try:
        vals = tuple(float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected VX,VY,YAW, got {text!r}") from None
    if len(vals) != 3:
        raise argparse.ArgumentTypeError(f"expected VX,VY,YAW, got {text!r}")
    return vals  # type: ignore[return-value]


def _env_arg(text: str) -> tuple[str, Any]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    try:
        parsed = json.loads(value)
    except json.JSONDecodeError:
        parsed = value
    return key, parsed


def add_collect_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``dmpc collect`` flags; :func:`options_from_args` turns the parsed namespace into options.

    Every :class:`CollectOptions` field is a flag: ``--out``, ``--episodes``, ``--seconds``,
    ``--workers``, ``--seed``, ``--resume``, ``--robot``, ``--command VX,VY,YAW``, range flags as
    ``LOW,HIGH`` (``--vx -1,1``; a negative first number needs ``--vx=-1,1``), fractions as numbers,
    ``--randomize [FRACTION]`` (bare: every episode), ``--env KEY=VALUE`` (repeatable, dotted keys,
    JSON values: ``--env terrain=rough --env randomization.latency=[0.01,0.02]``), ``--no-progress``,
    ``--start-method``.
    """
    d = CollectOptions.model_fields
    p = parser
    p.add_argument("--out", "-o", required=True, type=Path, help="dataset file to write (.h5)")
    p.add_argument("--episodes", "-n", required=True, type=int, help=d["episodes"].description)
    p.add_argument("--seconds", type=float, default=d["seconds"].default, help=d["seconds"].description)
    p.add_argument("--workers", "-j", type=int, default=d["workers"].default, help=d["workers"].description)
    p.add_argument("--seed", type=int, default=d["seed"].default, help=d["seed"].description)
    p.add_argument("--resume", action="store_true", help=d["resume"].description)
    p.add_argument("--robot", default=d["robot"].default, help=d["robot"].description)
    # dest is not "command": dmpc/cli.py stores the subcommand name there
    p.add_argument("--command", dest="fixed_command", type=_command_arg, default=None, metavar="VX,VY,YAW",
                   help=d["command"].description)
    for name in ("vx", "vy", "yaw", "segment_seconds", "base_height", "step_height", "gait_freq", "action_noise",
                 "push_speed"):
        lo, hi = d[name].default
        p.add_argument(f"--{name.replace('_', '-')}", type=_range_arg, default=None, metavar="LOW,HIGH",
                       help=f"{d[name].description} (default {lo:g},{hi:g})")
    for name in ("schedule_fraction", "stand_fraction", "push_fraction"):
        p.add_argument(f"--{name.replace('_', '-')}", type=float, default=None,
                       help=f"{d[name].description} (default {d[name].default:g})")
    p.add_argument("--randomize", type=float, nargs="?", const=1.0, default=None, metavar="FRACTION",
                   help=d["randomize"].description)
    p.add_argument("--env", type=_env_arg, action="append", default=[], metavar="KEY=VALUE",
                   help=d["env"].description + " (repeatable; dotted keys, JSON values)")
    p.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar")
    p.add_argument("--start-method", choices=["auto", "fork", "spawn", "forkserver"], default=None,
                   help="how worker processes start (default auto: fork on Linux, else spawn)")


def options_from_args(args: argparse.Namespace) -> CollectOptions:
    """The :class:`CollectOptions` of a namespace parsed with :func:`add_collect_arguments`."""
    values: dict[str, Any] = {}
    if getattr(args, "fixed_command", None) is not None:
        values["command"] = args.fixed_command
    for name in CollectOptions.model_fields:
        if name in ("env", "command") or not hasattr(args, name):
            continue
        value = getattr(args, name)
        if value is not None:
            values[name] = value
    env: dict[str, Any] = {}
    for key, value in getattr(args, "env", []) or []:
        cur = env
        parts = key.split(".")
        for part in parts[:-1]:
            cur = cur.setdefault(part, {})
            if not isinstance(cur, dict):
                raise DmpcError(f"--env {key}: '{part}' is set to a value and used as a section")
        cur[parts[-1]] = value
    values["env"] = env
    return CollectOptions.build(**values)


def cli_main(args: argparse.Namespace) -> int:
    """The whole ``dmpc collect`` handler: options from ``args``, collect, print the summary, return 0.

    DmpcError and KeyboardInterrupt propagate (the CLI turns them into exit codes 2 and 130).
    """
    print_result(collect_with(options_from_args(args)))
    return 0


def print_result(result: CollectResult) -> None:
    """One summary line (rich) for the CLI."""
    from rich.console import Console

    Console().print(
        f"[green]ok[/green]: {result.path}: {result.episodes} episodes "
        f"(+{result.written} written, {result.skipped} already there, {result.falls} falls); "
        f"{result.steps:,} steps in {result.seconds:.1f} s = {result.steps_per_s:,.0f} steps/s, "
        f"{result.episodes_per_min:.1f} episodes/min"
    )


__all__ = [
    "CollectOptions",
    "CollectResult",
    "GymRecipe",
    "Go2Recipe",
    "Recipe",
    "add_collect_arguments",
    "cli_main",
    "collect",
    "collect_with",
    "get_recipe",
    "options_from_args",
    "print_result",
    "rollout",
    "spec_rng",
]
