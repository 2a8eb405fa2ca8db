"""The closed-loop measures of `dmpc run` on the point mass, with planners whose plans are known exactly:
plan-execution consistency, weighted per-term contributions, the fields each term reads."""

from __future__ import annotations

import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from dmpc import robots
from dmpc.apps.evaluate import contributions, run_episodes
from dmpc.apps.planner import Planner
from dmpc.robots.point_mass import PointMass, point_mass_layout
from dmpc.task import load_task


@dataclass
class _Result:
    trajectory: torch.Tensor
    reward_terms: dict[str, torch.Tensor]


class DynamicsPlanner:
    """Plans a constant force ``force`` from s0 through the true point-mass dynamics (H = 11).

    ``bias`` adds an error to every planned position (the robot then cannot follow the plan)."""

    length = 12  # L = H + 1 rows

    def __init__(self, force: tuple[float, float], bias: float = 0.0) -> None:
        self.force = torch.tensor(force, dtype=torch.float64)
        self.bias = bias
        self.system = PointMass()

    def plan(self, s0: torch.Tensor, warm_start: Any = None, skip_steps: int = 0, generator: Any = None,
             warm_rows: Any = None) -> _Result:
        E = s0.shape[0]
        actions = self.force.expand(E, self.length, 2)
        rows = self.system.simulate(s0.to(torch.float64), actions).to(torch.float32)  # (E, 12, 6)
        rows[:, 1:, 0:2] += self.bias
        return _Result(rows, {"home": -rows[:, :, 0:2].pow(2).sum(-1).mean(-1)})


def _run(tmp_path: Path, planner: DynamicsPlanner, constraints: str = "") -> Any:
    task_file = tmp_path / "pm.yaml"
    task_file.write_text("defaults: [base, _self_]\nname: pm\nrobot: point_mass\n"
                         "rewards:\n  home: {term: field_target_l2, weight: 2.0, params: {field: pos, target: 0.0}}\n"
                         "  still: {term: field_target_l2, weight: 0.5, params: {field: vel, target: 0.0}}\n"
                         + constraints + "planner: {cache_skip: 0}\n"
                         "env: {max_steps: 1000}\nrun: {episodes: 2, num_envs: 2, seconds: 3.0, live: false}\n")
    task = load_task(task_file)
    layout = point_mass_layout()
    objective = task.build_objective(layout, 12, 0.1)
    p = Planner(sampler=planner, objective=objective, layout=layout, horizon=11, dt=0.1,  # type: ignore[arg-type]
                device=torch.device("cpu"))
    return run_episodes(task, p, tmp_path / "out", env_factory=lambda cfg: robots.make("point_mass", cfg))


def test_a_plan_executed_exactly_is_perfectly_consistent(tmp_path: Path) -> None:
    summary = _run(tmp_path, DynamicsPlanner((0.5, -0.2)))
    assert set(summary.consistency_rms) == {"pos", "vel"}
    assert max(summary.consistency_rms.values()) < 1e-5  # float32 plan vs the float64 env


def test_a_plan_the_robot_cannot_follow_shows_its_error(tmp_path: Path) -> None:
    summary = _run(tmp_path, DynamicsPlanner((0.5, -0.2), bias=0.1))
    rms = summary.consistency_rms
    assert rms["pos"] == pytest.approx(0.1, rel=1e-3) and rms["vel"] < 1e-5


def test_a_start_outside_the_set_shows_in_the_executed_violation_but_not_after_it_settles(tmp_path: Path) -> None:
    """The robot starts at rest; the set asks for vx >= 0.2 and the plan accelerates into it within 1 s."""
    moving = "constraints:\n  moving: {type: box, params: {field: vel, elements: [0], low: 0.2}}\n"
    summary = _run(tmp_path, DynamicsPlanner((1.0, 0.0)), moving)
    assert summary.violation_executed_max > 0.05
    assert summary.violation_executed_settled_max == 0.0


def test_contributions_weight_value_and_share(tmp_path: Path) -> None:
    summary = _run(tmp_path, DynamicsPlanner((0.5, -0.2)))
    c = summary.reward_contributions
    assert c["home"]["weight"] == 2.0 and c["still"]["weight"] == 0.5
    assert c["home"]["executed_weighted"] == pytest.approx(2.0 * summary.reward_terms_executed["home"])
    assert c["home"]["executed_share"] + c["still"]["executed_share"] == pytest.approx(1.0)
    assert summary.term_fields == {"home": ["pos"], "still": ["vel"]}


def test_contributions_by_hand() -> None:
    c = contributions({"a": 2.0, "b": -1.0}, {"a": 1.0, "b": 3.0}, {"a": -0.5})
    assert c["a"]["planned_weighted"] == 2.0 and c["b"]["planned_weighted"] == -3.0
    assert c["a"]["planned_share"] == pytest.approx(0.4) and c["b"]["planned_share"] == pytest.approx(0.6)
    assert c["a"]["executed_share"] == 1.0 and "executed" not in c["b"]
    assert np.isclose(c["a"]["executed_weighted"], -1.0)


class HeldPlanner(DynamicsPlanner):
    """Every plan after the first is held until ``release`` is set (at most ``timeout`` s): a planner
    far slower than its deadline, released by the environment once the episode's last tick ran."""

    def __init__(self, timeout: float = 60.0) -> None:
        super().__init__((0.2, 0.0))
        self.release = threading.Event()
        self.timeout, self.calls, self.timed_out = timeout, 0, False

    def plan(self, *args: Any, **kwargs: Any) -> _Result:
        self.calls += 1
        if self.calls > 1 and not self.release.wait(self.timeout):
            self.timed_out = True
        return super().plan(*args, **kwargs)


class CountingEnv:
    """The wrapped env, setting ``event`` at its ``ticks``-th step."""

    def __init__(self, env: Any, ticks: int, event: threading.Event) -> None:
        self._env, self._ticks, self._event, self.steps = env, ticks, event, 0

    def step(self, *args: Any, **kwargs: Any) -> Any:
        out = self._env.step(*args, **kwargs)
        self.steps += 1
        if self.steps >= self._ticks:
            self._event.set()
        return out

    def __getattr__(self, name: str) -> Any:
        return getattr(self._env, name)


def test_the_realtime_clock_never_waits_on_a_slow_planner(tmp_path: Path) -> None:
    """No plan after the first returns before the episode's 20th tick has run: a control loop that waited
    on a plan would never get there (the planner would time out). Deadlines are missed, the buffer runs
    out (stale ticks), the misses are counted, and the clock is real time (20 ticks of 0.1 s)."""
    import time

    task_file = tmp_path / "rt.yaml"
    task_file.write_text("defaults: [base, _self_]\nname: rt\nrobot: point_mass\n"
                         "rewards:\n  home: {term: field_target_l2, params: {field: pos, target: 0.0}}\n"
                         "planner: {cache_skip: 0}\nenv: {max_steps: 1000}\n"
                         "run: {clock: realtime, episodes: 1, seconds: 2.0, live: false}\n")
    task = load_task(task_file)
    layout = point_mass_layout()
    held = HeldPlanner()
    p = Planner(sampler=held, objective=task.build_objective(layout, 12, 0.1),  # type: ignore[arg-type]
                layout=layout, horizon=11, dt=0.1, device=torch.device("cpu"))
    envs: list[CountingEnv] = []

    def make_env(cfg: Any) -> CountingEnv:
        envs.append(CountingEnv(robots.make("point_mass", cfg), 20, held.release))
        return envs[-1]

    t0 = time.perf_counter()
    summary = run_episodes(task, p, tmp_path / "out", env_factory=make_env)
    wall = time.perf_counter() - t0
    assert not held.timed_out and held.calls >= 2 and envs[0].steps >= 20  # released by the 20th tick
    assert summary.clock == "realtime" and summary.deadline_misses >= 1 and summary.stale_ticks >= 1
    assert wall > 1.9  # real time: 20 ticks of 0.1 s
    assert (tmp_path / "out" / "latency.png").stat().st_size > 0
