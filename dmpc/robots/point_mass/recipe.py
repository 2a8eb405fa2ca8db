"""The point mass's demonstrator (noisy PD control towards a goal) and what ``dmpc run`` measures on it."""

from __future__ import annotations

from typing import Any

import numpy as np

from dmpc.robots.point_mass.dynamics import DT, point_mass_layout
from dmpc.robots.recipes import ScriptedRecipe


def make_env(spec: dict[str, Any]) -> Any:
    from dmpc.robots.point_mass.env import PointMassEnv

    return PointMassEnv(goal=spec["goal"], max_steps=10**9)


def make_policy(env: Any, spec: dict[str, Any]) -> Any:
    """PD towards the spec's goal with per-episode gains and action noise."""
    rng = np.random.default_rng(spec["env_seed"] + 1)
    kp, kd, noise = rng.uniform(2.0, 8.0), rng.uniform(1.0, 4.0), rng.uniform(0.05, 0.6)
    goal = np.asarray(spec["goal"], dtype=np.float64)

    def policy(obs: Any, info: dict[str, Any]) -> np.ndarray:
        s = np.asarray(info["state"])
        return kp * (goal - s[:2]) - kd * s[2:] + noise * rng.normal(size=2)

    return policy


class PointMassRecipe(ScriptedRecipe):
    """Episodes of PD control towards a goal drawn per episode in [-1.2, 1.2]^2."""

    def __init__(self) -> None:
        super().__init__(make_env, make_policy, point_mass_layout(), dt=DT, name="point_mass")

    def spec(self, opts: Any, index: int) -> dict[str, Any]:
        spec = super().spec(opts, index)
        rng = np.random.default_rng([int(opts.seed) & 0xFFFFFFFF, int(index), 1])
        spec["goal"] = [round(float(g), 4) for g in rng.uniform(-1.2, 1.2, size=2)]
        return spec


class GoalMetrics:
    """``goal_distance``: mean distance to the env's goal over the executed steps (when it has one), and
    ``goal_tracking_exp`` = mean exp(-d^2 / 0.25), 1 at the goal (a tracking measure for ``dmpc calibrate``)."""

    columns = ("x", "y", "goal_distance")
    labels = {"goal_distance": ("mean distance to the goal", ".3f"),
              "goal_tracking_exp": ("goal tracking exp(-d^2 / 0.25)", ".4f")}

    def __init__(self, dt: float) -> None:
        self.distances: list[float] = []

    def start(self, key: int, info: dict[str, Any]) -> None:
        return None

    def step(self, key: int, info: dict[str, Any]) -> list[Any]:
        d = info.get("distance")
        if d is not None:
            self.distances.append(float(d))
        s = np.asarray(info["state"])
        return [round(float(s[0]), 4), round(float(s[1]), 4), None if d is None else round(float(d), 4)]

    def summary(self) -> dict[str, float | None]:
        if not self.distances:
            return {"goal_distance": None, "goal_tracking_exp": None}
        d = np.asarray(self.distances)
        return {"goal_distance": float(d.mean()), "goal_tracking_exp": float(np.exp(-(d**2) / 0.25).mean())}
