"""Demonstration collection: run a demonstrator in parallel workers, write one kill-safe dataset file.

Use from Python::

    from dmpc.apps.collect import collect
    result = collect("data/go2.h5", episodes=200, seconds=20, workers=2, seed=0)

or from the CLI: ``dmpc collect --out data/go2.h5 -n 200 --seconds 20 -j 2`` (:mod:`dmpc.cli.collect`).

How it works
------------
* The run is a deterministic list of **episode specs**: spec ``i`` is drawn from
  ``numpy.random.default_rng([seed, i])`` alone, so the list for ``--episodes 400`` starts with the
  list for ``--episodes 200``. A spec fixes the env seed, the command (fixed, or a schedule of
  segments), the demonstrator parameters (base height, step height, gait frequency, action
  noise), an optional push and whether domain randomization is on.
* The robot's :class:`~dmpc.robots.recipes.Recipe` (its registry entry's ``recipe``) turns a spec
  into a :class:`~dmpc.robots.recipes.DemoEpisode` (an env and a demonstrator); this module runs it
  through the rollout loop (:mod:`dmpc.apps.rollout`) and stores the arrays as an
  :class:`~dmpc.io.dataset.Episode`. The recipe's own knobs (for the Go2: commands, gaits, pushes,
  randomization) are its ``options`` model, merged into :class:`CollectOptions` for that robot.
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
:class:`CollectOptions` (the recipe's options included) except ``out``, ``episodes``, ``workers``,
``resume``, ``progress`` and ``start_method``.
"""

from __future__ import annotations

import contextlib
import json
import math
import multiprocessing as mp
import multiprocessing.connection as mpc
import os
import re
import signal
import sys
import time
import traceback
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np
import pydantic

from dmpc import robots
from dmpc.apps.progress import ProgressView
from dmpc.apps.rollout import PerEnvPolicy, RolloutInterrupted, rollout
from dmpc.apps.signals import StopFlag
from dmpc.errors import DmpcError
from dmpc.io.dataset import Dataset, DatasetWriter, Episode, first_difference, to_jsonable
from dmpc.robots.recipes import DemoEpisode, Recipe
from dmpc.settings import Settings

# Options that do not change which episodes a run produces (free to differ on resume).
NON_IDENTITY = frozenset({"out", "episodes", "workers", "resume", "progress", "start_method"})


# ----------------------------------------------------------------------------------------------
# options


class CollectOptions(Settings):
    """What ``dmpc collect`` takes for every robot; a robot's recipe adds its own knobs (its ``options``).

    :meth:`build` validates keyword options into the model of the robot's recipe merged with this
    one (``CollectOptions.build(out="x.h5", episodes=2, vx=(0, 1))`` gives the Go2's ``vx``).
    """

    source: ClassVar[str] = "collect option"

    out: Path
    episodes: int = pydantic.Field(description="number of episodes the dataset should hold")
    seconds: float = pydantic.Field(20.0, description="episode length in seconds (shorter when the robot falls)")
    workers: int = pydantic.Field(1, description="worker processes (1: run in this process)")
    seed: int = pydantic.Field(0, description="seed of the episode spec list")
    resume: bool = pydantic.Field(False, description="continue an existing dataset up to --episodes")
    robot: str = pydantic.Field("go2", description="robot whose recipe runs the episodes")
    env: dict[str, Any] = pydantic.Field(default_factory=dict, description="robot env-config overrides")
    states: Literal["true", "observed"] = pydantic.Field(
        "true", description="the state each row records: the env's true state, or the one a planner sees "
                            "(info['observed_state']: delayed by the env's observation latency, when it has one)")
    progress: bool = pydantic.Field(True, description="show a progress bar")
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

    @classmethod
    def error(cls, exc: pydantic.ValidationError) -> DmpcError:
        err = exc.errors()[0]
        key = ".".join(str(p) for p in err["loc"]) or "(options)"
        if err["type"] == "extra_forbidden":
            return DmpcError(f"collect option '{key}': unknown; valid: {', '.join(sorted(cls.model_fields))}")
        return DmpcError(f"collect option '{key}': {str(err['msg']).removeprefix('Value error, ')}")

    @classmethod
    def build(cls, recipe: Recipe | None = None, **values: Any) -> CollectOptions:
        """Validate keyword options for ``recipe`` (default: the recipe of ``values['robot']``)."""
        if recipe is None:
            recipe = get_recipe(str(values.get("robot", "go2")))
        model = options_model(recipe)
        try:
            return model.model_validate(values)
        except pydantic.ValidationError as exc:
            raise model.error(exc) from None

    def identity(self) -> dict[str, Any]:
        """The options that define the spec list and what is recorded (stored in the file, compared on resume).

        ``states`` is left out at its default, so files collected before the option resume as before.
        """
        out = {k: v for k, v in self.model_dump(mode="json").items() if k not in NON_IDENTITY}
        if out.get("states") == "true":
            del out["states"]
        return to_jsonable(out)


_MODELS: dict[type, type[CollectOptions]] = {}


def options_model(recipe: Recipe) -> type[CollectOptions]:
    """:class:`CollectOptions` merged with the recipe's own options model (cached per options class)."""
    extra = getattr(recipe, "options", None)
    if extra is None or extra in (CollectOptions,) or not extra.model_fields:
        return CollectOptions
    if extra not in _MODELS:
        clash = set(extra.model_fields) & set(CollectOptions.model_fields)
        if clash:
            raise DmpcError(f"recipe '{recipe.name}': its options redefine {', '.join(sorted(clash))}")
        _MODELS[extra] = type(f"{extra.__name__}WithCollect", (CollectOptions, extra), {"__module__": __name__})
    return _MODELS[extra]


def get_recipe(robot: str) -> Recipe:
    """The demonstration recipe of robot ``robot`` (its registry entry's ``recipe``)."""
    return robots.piece(robot, "recipe", "dmpc collect")()


# ----------------------------------------------------------------------------------------------
# one episode


def run_episode(recipe: Recipe, opts: CollectOptions, spec: dict[str, Any],
                should_stop: Callable[[], bool] | None) -> Episode:
    """Roll out spec ``spec`` with the recipe's env and demonstrator; the arrays as an Episode."""
    demo: DemoEpisode = recipe.episode(opts, spec)
    layout = recipe.layout()
    try:
        out = rollout([demo.env], PerEnvPolicy([demo.policy]), demo.steps, seeds=[demo.seed],
                      reset_options=[demo.reset_options], state_dim=layout.state_dim,
                      label_keys=tuple(getattr(recipe, "label_keys", ())), should_stop=should_stop)
    finally:
        if demo.close:
            demo.env.close()
    ep = out.episodes[0]
    truncations = np.zeros(ep.length, dtype=bool)
    truncations[-1] = not ep.terminated
    terminations = np.zeros(ep.length, dtype=bool)
    terminations[-1] = ep.terminated
    episode = Episode(
        observations=np.stack(ep.observations),
        actions=np.stack(ep.actions).reshape(ep.length, -1),
        rewards=np.asarray(ep.rewards),
        terminations=terminations,
        truncations=truncations,
        state=np.stack(ep.seen if opts.states == "observed" else ep.states),
        action=np.stack(ep.applied).reshape(ep.length, -1),
        labels={k: np.stack([np.asarray(x) for x in v]) for k, v in ep.labels.items()},
        commands=np.stack(ep.commands) if len(ep.commands) == ep.length else None,
        seed=demo.seed,
    )
    episode.params = demo.params()
    episode.spec = spec
    episode.spec_index = int(spec["index"])
    return episode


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
                conn.send(("ok", index, run_episode(recipe, opts, spec, None)))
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
            episode = run_episode(recipe, opts, specs[index], stop)
        except RolloutInterrupted:  # stop requested mid-episode: drop it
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

    ``options`` are the other :class:`CollectOptions` fields (``env``, ``progress``, ``robot``,
    ``start_method``) and the recipe's own (for the Go2: commands, demonstrator ranges, pushes,
    ``randomize``); ``recipe`` replaces the robot's recipe (e.g. a
    :class:`~dmpc.robots.recipes.ScriptedRecipe`). Returns a :class:`CollectResult`; raises
    :class:`KeyboardInterrupt` after closing the file when interrupted.
    """
    opts = CollectOptions.build(recipe, out=out, episodes=episodes, seconds=seconds, workers=workers, seed=seed,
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
            with StopFlag() as stop, ProgressView(opts.progress) as view:
                bar = view.add("collect", total=opts.episodes, completed=skipped)
                gen = pool.run(todo, specs, stop) if pool is not None else _run_inline(recipe, opts, todo, specs, stop)
                try:
                    for index, ep in gen:
                        buffer[index] = ep
                        while order and order[0] in buffer:  # write in spec order
                            write(buffer.pop(order.pop(0)))
                            rate = steps / max(time.perf_counter() - t0, 1e-9)
                            view.update(bar, advance=1, info=f"episodes, {rate:,.0f} steps/s")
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


def format_result(result: CollectResult) -> str:
    """One summary line (rich markup)."""
    return (f"[green]ok[/green]: {result.path}: {result.episodes} episodes "
            f"(+{result.written} written, {result.skipped} already there, {result.falls} falls); "
            f"{result.steps:,} steps in {result.seconds:.1f} s = {result.steps_per_s:,.0f} steps/s, "
            f"{result.episodes_per_min:.1f} episodes/min")
