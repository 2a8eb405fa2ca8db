"""Closed-loop evaluation, what `dmpc run` does: the MPC controller drives robot envs; every step is scored.

    summary = run_one(task, out_dir)                        # load the planner, run, write the results
    summary = run_episodes(task, planner, out_dir)          # the same with a planner already built

Per batch of E = ``run.num_envs`` envs, one episode each, all planned in one batched call (the
rollout loop of :mod:`dmpc.apps.rollout`). Written to ``out_dir``: ``steps.csv`` (one row per env
step, appended per batch, so a killed run keeps every finished batch) and ``summary.json``.

Measures, over the recorded steps of all episodes:
- stability: fraction of episodes that reach the end without a fall;
- the robot's own measures (its entry's ``metrics``: for the Go2 E_v, energy per metre, power);
- each reward term's mean on the planned (best) trajectories and on executed windows of L = H + 1
  steps (the states the controller saw and the actions it sent);
- constraint violation (max) of the planned trajectories and of the executed windows;
- plan latency p50 / p99 (all plans, and the warm-started ones: the steady state); the control
  rate the planner sustains in real time at its p99 latency (:func:`sustained_rate`), and the
  wall-clock rate of the simulated loop;
- the mean of every element of the layout's ``q`` field, when it has one (joint means).
"""

from __future__ import annotations

import csv
import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dmpc import robots
from dmpc.apps.planner import Planner, build_planner, build_policy_planner, load_task_checkpoint
from dmpc.apps.rollout import rollout
from dmpc.errors import DmpcError
from dmpc.io.files import atomic_write_bytes, atomic_write_text, disk_errors, ensure_dir
from dmpc.layout import Trajectory
from dmpc.mpc.runtime import MPCController
from dmpc.task import Task

STEP_COLUMNS_HEAD = ("episode", "step", "time")
SETTLE_S = 1.0  # executed violations are also reported from this time on (the start pose is the env's)


@dataclass
class EpisodeSummary:
    """What a run measured; ``measures`` are the robot's own (flattened into summary.json)."""

    task: str
    episodes: int
    seconds: float
    stability: float
    falls: int
    measures: dict[str, float | None]
    reward_terms_planned: dict[str, float]
    reward_terms_executed: dict[str, float]
    violation_planned_max: float
    violation_executed_max: float
    plan_latency_ms_p50: float
    plan_latency_ms_p99: float
    plan_latency_warm_ms_p50: float | None  # the steady state: warm-started plans only (None: none)
    plan_latency_warm_ms_p99: float | None
    control_rate_hz_loop: float
    control_rate_hz_planner: float
    plans: int
    cold_plans: int
    deadline_misses: int
    stale_ticks: int  # ticks that played past the end of the active plan (a late plan in realtime)
    nonfinite_plans: int  # every failed plan (NaN/inf, or a term that raised); control went on
    failures: dict[str, int] = field(default_factory=dict)  # by kind, and by kind:where (term)
    first_failure: str | None = None
    violation_executed_settled_max: float | None = None  # executed windows starting after SETTLE_S
    unscored_windows: int = 0  # executed windows left out of reward_terms_executed (a term failed on them)
    reward_contributions: dict[str, dict[str, float | None]] = field(default_factory=dict)
    consistency_rms: dict[str, float] = field(default_factory=dict)  # state field -> planned vs executed RMS
    term_fields: dict[str, list[str]] = field(default_factory=dict)  # the fields each term reads
    joint_means: dict[str, float] = field(default_factory=dict)
    overrides: list[str] = field(default_factory=list)
    video: str | None = None  # the clip of the first episode, when one was rendered
    clock: str = "lockstep"
    loop_overruns: int = 0  # realtime: ticks whose env step + act alone took longer than dt

    def measure(self, name: str) -> float | None:
        """A robot measure by name (None when the robot does not measure it)."""
        return self.measures.get(name)

    def to_dict(self) -> dict[str, Any]:
        data = asdict(self)
        measures = data.pop("measures")
        head = {k: data.pop(k) for k in ("task", "episodes", "seconds", "stability", "falls")}
        return {**head, **measures, **data}

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, allow_nan=False, default=float)


class _NoMetrics:
    """For a robot whose entry gives no metrics: no extra columns or measures."""

    columns: tuple[str, ...] = ()
    labels: dict[str, tuple[str, str]] = {}

    def start(self, key: int, info: dict[str, Any]) -> None:
        return None

    def step(self, key: int, info: dict[str, Any]) -> list[Any]:
        return []

    def summary(self) -> dict[str, float | None]:
        return {}


def robot_metrics(robot: str, dt: float) -> Any:
    """The robot's metrics accumulator (its entry's ``metrics``), or one that measures nothing."""
    ref = robots.get(robot).metrics
    return _NoMetrics() if ref is None else robots.resolve(ref, f"robot '{robot}' metrics")(dt)


class MPCPolicy:
    """The MPC controller as a rollout policy: one batched plan for the E envs, actions as float64.

    ``before_act(t)`` runs before tick t's action (a weight schedule), ``after_act(controller)``
    after it (scoring a new plan).
    """

    def __init__(self, controller: MPCController, device: torch.device, *,
                 before_act: Callable[[int], None] | None = None,
                 after_act: Callable[[MPCController], None] | None = None) -> None:
        self.controller, self.device = controller, device
        self.before_act, self.after_act = before_act, after_act
        self.tick = 0
        self.last_states = np.zeros((0, 0))  # (E, S) the states of the tick being acted on

    def _tensor(self, states: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(states, dtype=torch.float32, device=self.device)

    def reset(self, states: np.ndarray, observations: list[Any], infos: list[dict[str, Any]]) -> None:
        self.tick = 0
        self.controller.reset(self._tensor(states))

    def act(self, states: np.ndarray, observations: list[Any], infos: list[dict[str, Any]]) -> np.ndarray:
        self.last_states = states
        if self.before_act is not None:
            self.before_act(self.tick)
        action = self.controller.act(self._tensor(states))
        if self.after_act is not None:
            self.after_act(self.controller)
        self.tick += 1
        return action.detach().cpu().numpy().astype(np.float64)


class _Scores:
    """Planned and executed per-term rewards and constraint violations of a run."""

    def __init__(self, objective: Any, plans_states: bool = True) -> None:
        self.objective = objective
        self.plans_states = plans_states  # False: the plans hold no states to score (a Diffusion Policy)
        self.planned: dict[str, list[float]] = {}
        self.executed: dict[str, list[float]] = {}
        self.viol_planned: list[float] = []
        self.viol_executed: list[float] = []
        self.viol_executed_settled: list[float] = []
        self.unscored_windows = 0  # executed windows a term failed on (NaN or an exception): left out
        self._last: Any = None

    def plan(self, controller: MPCController) -> None:
        """Record the active plan's per-term rewards and violation, once per new plan."""
        result, plan = controller.last_result, controller.last_plan
        if result is None or plan is None or result is self._last:
            return
        self._last = result
        for name, value in getattr(result, "reward_terms", {}).items():
            self.planned.setdefault(name, []).extend(value.detach().float().cpu().tolist())
        if self.objective.constraints is not None and self.plans_states:
            self.viol_planned.append(float(self.objective.constraints.violation(plan).max()))

    def executed_windows(self, rows: list[np.ndarray], layout: Any, dt: float, H: int) -> None:
        """Score executed windows of H+1 steps (stride H+1) with the task's reward and constraints.

        The violation is also kept apart for the windows that start after :data:`SETTLE_S` (the
        robot starts where the env puts it, which may lie outside a tightened set)."""
        spans = [(arr, s) for arr in rows for s in range(0, len(arr) - H, H + 1)]
        if not spans:
            return
        starts = [s for _, s in spans]
        tau = torch.as_tensor(np.stack([arr[s:s + H + 1] for arr, s in spans]), dtype=torch.float32)
        try:
            out = self.objective.reward(Trajectory(tau, layout, dt))
            scored = [(out, tau, starts)]
        except Exception:  # a term failed on some window: score them one by one, leave the failing ones out
            scored = []
            for w, s in zip(tau, starts, strict=True):
                try:
                    scored.append((self.objective.reward(Trajectory(w[None], layout, dt)), w[None], [s]))
                except Exception:
                    self.unscored_windows += 1
        for out, _, _ in scored:
            for name, value in out.terms.items():
                self.executed.setdefault(name, []).extend(value.detach().float().tolist())
        if self.objective.constraints is not None and scored:
            kept = torch.cat([w for _, w, _ in scored])
            viol = self.objective.constraints.violation(kept).detach().float()
            self.viol_executed.append(float(viol.max()))
            settled = torch.tensor([s * dt >= SETTLE_S for _, _, ss in scored for s in ss])
            if settled.any():
                self.viol_executed_settled.append(float(viol[settled].max()))


class _Pacer:
    """The realtime clock: tick t ends at start + (t + 1) dt of wall time; the loop sleeps the rest.

    A tick whose own work overran its slot is counted (``overruns``) and the clock restarts from now,
    so one slow tick does not make the next ones run back to back.
    """

    def __init__(self, dt: float) -> None:
        self.dt = float(dt)
        self.start = time.perf_counter()
        self.base = 0
        self.overruns = 0

    def wait(self, tick: int) -> None:
        deadline = self.start + (tick + 1 - self.base) * self.dt
        now = time.perf_counter()
        if now > deadline:
            self.overruns += 1
            self.start, self.base = now, tick + 1
            return
        time.sleep(deadline - now)


class _Consistency:
    """How closely the robot followed its plans: per state field, the RMS between the planned state of the
    tick a plan row belongs to and the state actually observed at that tick (alive envs, while the
    plan covers the tick: row index 1..H)."""

    def __init__(self, layout: Any, enabled: bool = True) -> None:
        self.layout, self.enabled = layout, enabled
        self.state_cols = layout.indices("state")
        self.sq = np.zeros(len(self.state_cols))
        self.count = 0

    def tick(self, controller: MPCController, states: np.ndarray, alive: list[bool]) -> None:
        """``states`` (E, S): what the controller was given at this tick (before acting on it)."""
        plan = controller.active_plan
        if plan is None or not self.enabled:
            return
        i = plan.index(controller.tick - 1)  # the tick just acted on
        if not 1 <= i <= plan.horizon:
            return
        planned = plan.trajectory[:, i, self.state_cols].detach().cpu().numpy().astype(np.float64)
        keep = np.asarray(alive, dtype=bool)
        if keep.any():
            self.sq += ((planned[keep] - states[keep]) ** 2).sum(axis=0)
            self.count += int(keep.sum())

    def rms(self) -> dict[str, float]:
        if not self.count:
            return {}
        per_col = np.sqrt(self.sq / self.count)
        out = {}
        for f in self.layout.fields:
            if f.kind == "state":
                cols = [self.state_cols.index(c) for c in self.layout.index(f.name)]
                out[f.name] = float(np.sqrt(np.mean(per_col[cols] ** 2)))
        return out


def term_fields(objective: Any, layout: Any, length: int, dt: float) -> dict[str, list[str]]:
    """The layout fields each reward term reads: those where its gradient at a random trajectory is not 0."""
    tau = torch.randn(4, length, layout.dim).requires_grad_(True)
    out: dict[str, list[str]] = {}
    for name, _, fn in getattr(objective.reward, "_entries", []):
        try:
            with torch.enable_grad():
                r = fn(Trajectory(tau, layout, dt))
                grad = torch.autograd.grad(r.sum(), tau, allow_unused=True)[0] if r.requires_grad else None
        except Exception:  # noqa: BLE001 - a term that fails here is reported where it plans
            grad = None
        if grad is None:
            out[name] = []
            continue
        used = (grad != 0).any(dim=(0, 1))
        out[name] = [f.name for f in layout.fields if bool(used[layout.index(f.name)].any())]
    return out


def contributions(weights: dict[str, float], planned: dict[str, float],
                  executed: dict[str, float]) -> dict[str, dict[str, float | None]]:
    """Per term: weight, planned and executed value, weight x value, and its share of sum |weight x value|."""
    out: dict[str, dict[str, float | None]] = {}
    for which, values in (("planned", planned), ("executed", executed)):
        weighted = {k: weights.get(k, 1.0) * v for k, v in values.items()}
        total = sum(abs(v) for v in weighted.values())
        for k, v in values.items():
            row = out.setdefault(k, {"weight": weights.get(k, 1.0)})
            row[which] = v
            row[f"{which}_weighted"] = weighted[k]
            row[f"{which}_share"] = abs(weighted[k]) / total if total > 0 else None
    return out


def _weight_schedule(task: Task, reward: Any, controller: MPCController, dt: float) -> Callable[[int], None] | None:
    """The per-tick hook that applies ``run.weight_schedule`` (a change makes the next plan cold)."""
    run = task.spec.run
    if not run.weight_schedule:
        return None
    base = dict(reward.weights)
    state = {"weights": {**base, **run.weights_at(0.0)}}
    reward.set_weights(state["weights"])

    def hook(tick: int) -> None:
        now = {**base, **run.weights_at(tick * dt)}
        if now != state["weights"]:
            state["weights"] = now
            reward.set_weights(now)
            controller.request_refresh()

    return hook


class _Run:
    """What a run accumulates over its batches of envs."""

    def __init__(self, task: Task, planner: Planner) -> None:
        self.task, self.planner = task, planner
        layout = planner.layout
        self.metrics = robot_metrics(task.spec.robot, planner.dt)
        self.scores = _Scores(planner.objective, planner.plans_states)
        self.q_cols = layout.index("q") if "q" in layout.names else []
        self.q_names = list(layout.field("q").elements or []) if self.q_cols else []
        self.q_sum, self.q_count = np.zeros(len(self.q_cols)), 0
        self.falls = self.episodes = self.ticks = 0
        self.loop_time = 0.0
        self.stats: list[dict[str, Any]] = []
        self.steps = int(round(task.spec.run.seconds / planner.dt))
        self.consistency = _Consistency(layout, enabled=planner.plans_states)
        self.overruns = 0  # realtime clock: ticks whose own work (env step + act) took longer than dt

    def batch(self, first: int, envs: list[Any], csv_rows: list[list[Any]],
              on_tick: Callable[[dict[str, Any]], None] | None,
              on_step: Callable[[int, int, dict[str, Any]], None] | None) -> None:
        """One batch: episodes ``first .. first + len(envs) - 1``, planned together."""
        spec, planner, dt = self.task.spec, self.planner, self.planner.dt
        n = len(envs)
        alive = [True] * n
        controller = MPCController.from_spec(planner.sampler, planner.layout, spec.planner, mode=spec.run.clock,
                                             seed=spec.seed + first)
        pace = _Pacer(dt) if spec.run.clock == "realtime" else None

        def step_hook(i: int, step: int, info: dict[str, Any], terminated: bool, truncated: bool) -> None:
            if on_step is not None:
                on_step(first + i, step, info)
            values = self.metrics.step(first + i, info)
            if self.q_cols:
                self.q_sum += np.asarray(info["state"], dtype=np.float64)[self.q_cols]  # what the robot did
                self.q_count += 1
            csv_rows.append([first + i, step, round((step + 1) * dt, 4), *values, int(bool(terminated))])
            alive[i] = alive[i] and not (terminated or truncated)

        def tick_hook(step: int) -> None:
            if pace is not None:
                pace.wait(step)
            if on_tick is not None:
                on_tick({"episode": first, "step": step, "steps": self.steps, "alive": sum(alive),
                         "stats": controller.stats(),
                         "terms": {k: float(np.mean(v[-50:])) for k, v in self.scores.planned.items()}})

        reward = planner.objective.reward
        base_weights = dict(reward.weights) if spec.run.weight_schedule else {}
        def after_act(ctrl: MPCController) -> None:
            self.scores.plan(ctrl)
            self.consistency.tick(ctrl, policy.last_states, alive)

        policy = MPCPolicy(controller, planner.device,
                           before_act=_weight_schedule(self.task, reward, controller, dt), after_act=after_act)
        t0 = time.perf_counter()
        try:
            out = rollout(envs, policy, self.steps, seeds=[spec.seed * 10_007 + first + i for i in range(n)],
                          state_dim=planner.layout.state_dim,
                          on_start=lambda i, info: self.metrics.start(first + i, info),
                          on_step=step_hook, on_tick=tick_hook)
            self.loop_time += time.perf_counter() - t0
            self.ticks += out.ticks
            self.stats.append(controller.stats())
            if pace is not None:
                self.overruns += pace.overruns
        finally:
            controller.close()
            if base_weights:
                reward.set_weights(base_weights)
        self.falls += out.falls
        self.episodes += n
        self.scores.executed_windows([ep.rows("states", "actions") for ep in out.episodes], planner.layout, dt,
                                     planner.horizon)


def run_episodes(task: Task, planner: Planner, out_dir: Path, *, env_factory: Callable[[dict[str, Any]], Any],
                 overrides: list[str] | None = None,
                 on_tick: Callable[[dict[str, Any]], None] | None = None,
                 on_step: Callable[[int, int, dict[str, Any]], None] | None = None) -> EpisodeSummary:
    """Run ``task.spec.run.episodes`` closed-loop episodes and write steps.csv + summary.json in ``out_dir``.

    ``on_tick(view)`` is called once per control tick (the live view); ``on_step(episode, step, info)``
    after every env step with the env's info dict (for measurements the summary does not make).
    """
    spec, run = task.spec, task.spec.run
    ensure_dir(out_dir)
    state = _Run(task, planner)
    csv_path = out_dir / "steps.csv"
    with disk_errors(csv_path), csv_path.open("w", newline="") as fh:
        csv.writer(fh).writerow((*STEP_COLUMNS_HEAD, *state.metrics.columns, "fallen"))
    first = 0
    while first < run.episodes:
        envs = [env_factory(spec.env) for _ in range(min(run.num_envs, run.episodes - first))]
        rows: list[list[Any]] = []
        try:
            state.batch(first, envs, rows, on_tick, on_step)
        finally:
            for env in envs:
                env.close()
        with disk_errors(csv_path), csv_path.open("a", newline="") as fh:
            csv.writer(fh).writerows(rows)
        first += len(envs)
    summary = _summarize(state)
    summary.overrides = list(overrides or [])
    atomic_write_text(out_dir / "summary.json", summary.to_json())
    write_latency_histogram(state.stats, out_dir / "latency.png", planner.dt * task.spec.planner.replan_margin)
    consumed = sum(len(s.get("latency_ms", [])) for s in state.stats)  # plans that finished (ok or failed)
    if consumed and summary.nonfinite_plans >= consumed:
        raise DmpcError(f"every plan failed ({consumed} of {consumed}); the first: {summary.first_failure} "
                        f"(results in {out_dir})")
    return summary


def _summarize(run: _Run) -> EpisodeSummary:
    spec, scores, stats_all = run.task.spec, run.scores, run.stats
    falls, episodes, H, dt = run.falls, run.episodes, run.planner.horizon, run.planner.dt
    latencies = [x for s in stats_all for x in s.get("latency_ms", [])]
    p50 = float(np.percentile(latencies, 50)) if latencies else 0.0
    p99 = float(np.percentile(latencies, 99)) if latencies else 0.0
    warm = [x for s in stats_all for x, cold in zip(s.get("latency_ms", []), s.get("latency_cold", []), strict=True)
            if not cold]
    planned = {k: float(np.mean(v)) for k, v in scores.planned.items()}
    executed = {k: float(np.mean(v)) for k, v in scores.executed.items()}
    weights = dict(getattr(run.planner.objective.reward, "weights", {}))
    return EpisodeSummary(
        task=spec.name, episodes=episodes, seconds=spec.run.seconds,
        stability=1.0 - falls / max(episodes, 1), falls=falls, measures=run.metrics.summary(),
        reward_terms_planned=planned, reward_terms_executed=executed,
        reward_contributions=contributions(weights, planned, executed),
        consistency_rms=run.consistency.rms(),
        term_fields=term_fields(run.planner.objective, run.planner.layout, H + 1, dt),
        violation_planned_max=float(max(scores.viol_planned, default=0.0)),
        violation_executed_max=float(max(scores.viol_executed, default=0.0)),
        violation_executed_settled_max=max(scores.viol_executed_settled, default=None),
        plan_latency_ms_p50=p50, plan_latency_ms_p99=p99,
        plan_latency_warm_ms_p50=float(np.percentile(warm, 50)) if warm else None,
        plan_latency_warm_ms_p99=float(np.percentile(warm, 99)) if warm else None,
        control_rate_hz_loop=run.ticks / run.loop_time if run.loop_time > 0 else 0.0,
        control_rate_hz_planner=sustained_rate(H, spec.planner.replan_margin, dt, p99 / 1000.0),
        plans=sum(int(s.get("plans", 0)) for s in stats_all),
        cold_plans=sum(int(s.get("cold_plans", 0)) for s in stats_all),
        deadline_misses=sum(int(s.get("deadline_misses", 0)) for s in stats_all),
        stale_ticks=sum(int(s.get("stale_ticks", 0)) for s in stats_all),
        clock=spec.run.clock, loop_overruns=run.overruns,
        nonfinite_plans=sum(int(s.get("non_finite_plans", 0)) for s in stats_all),
        failures=_merged_failures(stats_all),
        unscored_windows=scores.unscored_windows,
        first_failure=next((s["first_failure"] for s in stats_all if s.get("first_failure")), None),
        joint_means={name: float(run.q_sum[j] / run.q_count) for j, name in enumerate(run.q_names)}
        if run.q_count else {},
    )


def write_latency_histogram(stats_all: list[dict[str, Any]], path: Path, budget_s: float) -> None:
    """latency.png: cold and warm plan latencies, with the replan margin's time budget D dt marked."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    warm = [x for s in stats_all for x, c in zip(s.get("latency_ms", []), s.get("latency_cold", []), strict=True)
            if not c]
    cold = [x for s in stats_all for x, c in zip(s.get("latency_ms", []), s.get("latency_cold", []), strict=True)
            if c]
    if not warm and not cold:
        return
    fig, ax = plt.subplots(figsize=(5.5, 3.2), dpi=100)
    top = max(warm + cold)
    bins = np.linspace(0.0, top * 1.05 + 1e-9, 40)
    if warm:
        ax.hist(warm, bins=bins, alpha=0.7, label=f"warm ({len(warm)})")
    if cold:
        ax.hist(cold, bins=bins, alpha=0.7, label=f"cold ({len(cold)})")
    if budget_s > 0:
        ax.axvline(budget_s * 1e3, color="tab:red", ls="--", label=f"budget D dt = {budget_s * 1e3:.0f} ms")
    ax.set_xlabel("plan latency (ms)")
    ax.set_ylabel("plans")
    ax.legend(fontsize=7)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def _merged_failures(stats_all: list[dict[str, Any]]) -> dict[str, int]:
    out: dict[str, int] = {}
    for s in stats_all:
        for k, v in s.get("failures", {}).items():
            out[k] = out.get(k, 0) + int(v)
    return out


def sustained_rate(horizon: int, margin: int, dt: float, latency_s: float) -> float:
    """Control rate (Hz) a real-time loop keeps when each plan takes ``latency_s``.

    A plan starts every P = H - D ticks (P = H when D = 0) and has D ticks of buffered actions to
    finish in; beyond that the controller holds the last action, so one cycle of P fresh actions
    lasts P dt + max(0, latency - D dt).
    """
    period = horizon - margin if margin > 0 else horizon
    cycle = period * dt + max(0.0, latency_s - margin * dt)
    return period / cycle


def check_env(task: Task) -> None:
    """The task's env config is valid for its robot (one line naming the key otherwise)."""
    try:
        robots.config_class(task.spec.robot).coerce(task.spec.env)
    except DmpcError as exc:
        raise DmpcError(f"env: {exc}") from None


def prepare_planner(task: Task, *, record: bool = True) -> Planner:
    """Everything ``dmpc run`` checks before it steps physics: the env config, the device, the checkpoint
    (found, loads, its layout is the robot's), the planner settings against it, and the batch size.
    ``record``: see :func:`~dmpc.apps.planner.build_planner`."""
    check_env(task)
    if task.spec.planner.kind == "diffusion_policy":
        return build_policy_planner(task)
    return build_planner(task, load_task_checkpoint(task, task.spec.planner.device), record=record)


def run_one(task: Task, out: Path, overrides: list[str] | None = None, *,
            on_tick: Callable[[dict[str, Any]], None] | None = None, video: bool = False) -> EpisodeSummary:
    """Load the planner for ``task`` and run its episodes into ``out``; returns the EpisodeSummary.

    ``on_tick`` is called every control tick (a live view); ``video`` also renders a clip of one
    episode (robots whose entry has a ``render``).
    """
    planner = prepare_planner(task)
    ensure_dir(out)
    for stale in ("error.txt", "summary.json"):
        with disk_errors(out):
            (out / stale).unlink(missing_ok=True)
    atomic_write_text(out / "task.json", json.dumps(task.config, indent=2))

    def factory(env_cfg: dict[str, Any]) -> Any:
        return robots.make(task.spec.robot, env_cfg)

    try:
        summary = run_episodes(task, planner, out, env_factory=factory, overrides=overrides, on_tick=on_tick)
        if video:
            summary.video = str(render_video(task, planner, out / "episode0.mp4"))
            atomic_write_text(out / "summary.json", summary.to_json())
    except DmpcError as exc:
        atomic_write_text(out / "error.txt", f"{exc}\n")  # a failed run's folder says why
        raise
    return summary


# The clip re-runs the first episode with the planner and renders it. Measured on the shared 2-core CPU
# (EGL on llvmpipe, load ~7), `dmpc run walk run.seconds=2`: 13.5 s without video, +10 s with
# "fast" (320x240, 25 frames/s, small shadow map, no reflection or MSAA), +62 s with "high"
# (640x480, 50 frames/s, the model's own visuals): high / fast = 6.2. Per frame alone: 47 ms vs 266 ms.
VIDEO_PRESETS: dict[str, dict[str, Any]] = {
    "fast": {"fps": 25.0, "width": 320, "height": 240, "quality": "fast"},
    "high": {"fps": 50.0, "width": 640, "height": 480, "quality": "high"},
}


def render_video(task: Task, planner: Planner, path: Path, seconds: float = 10.0) -> Path:
    """A clip of the first episode (at most ``seconds``) through the robot's ``render``; returns its path."""
    render = robots.piece(task.spec.robot, "render", "dmpc run --video")
    controller = MPCController.from_spec(planner.sampler, planner.layout, task.spec.planner, seed=task.spec.seed)

    def policy(obs: Any, info: dict[str, Any]) -> Any:
        seen = info.get("observed_state", info["state"])  # what the planner may see, as in the closed loop
        state = torch.as_tensor(np.asarray(seen)[None], dtype=torch.float32, device=planner.device)
        if controller.tick == 0:
            controller.reset(state)
        return controller.act(state)[0].cpu().numpy()

    env = robots.make(task.spec.robot, task.spec.env)
    try:
        preset = VIDEO_PRESETS[task.spec.run.video_quality]
        result = render(env, policy, min(task.spec.run.seconds, seconds), path, **preset)
    finally:
        controller.close()
        env.close()
    return Path(getattr(result, "path", path))
