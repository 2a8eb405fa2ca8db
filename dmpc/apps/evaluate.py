"""Closed-loop episodes: the MPC controller drives E robot envs; every step is recorded and scored.

    result = run_episodes(task, planner, out_dir)     # -> EpisodeSummary (also summary.json)

Per batch of E = ``run.num_envs`` envs, one episode each, all planned in one batched call. An env
that falls stops being stepped (its last state keeps being fed so the batch stays rectangular).
Written to ``out_dir``: ``steps.csv`` (one row per env step, appended and flushed per batch, so a
killed run keeps every finished batch) and ``summary.json``.

Measures (over the recorded steps of all episodes):
- stability: fraction of episodes that reach the end without a fall;
- E_v = mean_t ||v_xy - v_cmd,xy|| / ||v_cmd,xy|| over steps whose planar command is non-zero;
- energy per meter: sum_t mech_power dt / horizontal distance travelled;
- each reward term's mean on the planned (best) trajectories and on executed windows;
- constraint violation (max) of the planned trajectories and of the executed windows;
- plan latency p50 / p99 (all plans, and the warm-started ones: the steady state); the control
  rate the planner sustains in real time at its p99 latency (see :func:`sustained_rate`), and the
  wall-clock rate of the simulated loop.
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

from dmpc.apps.planner import Planner
from dmpc.layout import Trajectory
from dmpc.mpc.runtime import MPCController
from dmpc.task import Task

STEP_COLUMNS = ("episode", "step", "time", "vx", "vy", "yaw_rate", "cmd_vx", "cmd_vy", "cmd_yaw", "base_height",
                "mech_power", "base_x", "base_y", "fallen")


@dataclass
class EpisodeSummary:
    task: str
    episodes: int
    seconds: float
    stability: float
    falls: int
    velocity_error: float | None
    energy_per_meter: float | None
    mean_power: float
    distance: float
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
    nonfinite_plans: int
    joint_means: dict[str, float] = field(default_factory=dict)
    overrides: list[str] = field(default_factory=list)

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2, allow_nan=False, default=float)


def _state_from(obs: np.ndarray, info: dict[str, Any]) -> np.ndarray:
    """The planner's state: the robot's state vector as the controller would see it."""
    state = info.get("observed_state")
    return np.asarray(state if state is not None else info["state"], dtype=np.float64)


class _Recorder:
    """Accumulates per-env rows of (state, action) and step measurements for one batch."""

    def __init__(self, n: int) -> None:
        self.rows: list[list[np.ndarray]] = [[] for _ in range(n)]
        self.power: list[list[float]] = [[] for _ in range(n)]
        self.vel_err: list[float] = []
        self.csv_rows: list[list[Any]] = []


def run_episodes(task: Task, planner: Planner, out_dir: Path, *, env_factory: Callable[[dict[str, Any]], Any],
                 overrides: list[str] | None = None,
                 on_tick: Callable[[dict[str, Any]], None] | None = None,
                 on_step: Callable[[int, int, dict[str, Any]], None] | None = None) -> EpisodeSummary:
    """Run ``task.spec.run.episodes`` closed-loop episodes and write steps.csv + summary.json in ``out_dir``.

    ``on_tick(view)`` is called once per control tick (the live view); ``on_step(episode, step, info)``
    after every env step with the env's info dict (for measurements the summary does not make).
    """
    spec, run = task.spec, task.spec.run
    out_dir.mkdir(parents=True, exist_ok=True)
    layout, dt, H = planner.layout, planner.dt, planner.horizon
    objective = planner.objective
    planned_terms: dict[str, list[float]] = {}
    executed_terms: dict[str, list[float]] = {}
    viol_planned: list[float] = []
    viol_exec: list[float] = []
    q_cols = layout.index("q") if "q" in layout.names else []
    q_names = list(layout.field("q").elements or []) if q_cols else []
    q_sum = np.zeros(len(q_cols))
    q_count = 0
    falls = episodes_done = 0
    total_energy = total_distance = 0.0
    power_all: list[float] = []
    vel_err: list[float] = []
    ticks = 0
    loop_time = 0.0
    stats_all: list[dict[str, Any]] = []
    steps_per_episode = int(round(run.seconds / dt))

    csv_path = out_dir / "steps.csv"
    with csv_path.open("w", newline="") as fh:
        csv.writer(fh).writerow(STEP_COLUMNS)

    reward = objective.reward
    base_weights = dict(reward.weights) if run.weight_schedule else {}
    ep_index = 0
    while ep_index < run.episodes:
        n = min(run.num_envs, run.episodes - ep_index)
        envs = [env_factory(spec.env) for _ in range(n)]
        states, positions = [], []
        for i, env in enumerate(envs):
            obs, info = env.reset(seed=spec.seed * 10_007 + ep_index + i)
            states.append(_state_from(obs, info))
            positions.append(np.asarray(info["base_pos"][:2], dtype=np.float64))
        alive = np.ones(n, dtype=bool)
        last_scored: Any = None
        rec = _Recorder(n)
        controller = MPCController.from_spec(planner.sampler, layout, spec.planner, mode="lockstep",
                                             seed=spec.seed + ep_index)
        state_t = torch.as_tensor(np.stack(states), dtype=torch.float32, device=planner.device)
        weights = {**base_weights, **run.weights_at(0.0)}
        if weights:
            reward.set_weights(weights)
        try:
            controller.reset(state_t)
            t0 = time.perf_counter()
            for step in range(steps_per_episode):
                if run.weight_schedule:  # a changed objective makes the cached plan stale: plan cold next
                    now = {**base_weights, **run.weights_at(step * dt)}
                    if now != weights:
                        weights = now
                        reward.set_weights(weights)
                        controller.request_refresh()
                state_t = torch.as_tensor(np.stack(states), dtype=torch.float32, device=planner.device)
                action = controller.act(state_t)
                if controller.last_result is not last_scored:
                    last_scored = controller.last_result
                    _score_plan(controller, objective, planned_terms, viol_planned)
                act_np = action.detach().cpu().numpy().astype(np.float64)
                for i, env in enumerate(envs):
                    if not alive[i]:
                        continue
                    rec.rows[i].append(np.concatenate([states[i], act_np[i]]))
                    obs, _, terminated, truncated, info = env.step(act_np[i])
                    if on_step is not None:
                        on_step(ep_index + i, step, info)
                    states[i] = _state_from(obs, info)
                    v, c = np.asarray(info["base_lin_vel"]), np.asarray(info["command"])
                    cmd_norm = float(np.linalg.norm(c[:2]))
                    if cmd_norm > 1e-6:
                        vel_err.append(float(np.linalg.norm(v[:2] - c[:2]) / cmd_norm))
                    power_all.append(float(info["mech_power"]))
                    total_energy += float(info["mech_power"]) * dt
                    pos = np.asarray(info["base_pos"][:2], dtype=np.float64)
                    total_distance += float(np.linalg.norm(pos - positions[i]))
                    positions[i] = pos
                    if q_cols:
                        q_sum += states[i][q_cols]
                        q_count += 1
                    rec.csv_rows.append([ep_index + i, step, round((step + 1) * dt, 4), *np.round(v, 4),
                                         *np.round(c, 4), round(float(info["base_height"]), 4),
                                         round(float(info["mech_power"]), 3), round(float(pos[0]), 4),
                                         round(float(pos[1]), 4), int(bool(terminated))])
                    if terminated:
                        alive[i] = False
                        falls += 1
                    elif truncated:
                        alive[i] = False
                ticks += 1
                if on_tick is not None:
                    on_tick({"episode": ep_index, "step": step, "steps": steps_per_episode,
                             "alive": int(alive.sum()), "stats": controller.stats(),
                             "terms": {k: float(np.mean(v[-50:])) for k, v in planned_terms.items()}})
                if not alive.any():
                    break
            loop_time += time.perf_counter() - t0
            stats_all.append(controller.stats())
        finally:
            controller.close()
            for env in envs:
                env.close()
            if base_weights:
                reward.set_weights(base_weights)
        _score_executed(rec, objective, layout, dt, H, executed_terms, viol_exec)
        with csv_path.open("a", newline="") as fh:
            csv.writer(fh).writerows(rec.csv_rows)
        episodes_done += n
        ep_index += n

    latencies = [x for s in stats_all for x in s.get("latency_ms", [])]
    p50 = float(np.percentile(latencies, 50)) if latencies else 0.0
    p99 = float(np.percentile(latencies, 99)) if latencies else 0.0
    warm = [x for s in stats_all for x, cold in zip(s.get("latency_ms", []), s.get("latency_cold", []), strict=True)
            if not cold]
    planner_rate = sustained_rate(H, spec.planner.replan_margin, dt, p99 / 1000.0)
    summary = EpisodeSummary(
        task=spec.name, episodes=episodes_done, seconds=run.seconds,
        stability=1.0 - falls / max(episodes_done, 1), falls=falls,
        velocity_error=float(np.mean(vel_err)) if vel_err else None,
        energy_per_meter=total_energy / total_distance if total_distance > 1e-3 else None,
        mean_power=float(np.mean(power_all)) if power_all else 0.0, distance=total_distance,
        reward_terms_planned={k: float(np.mean(v)) for k, v in planned_terms.items()},
        reward_terms_executed={k: float(np.mean(v)) for k, v in executed_terms.items()},
        violation_planned_max=float(max(viol_planned, default=0.0)),
        violation_executed_max=float(max(viol_exec, default=0.0)),
        plan_latency_ms_p50=p50, plan_latency_ms_p99=p99,
        plan_latency_warm_ms_p50=float(np.percentile(warm, 50)) if warm else None,
        plan_latency_warm_ms_p99=float(np.percentile(warm, 99)) if warm else None,
        control_rate_hz_loop=ticks / loop_time if loop_time > 0 else 0.0,
        control_rate_hz_planner=planner_rate,
        plans=sum(int(s.get("plans", 0)) for s in stats_all),
        cold_plans=sum(int(s.get("cold_plans", 0)) for s in stats_all),
        deadline_misses=sum(int(s.get("deadline_misses", 0)) for s in stats_all),
        nonfinite_plans=sum(int(s.get("non_finite_plans", 0)) for s in stats_all),
        joint_means={name: float(q_sum[j] / q_count) for j, name in enumerate(q_names)} if q_count else {},
        overrides=list(overrides or []),
    )
    (out_dir / "summary.json").write_text(summary.to_json())
    return summary


def _score_plan(controller: MPCController, objective: Any, terms: dict[str, list[float]],
                violations: list[float]) -> None:
    """Record the active plan's per-term rewards and constraint violation."""
    result = controller.last_result
    plan = controller.last_plan
    if result is None or plan is None:
        return
    for name, value in getattr(result, "reward_terms", {}).items():
        terms.setdefault(name, []).extend(value.detach().float().cpu().tolist())
    if objective.constraints is not None:
        violations.append(float(objective.constraints.violation(plan).max()))


def _score_executed(rec: _Recorder, objective: Any, layout: Any, dt: float, H: int,
                    terms: dict[str, list[float]], violations: list[float]) -> None:
    """Score executed windows of H+1 steps (stride H+1) with the task's reward and constraints."""
    windows = []
    for rows in rec.rows:
        arr = np.asarray(rows)
        for s in range(0, len(arr) - H, H + 1):
            windows.append(arr[s:s + H + 1])
    if not windows:
        return
    tau = torch.as_tensor(np.stack(windows), dtype=torch.float32)
    out = objective.reward(Trajectory(tau, layout, dt))
    for name, value in out.terms.items():
        terms.setdefault(name, []).extend(value.detach().float().tolist())
    if objective.constraints is not None:
        violations.append(float(objective.constraints.violation(tau).max()))


def sustained_rate(horizon: int, margin: int, dt: float, latency_s: float) -> float:
    """Control rate (Hz) a real-time loop keeps when each plan takes ``latency_s``.

    A plan starts every P = H - D ticks (P = H when D = 0) and has D ticks of buffered actions to
    finish in; beyond that the controller holds the last action, so one cycle of P fresh actions
    lasts P dt + max(0, latency - D dt).
    """
    period = horizon - margin if margin > 0 else horizon
    cycle = period * dt + max(0.0, latency_s - margin * dt)
    return period / cycle
