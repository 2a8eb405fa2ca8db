"""A gymnasium env of the 2-D point mass, for closed-loop tests of the MPC runtime without MuJoCo.

The dynamics are :class:`dmpc.robots.point_mass.dynamics.PointMass` itself (same DT, drag, force limit), run in
float64. Observation and ``info["state"]`` are the layout's state vector [pos x, pos y, vel x,
vel y] (``point_mass_layout()`` state columns, in order); the action is ``force`` (2,), clipped to
the force limit by the dynamics.

Reward: minus the distance from ``pos`` to the goal (0 when no goal is set). An episode is
truncated after ``max_steps`` steps and never terminates on its own.

``reset(options=...)`` accepts ``"state"`` (4,) to start from a given state and ``"goal"`` (2,)
to move the goal; otherwise pos ~ U[-init_range, init_range]^2 and vel = 0.

Importing this module registers the gymnasium id ``dmpc/PointMass-v0``.
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium
import numpy as np
import pydantic
import torch
from gymnasium import spaces

from dmpc.errors import DmpcError
from dmpc.layout import Layout
from dmpc.robots.point_mass.dynamics import DT, PointMass, point_mass_layout
from dmpc.settings import Settings

GYM_ID = "dmpc/PointMass-v0"


def _vector(value: Any, size: int, what: str) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64).reshape(-1)
    if arr.shape != (size,) or not np.all(np.isfinite(arr)):
        raise DmpcError(f"point-mass env: {what} must be {size} finite numbers, got {value!r}")
    return arr


class PointMassConfig(Settings):
    """The point-mass env's config (``env:`` of a task with ``robot: point_mass``)."""

    source: ClassVar[str] = "point-mass env"
    goal: tuple[float, float] | None = None
    max_steps: int = pydantic.Field(200, ge=1)
    init_range: float = pydantic.Field(1.0, ge=0.0)
    control_dt: float = pydantic.Field(DT, gt=0.0, description="fixed by the dynamics")

    @pydantic.field_validator("control_dt")
    @classmethod
    def _fixed(cls, v: float) -> float:
        if abs(v - DT) > 1e-12:
            raise ValueError(f"the point mass steps at {DT} s")
        return v


class PointMassEnv(gymnasium.Env[np.ndarray, np.ndarray]):
    """Single 2-D point mass; ``info["state"]`` is the (4,) float64 state vector of the layout.

    ``PointMassEnv(config)`` takes a :class:`PointMassConfig` (or its dict), or the keywords.
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, goal: Any = None, max_steps: int = 200, init_range: float = 1.0,
                 system: PointMass | None = None) -> None:
        super().__init__()
        if isinstance(goal, (dict, PointMassConfig)):  # the registry's env(config) form
            cfg = PointMassConfig.coerce(goal)
            goal, max_steps, init_range = cfg.goal, cfg.max_steps, cfg.init_range
        if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
            raise DmpcError(f"point-mass env: max_steps must be a positive integer, got {max_steps!r}")
        if not (np.isfinite(init_range) and init_range >= 0):
            raise DmpcError(f"point-mass env: init_range must be a finite number >= 0, got {init_range}")
        self.system = system or PointMass()
        self.max_steps = max_steps
        self.init_range = float(init_range)
        self.goal: np.ndarray | None = None if goal is None else _vector(goal, 2, "goal")
        limit = np.float32(self.system.force_limit)
        self.action_space = spaces.Box(-limit, limit, shape=(2,), dtype=np.float32)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(4,), dtype=np.float32)
        self._state = np.zeros(4, dtype=np.float64)
        self._action = np.zeros(2, dtype=np.float64)  # the force last applied (clipped)
        self._steps = 0

    @property
    def layout(self) -> Layout:
        return point_mass_layout()

    @property
    def dt(self) -> float:
        return self.system.dt

    @property
    def state(self) -> np.ndarray:
        """(4,) float64 copy of [pos, vel]."""
        return self._state.copy()

    def _info(self) -> dict[str, Any]:
        info: dict[str, Any] = {"state": self._state.copy(), "action": self._action.copy(), "steps": self._steps}
        if self.goal is not None:
            info["goal"] = self.goal.copy()
            info["distance"] = float(np.linalg.norm(self._state[:2] - self.goal))
        return info

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = sorted(set(options) - {"state", "goal"})
        if unknown:
            raise DmpcError(f"point-mass env: unknown reset option(s) {unknown}; valid: goal, state")
        if "goal" in options:
            self.goal = None if options["goal"] is None else _vector(options["goal"], 2, "goal")
        if options.get("state") is not None:
            self._state = _vector(options["state"], 4, "state")
        else:
            pos = self.np_random.uniform(-self.init_range, self.init_range, size=2)
            self._state = np.concatenate([pos, np.zeros(2)])
        self._action = np.zeros(2, dtype=np.float64)
        self._steps = 0
        return self._state.astype(np.float32), self._info()

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        a = _vector(action, 2, "action")
        self._action = np.clip(a, -self.system.force_limit, self.system.force_limit)
        nxt = self.system.step(torch.from_numpy(self._state)[None], torch.from_numpy(a)[None])[0]
        self._state = nxt.numpy().astype(np.float64)
        self._steps += 1
        reward = 0.0 if self.goal is None else -float(np.linalg.norm(self._state[:2] - self.goal))
        truncated = self._steps >= self.max_steps
        return self._state.astype(np.float32), reward, False, truncated, self._info()


if GYM_ID not in gymnasium.registry:
    gymnasium.register(id=GYM_ID, entry_point="dmpc.robots.point_mass.env:PointMassEnv")
