"""The receding-horizon controller: a diffusion planner driven on a control clock, for E envs at once.

Semantics
---------
Clock. Every ``act(state)`` call is one control tick ``t = 0, 1, 2, ...`` (``reset`` plans the
first plan from the state of tick 0). All E envs share the clock and plan together in one batched
``sampler.plan`` call.

Plan. A plan is a trajectory of H+1 rows (E, H+1, D) whose row 0 is the state it was planned
from, observed at tick ``origin``; row ``i`` holds the action a_i for tick ``origin + i``
(the *execution index* ``i = t - origin``). Past row H the last action a_H is held.

Replan margin D. When the execution index of the active plan reaches ``H - D``, a new plan is
started from that tick's observation while the D buffered actions a_{H-D} .. a_{H-1} of the active
plan keep playing. The new plan becomes active D ticks later, when its own index is D, i.e. its
first D actions (which belong to ticks already covered by the buffer) are skipped. In steady state
each plan plays its rows D .. H-1 (the first plan, having no predecessor, plays 0 .. H-1) and the
feedback period is H - D ticks. Equivalently, every action is computed D ticks before it is
applied. ``D = 0`` is plan-and-wait: at index H the new plan is made from that tick's state and
its a_0 is applied at the same tick. One plan is in flight at a time, so D <= H - D is required
(a plan is started every H - D ticks and needs D ticks before it is used).

Early-step caching. With ``cache_skip = m > 0`` a new plan is warm-started: the plan it follows
(the most recent accepted one) is shifted in time by the ticks elapsed since its origin, the end
padded by repeating its last row, and the sampler noises it to step K-m and runs only the last
K - m denoising steps (``skip_steps = m``). The sampler is told how many leading rows are real
(``warm_rows``), so it can fill the padding from its prior instead (``DiffusionSampler.warm_tail``).
A *cold* plan starts from noise and runs all K steps.
A plan is cold when there is no previous plan, when m = 0, after a non-finite plan, when
``cache_refresh`` is on and the command changed (the command columns of the new state, or the
``command`` passed to ``act``, differ by more than ``command_tol`` in any env from those the
previous plan was made under), when ``refresh_every = N > 0`` and the last N - 1 plans were all
warm (so with no other refresh plans 0, N, 2N, ... are cold), after ``request_refresh()`` (the
caller changed the objective), or when the previous plan is older than H ticks (nothing of it is
left to reuse). Refreshing is all-or-nothing over the E envs.
The paper's deployment configs are (D, m, refresh) = A (0, 0, -), B (0, 7, off), D (3, 7, off),
E (3, 7, on); C is D = 0 with a 3-step DDIM sampler.

Clocks. ``mode="lockstep"`` (simulation, evaluation): the plan is computed synchronously at the
tick that triggers it but is only consumed D ticks later, exactly as if it had taken D ticks;
runs are deterministic for a given seed. ``mode="realtime"``: the plan is computed on a background
thread and ``act`` never waits for it. A finished plan is consumed at the first tick at or after its
due tick (trigger + D); if it is not finished by then, that is one *deadline miss*, and the active
plan keeps playing (a_H, then a_H held) until the new plan arrives, which then starts at its
time-aligned index ``t - origin`` (greater than D when late). With D = 0 a realtime plan is never
ready at its own tick, so every plan misses and the last action is held while it computes.
A tick whose action comes from row H or beyond of the active plan (the buffer ran out) is a
*stale tick*.

Devices. Plans are computed on the sampler's device. In lockstep mode they stay there and ``act``
returns actions on the state's device. In realtime mode the planning thread moves the observation to
the sampler's device and copies each finished plan to the host, so the control thread only touches
host memory and never queues work behind the planner on a GPU stream; this non-blocking guarantee
assumes the observations come from the host (a robot), not from a simulator on the same GPU.

Failed plans. A plan that returns NaN/inf, or whose sampler call raises an exception (a
:class:`~dmpc.errors.PlanFailure` -- a NaN reward, a plugin term that raised -- or any other
``Exception``), is discarded when it is consumed: the active plan's buffered actions keep playing,
the failure is counted by kind and by where it happened (``stats()["failures"]``), the next plan is
cold, and it is started at once (at the next tick for D = 0: at most one plan starts per tick).
When the first plan of an episode fails there is no buffer yet: the controller holds the
``fallback_action`` (zeros: the robot's neutral command) on stale ticks until a plan succeeds.
With ``absorb_errors=False`` only PlanFailures are absorbed and any other exception propagates out
of the first ``act`` (or ``reset``) that sees it finished, without waiting for the due tick.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeoutError
from concurrent.futures import wait as wait_futures
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import numpy as np
import torch

from dmpc.closeable import Closeable
from dmpc.constraints.base import finite_on_host
from dmpc.errors import DmpcError, PlanFailure
from dmpc.layout import Layout
from dmpc.mpc.plan_buffer import PlanBuffer

Mode = Literal["lockstep", "realtime"]
MODES: tuple[str, ...] = ("lockstep", "realtime")


class Sampler(Protocol):
    """What the controller needs from a sampler (``dmpc.sampler.DiffusionSampler`` satisfies it)."""

    def plan(self, s0: torch.Tensor, warm_start: torch.Tensor | None = None, skip_steps: int = 0,
             generator: torch.Generator | None = None, warm_rows: int | None = None) -> Any:
        """(E, S) [, (E, H+1, D)] -> an object with ``.trajectory`` (E, H+1, D).

        ``warm_rows``: the number of leading rows of ``warm_start`` that come from the previous plan.
        """
        ...


@dataclass
class _Outcome:
    """What one sampler call produced: the trajectory (on the buffer device) or the error instead."""

    trajectory: torch.Tensor | None
    finite: bool
    result: Any
    error: BaseException | None
    latency_ms: float


@dataclass
class _Job:
    """A plan that has been started and not yet consumed."""

    plan_id: int
    origin: int  # tick of the observation it plans from
    due: int  # origin + D: the first tick at which it may be consumed
    cold: bool
    command: torch.Tensor | None
    outcome: _Outcome | None = None  # lockstep: set at once
    future: Future[_Outcome] | None = None  # realtime
    missed: bool = False

    def poll(self) -> _Outcome | None:
        """The outcome when the plan has finished, else None (never blocks)."""
        if self.outcome is not None:
            return self.outcome
        if self.future is not None and self.future.done():
            self.outcome = self.future.result()
        return self.outcome


@dataclass
class _Counters:
    plans: int = 0
    cold_plans: int = 0
    warm_plans: int = 0
    deadline_misses: int = 0
    non_finite_plans: int = 0  # every failed plan (NaN/inf or an exception)
    failures: dict[str, int] = field(default_factory=dict)  # "kind" and "kind:where" -> count
    first_failure: str | None = None
    stale_ticks: int = 0
    ticks: int = 0
    refresh_reasons: dict[str, int] = field(default_factory=dict)
    latency_ms: list[float] = field(default_factory=list)
    latency_cold: list[bool] = field(default_factory=list)
    cold_latency_ms: list[float] = field(default_factory=list)
    warm_latency_ms: list[float] = field(default_factory=list)


def _percentile(samples: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(samples, dtype=np.float64), q)) if samples else math.nan


def _int_arg(name: str, value: Any, lo: int = 0) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < lo:
        raise DmpcError(f"{name} must be an integer >= {lo}, got {value!r}")
    return int(value)


def _sampler_device(sampler: Any) -> torch.device | None:
    wrapper = getattr(sampler, "wrapper", None)
    dev = getattr(wrapper, "device", None) if wrapper is not None else getattr(sampler, "device", None)
    return torch.device(dev) if dev is not None else None


class MPCController(Closeable):
    """Receding-horizon control with a diffusion planner, batched over E envs (see the module docstring).

    Args:
        sampler: ``plan(s0 (E, S), warm_start (E, H+1, D) | None, skip_steps, generator)`` returning an
            object with ``.trajectory`` (E, H+1, D); normally a :class:`dmpc.sampler.DiffusionSampler`.
        layout: the per-step layout of the planned trajectories (state columns, action columns).
        horizon: H, planned steps after the current one (the sampler's trajectories have L = H+1 rows,
            checked against its ``length`` where it has one).
        replan_margin: D, 0 <= D <= H / 2.
        cache_skip: m, the denoising steps a warm start skips (0: every plan is cold).
        cache_refresh: plan cold when the command changes.
        refresh_every: also plan cold after every ``refresh_every - 1`` warm plans (0: never).
        mode: ``"lockstep"`` or ``"realtime"``.
        seed: seeds the generator handed to every ``sampler.plan`` call.
        command_field: the layout's state field holding the command (None: no command tracking
            unless ``act`` is given ``command=``). Required to exist when ``cache_refresh`` is on.
        command_tol: commands closer than this (max abs difference) count as unchanged.
        absorb_errors: count any exception of a plan as a failed plan (True) or only PlanFailures.
    """

    def __init__(
        self,
        sampler: Sampler,
        layout: Layout,
        horizon: int,
        replan_margin: int = 3,
        cache_skip: int = 7,
        cache_refresh: bool = True,
        refresh_every: int = 0,
        mode: Mode = "lockstep",
        seed: int = 0,
        *,
        command_field: str | None = "command",
        command_tol: float = 0.0,
        absorb_errors: bool = True,
    ) -> None:
        if not callable(getattr(sampler, "plan", None)):
            raise DmpcError("the sampler must have a plan(s0, warm_start, skip_steps, generator) method")
        if mode not in MODES:
            raise DmpcError(f"mode must be one of {', '.join(MODES)}; got {mode!r}")
        self.horizon = _int_arg("horizon", horizon, 1)
        self.replan_margin = _int_arg("replan_margin", replan_margin)
        self.cache_skip = _int_arg("cache_skip", cache_skip)
        self.refresh_every = _int_arg("refresh_every", refresh_every)
        self.seed = _int_arg("seed", seed)
        if 2 * self.replan_margin > self.horizon:
            raise DmpcError(f"replan_margin (D={self.replan_margin}) must be at most half the horizon "
                            f"(H={self.horizon}): a plan is started every H-D ticks and takes D ticks, and only "
                            f"one plan is in flight at a time")
        if isinstance(command_tol, bool) or not isinstance(command_tol, int | float) or not (
                math.isfinite(command_tol) and command_tol >= 0.0):
            raise DmpcError(f"command_tol must be a finite number >= 0, got {command_tol}")
        sampler_rows = getattr(sampler, "length", None)
        if isinstance(sampler_rows, int) and sampler_rows != self.horizon + 1:
            raise DmpcError(f"the sampler plans {sampler_rows} rows but horizon H={self.horizon} needs H+1 = "
                            f"{self.horizon + 1}")
        scheduler = getattr(sampler, "scheduler", None)
        n_steps = getattr(scheduler, "num_inference_steps", None)
        if isinstance(n_steps, int) and self.cache_skip >= n_steps:
            raise DmpcError(f"cache_skip (m={self.cache_skip}) must be smaller than the sampler's "
                            f"{n_steps} denoising steps")
        self.sampler = sampler
        self.layout = layout
        self.absorb_errors = bool(absorb_errors)
        self.mode: Mode = mode
        self.cache_refresh = bool(cache_refresh)
        self.command_tol = float(command_tol)
        state_idx = layout.indices("state")
        action_idx = layout.indices("action")
        if not state_idx or not action_idx:
            raise DmpcError("the layout needs both state and action fields")
        self.state_dim = len(state_idx)
        self.action_dim = len(action_idx)
        self._action_cols: slice | list[int] = (
            slice(action_idx[0], action_idx[-1] + 1)
            if action_idx == list(range(action_idx[0], action_idx[0] + len(action_idx))) else action_idx)
        self.command_field = command_field
        self._command_pos: list[int] | None = None
        if command_field is not None and (self.cache_refresh or command_field in layout.names):
            try:
                fld = layout.field(command_field)
            except DmpcError as exc:
                raise DmpcError(f"command_field: {exc}; for a layout without a command pass command_field=None "
                                f"(and give act() a command= to refresh on)") from None
            if fld.kind != "state":
                raise DmpcError(f"command_field '{command_field}' must be a state field, it is an {fld.kind} field")
            self._command_pos = [state_idx.index(c) for c in layout.index(command_field)]
        self._device = _sampler_device(sampler)  # where plans are computed (None: follow the state)
        self._generator: torch.Generator | None = None
        self._executor: ThreadPoolExecutor | None = None
        self._lock = threading.Lock()  # executor creation / shutdown only; the control path takes no lock
        self._fallback = torch.zeros((0, self.action_dim))  # (E, A), set by reset()
        self._reset_state()

    @classmethod
    def from_spec(cls, sampler: Sampler, layout: Layout, spec: Any, *, mode: Mode = "lockstep", seed: int = 0,
                  command_field: str | None = "command", command_tol: float = 0.0) -> MPCController:
        """Build from a :class:`dmpc.spec.PlannerSpec` (horizon, replan_margin, cache_skip, cache_refresh,
        refresh_every). A layout without the ``command_field`` plans without command tracking."""
        if command_field is not None and command_field not in layout.names:
            command_field = None
        return cls(sampler, layout, spec.horizon, spec.replan_margin, spec.cache_skip, spec.cache_refresh,
                   spec.refresh_every, mode, seed, command_field=command_field, command_tol=command_tol)

    # -- state ------------------------------------------------------------------------------------
    def _reset_state(self) -> None:
        self._tick = 0
        self._num_envs: int | None = None
        self._active: PlanBuffer | None = None
        self._job: _Job | None = None
        self._force_cold = False
        self._refresh_requested = False
        self._warm_run = 0  # consecutive warm plans started since the last cold one
        self._next_id = 0
        self._counters = _Counters()

    @property
    def tick(self) -> int:
        """The tick the next ``act`` call will be."""
        return self._tick

    @property
    def num_envs(self) -> int | None:
        return self._num_envs

    @property
    def last_plan(self) -> torch.Tensor | None:
        """(E, H+1, D) the active plan (physical units), for planned-trajectory checks; None before reset.

        On the host in realtime mode, on the sampler's device in lockstep mode.
        """
        return None if self._active is None else self._active.trajectory

    @property
    def last_result(self) -> Any:
        """The sampler's full result for the active plan (rewards, violation, candidates)."""
        return None if self._active is None else self._active.result

    @property
    def active_plan(self) -> PlanBuffer | None:
        """The active plan with its origin tick, command and id."""
        return self._active

    @property
    def plan_index(self) -> int | None:
        """Execution index of the active plan at the next tick."""
        return None if self._active is None else self._active.index(self._tick)

    @property
    def planning(self) -> bool:
        """True while a started plan has not been consumed yet."""
        return self._job is not None

    # -- public API -------------------------------------------------------------------------------
    def request_refresh(self) -> None:
        """Make the next plan cold (e.g. the objective changed, so the cached plan is stale)."""
        self._refresh_requested = True

    def reset(self, state0: torch.Tensor, command: torch.Tensor | None = None, seed: int | None = None) -> None:
        """Start an episode: plan cold from ``state0`` (E, S) (blocking) and make it active at tick 0.

        ``seed`` re-seeds the planner's generator (default: keep the stream; the first reset uses
        the constructor's seed). Counters are cleared.
        """
        self._drain()
        s0 = self._check_state(state0, None)
        self._reset_state()
        self._num_envs = s0.shape[0]
        dev = self._plan_device(s0)
        if self._generator is None or self._generator.device.type != dev.type or seed is not None:
            self._generator = torch.Generator(device=dev).manual_seed(self.seed if seed is None else int(seed))
        cmd = self._command(s0, command)
        self._counters.refresh_reasons["first"] = 1
        self._fallback = torch.zeros((s0.shape[0], self.action_dim), dtype=s0.dtype,
                                     device=self._buffer_device(dev))
        job = self._start(s0, cmd, cold=True, warm=None, synchronous=True)
        outcome = job.poll()
        assert outcome is not None
        self._job = None
        self._accept(job, outcome)  # a failed first plan leaves no active plan: act() holds the fallback

    def act(self, state: torch.Tensor, command: torch.Tensor | None = None) -> torch.Tensor:
        """(E, S) latest observation -> (E, A) the action for this tick (on ``state``'s device).

        ``command`` (E, C): the current command, when it is not part of the state (overrides
        ``command_field`` for the refresh test). Never blocks in realtime mode.
        """
        if self._num_envs is None:
            raise DmpcError("call reset(state0) before act()")
        s = self._check_state(state, self._num_envs)
        t = self._tick
        self._consume(t)
        active = self._active
        if self._job is None and (active is None or active.index(t) >= self.horizon - self.replan_margin):
            cmd = self._command(s, command)
            cold, reason = self._plan_kind(t, cmd)
            self._counters.refresh_reasons[reason] = self._counters.refresh_reasons.get(reason, 0) + 1
            self._start(s, cmd, cold=cold, warm=None if cold or active is None else active.shifted(t),
                        warm_rows=None if active is None else active.kept_rows(t),
                        synchronous=self.mode == "lockstep")
            self._consume(t)  # D = 0: due now (and a lockstep sampler error surfaces here, at once)
        active = self._active
        if active is None:  # no plan has succeeded yet this episode: hold the fallback action
            self._counters.stale_ticks += 1
            self._tick = t + 1
            self._counters.ticks += 1
            return self._fallback.to(device=state.device, copy=True)
        if active.index(t) >= self.horizon:
            self._counters.stale_ticks += 1
        action = active.action(t, self._action_cols)
        self._tick = t + 1
        self._counters.ticks += 1
        return action.to(device=state.device, copy=True)

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the plan in flight (if any) has finished computing; True when none is left running.

        Does not consume it (that happens at its due tick in ``act``). For tests, shutdown and
        benchmarks; never called on the control path.
        """
        job = self._job
        if job is None or job.future is None:
            return True
        try:
            job.future.result(timeout=timeout)
        except FutureTimeoutError:
            return False
        return True

    def stats(self) -> dict[str, Any]:
        """Counters since the last reset and plan latency (ms, wall clock of ``sampler.plan``, less the time
        the call spent recording its plan as a graph: ``PlanResult.recording_ms``).

        ``latency_ms`` has one sample per consumed plan (non-finite ones included; a plan still in
        flight is not counted yet), ``latency_cold`` says which of them were cold.
        """
        c = self._counters
        return {
            "plans": c.plans,
            "cold_plans": c.cold_plans,
            "warm_plans": c.warm_plans,
            "deadline_misses": c.deadline_misses,
            "non_finite_plans": c.non_finite_plans,
            "failed_plans": c.non_finite_plans,
            "failures": dict(c.failures),
            "first_failure": c.first_failure,
            "stale_ticks": c.stale_ticks,
            "ticks": c.ticks,
            "refresh_reasons": dict(c.refresh_reasons),
            "latency_ms": list(c.latency_ms),
            "latency_cold": list(c.latency_cold),
            "latency_p50_ms": _percentile(c.latency_ms, 50),
            "latency_p99_ms": _percentile(c.latency_ms, 99),
            "cold_latency_p50_ms": _percentile(c.cold_latency_ms, 50),
            "warm_latency_p50_ms": _percentile(c.warm_latency_ms, 50),
        }

    def close(self) -> None:
        """Wait for the plan in flight and stop the planning thread (realtime mode)."""
        self._drain()
        with self._lock:
            if self._executor is not None:
                self._executor.shutdown(wait=True)
                self._executor = None

    # -- internals --------------------------------------------------------------------------------
    def _drain(self) -> None:
        job = self._job
        if job is not None and job.future is not None:
            wait_futures([job.future])  # the runner catches everything, so this only waits
        self._job = None

    def _check_state(self, state: torch.Tensor, num_envs: int | None) -> torch.Tensor:
        if not isinstance(state, torch.Tensor):
            raise DmpcError(f"state must be a torch.Tensor (E, {self.state_dim}), got {type(state).__name__}")
        if state.ndim != 2 or state.shape[1] != self.state_dim or state.shape[0] < 1:
            raise DmpcError(f"state must be (E, {self.state_dim}) (the layout's state columns), "
                            f"got {tuple(state.shape)}")
        if num_envs is not None and state.shape[0] != num_envs:
            raise DmpcError(f"state has {state.shape[0]} envs but reset() was given {num_envs}")
        # a private copy: the caller may overwrite its buffer while a realtime plan reads this one. In
        # realtime mode it stays where it is (the planning thread moves it), so that the control thread
        # never queues work behind the planner's on a GPU stream and never waits for it.
        if self.mode == "realtime":
            return state.detach().clone()
        return state.detach().to(device=self._plan_device(state), copy=True)

    def _plan_device(self, state: torch.Tensor) -> torch.device:
        return self._device if self._device is not None else state.device

    def _buffer_device(self, plan_device: torch.device) -> torch.device:
        """Where accepted plans are kept: the host in realtime mode (actions are read there), else the plan's."""
        return torch.device("cpu") if self.mode == "realtime" else plan_device

    def _command(self, s: torch.Tensor, command: torch.Tensor | None) -> torch.Tensor | None:
        if command is not None:
            if not isinstance(command, torch.Tensor) or command.ndim != 2 or command.shape[0] != s.shape[0]:
                shape = tuple(command.shape) if isinstance(command, torch.Tensor) else type(command).__name__
                raise DmpcError(f"command must be an (E, C) tensor with E = {s.shape[0]}, got {shape}")
            return command.detach().to(device=s.device, dtype=s.dtype, copy=True)
        if self._command_pos is None:
            return None
        return s[:, self._command_pos].clone()

    def _command_changed(self, new: torch.Tensor | None, old: torch.Tensor | None) -> bool:
        if new is None and old is None:
            return False
        if new is None or old is None or new.shape != old.shape:
            return True
        return bool(((new - old).abs() > self.command_tol).any())

    def _plan_kind(self, t: int, cmd: torch.Tensor | None) -> tuple[bool, str]:
        """(cold, reason) for a plan started at tick ``t``."""
        active = self._active
        if active is None:
            return True, "no_plan"
        if self.cache_skip == 0:
            return True, "no_cache"
        if self._force_cold:
            return True, "failed"
        if self._refresh_requested:
            return True, "requested"
        if self.cache_refresh and self._command_changed(cmd, active.command):
            return True, "command"
        if self.refresh_every > 0 and self._warm_run >= self.refresh_every - 1:
            return True, "periodic"
        if active.index(t) > self.horizon:
            return True, "stale"
        return False, "warm"

    def _start(self, s0: torch.Tensor, cmd: torch.Tensor | None, *, cold: bool, warm: torch.Tensor | None,
               synchronous: bool, warm_rows: int | None = None) -> _Job:
        c = self._counters
        c.plans += 1
        if cold:
            c.cold_plans += 1
            self._warm_run = 0
        else:
            c.warm_plans += 1
            self._warm_run += 1
        self._force_cold = False
        self._refresh_requested = False
        skip = 0 if cold else self.cache_skip
        job = _Job(plan_id=self._next_id, origin=self._tick, due=self._tick + self.replan_margin, cold=cold,
                   command=cmd)
        self._next_id += 1
        run = self._make_runner(s0, None if cold else warm, skip, None if cold else warm_rows)
        if synchronous:
            job.outcome = run()
        else:
            job.future = self._get_executor().submit(run)
        self._job = job
        return job

    def _make_runner(self, s0: torch.Tensor, warm: torch.Tensor | None, skip: int,
                     warm_rows: int | None = None) -> Callable[[], _Outcome]:
        """The sampler call as a closure (run inline in lockstep mode, on the planning thread in realtime)."""
        sampler, generator = self.sampler, self._generator
        plan_dev = self._plan_device(s0)
        buffer_dev = self._buffer_device(plan_dev)

        def run() -> _Outcome:
            t0 = time.perf_counter()
            traj: torch.Tensor | None = None
            result: Any = None
            error: BaseException | None = None
            finite = False
            try:
                result = sampler.plan(s0.to(plan_dev), warm_start=None if warm is None else warm.to(plan_dev),
                                      skip_steps=skip, generator=generator, warm_rows=warm_rows)
                traj = result.trajectory
                if not isinstance(traj, torch.Tensor):
                    raise DmpcError(f"the sampler's result has no trajectory tensor ({type(traj).__name__})")
                finite = finite_on_host(traj)  # also waits for the device to finish the plan
                traj = traj.detach().to(buffer_dev)
            except BaseException as exc:  # noqa: BLE001 - handed to the control thread, which re-raises all but NaN
                result, traj, error = None, None, exc
            latency = (time.perf_counter() - t0) * 1e3 - float(getattr(result, "recording_ms", 0.0) or 0.0)
            return _Outcome(trajectory=traj, finite=finite, result=result, error=error, latency_ms=latency)

        return run

    def _get_executor(self) -> ThreadPoolExecutor:
        with self._lock:
            if self._executor is None:
                self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="dmpc-planner")
            return self._executor

    def _consume(self, t: int) -> None:
        """Accept or discard the plan in flight if it is due and finished; count a miss if due and not."""
        job = self._job
        if job is None:
            return
        outcome = job.poll()
        if outcome is not None and outcome.error is not None and not self._absorbed(outcome.error):
            self._job = None
            raise outcome.error  # not a planning failure (an interrupt; a bug when not absorbing): at once
        if t < job.due:
            return
        if outcome is None:
            if not job.missed:
                job.missed = True
                self._counters.deadline_misses += 1
            return
        self._job = None
        self._accept(job, outcome)

    def _absorbed(self, error: BaseException) -> bool:
        """Does this exception of a plan make a failed plan (True) or propagate (False)?"""
        return isinstance(error, PlanFailure) or (self.absorb_errors and isinstance(error, Exception))

    def _count_failure(self, error: BaseException | None) -> None:
        c = self._counters
        c.non_finite_plans += 1
        if error is None:
            kind, where, text = "non_finite", "trajectory", "the plan's trajectory holds NaN/inf"
        else:
            if isinstance(error, PlanFailure):
                kind, where = error.kind, error.where
            else:
                kind, where = "error", type(error).__name__
            text = str(error) or type(error).__name__
        c.failures[kind] = c.failures.get(kind, 0) + 1
        if where:
            c.failures[f"{kind}:{where}"] = c.failures.get(f"{kind}:{where}", 0) + 1
        if c.first_failure is None:
            c.first_failure = f"{kind}: {text}"
        self._force_cold = True

    def _accept(self, job: _Job, outcome: _Outcome) -> None:
        c = self._counters
        if outcome.error is not None and not self._absorbed(outcome.error):
            raise outcome.error
        c.latency_ms.append(outcome.latency_ms)
        c.latency_cold.append(job.cold)
        (c.cold_latency_ms if job.cold else c.warm_latency_ms).append(outcome.latency_ms)
        traj = outcome.trajectory
        if traj is not None:
            expected = (self._num_envs, self.horizon + 1, self.layout.dim)
            if tuple(traj.shape) != expected:
                raise DmpcError(f"the sampler returned a plan of shape {tuple(traj.shape)}, expected {expected}")
        if traj is None or not outcome.finite:
            self._count_failure(outcome.error)
            return
        self._active = PlanBuffer(trajectory=traj, origin=job.origin, command=job.command, result=outcome.result,
                                  cold=job.cold, plan_id=job.plan_id)
