"""The Go2 env's configuration (pydantic models, no MuJoCo): what a task's ``env:`` section may say.

Split from :mod:`dmpc.robots.go2.env` so that validating a task (``dmpc validate``) reads it without
importing MuJoCo or gymnasium; ``dmpc.robots.go2.env`` re-exports every name.
"""

from __future__ import annotations

import math
from typing import ClassVar, Literal

import numpy as np
import pydantic
from pydantic_core import PydanticCustomError

from dmpc.robots.go2 import constants as C
from dmpc.robots.go2 import randomization as R
from dmpc.robots.go2.randomization import RandomizationConfig, Range, StrictModel

GRAVITY = 9.81
Vec3 = tuple[float, float, float]
Segment = tuple[float, float, float, float]  # (duration_s, vx, vy, yaw_rate)

# The paper's omni-directional deployment test: forward, then forward while turning, then backward.
PAPER_SCHEDULE: tuple[Segment, ...] = ((3.0, 0.8, 0.0, 0.0), (3.0, 0.5, 0.0, 1.0), (3.0, -0.8, 0.0, 0.0))


class CommandConfig(StrictModel):
    """Velocity command: ``fixed`` value, ``random`` (one sample per episode) or a ``schedule``.

    A schedule is a list of ``(duration_s, vx, vy, yaw_rate)`` segments; after the last segment its
    command is held.
    """

    section: ClassVar[str] = "command"

    mode: Literal["fixed", "random", "schedule"] = "fixed"
    value: Vec3 = (0.5, 0.0, 0.0)
    vx: Range = (-1.0, 1.0)
    vy: Range = (-0.5, 0.5)
    yaw: Range = (-1.0, 1.0)
    schedule: list[Segment] = list(PAPER_SCHEDULE)

    @pydantic.field_validator("vx", "vy", "yaw")
    @classmethod
    def _range(cls, value: Range) -> Range:
        return R._check_range(value)  # type: ignore[return-value]

    @pydantic.field_validator("schedule")
    @classmethod
    def _schedule(cls, value: list[Segment]) -> list[Segment]:
        for seg in value:
            if not seg[0] > 0:
                raise PydanticCustomError("schedule", "segment durations must be positive, got {d}", {"d": seg[0]})
        return value

    @pydantic.model_validator(mode="after")
    def _nonempty(self) -> CommandConfig:
        if self.mode == "schedule" and not self.schedule:
            raise ValueError("mode 'schedule' needs at least one segment in 'schedule'")
        return self

    def at(self, t: float) -> np.ndarray:
        """Scheduled command at time ``t`` (s) since reset."""
        acc = 0.0
        for dur, vx, vy, yaw in self.schedule:
            acc += dur
            if t < acc - 1e-9:
                return np.array([vx, vy, yaw])
        return np.array(self.schedule[-1][1:])


class PushConfig(StrictModel):
    """External pushes: at each time in ``times_s`` the base velocity jumps by ``speed`` along ``direction``.

    ``direction`` is (x, y) in the heading frame (yaw-aligned; (0, 1) pushes the robot to its left) or
    in the world frame (``frame: world``).
    """

    section: ClassVar[str] = "push"

    times_s: list[float] = []
    speed: float = pydantic.Field(0.5, ge=0.0)
    direction: tuple[float, float] = (0.0, 1.0)
    frame: Literal["heading", "world"] = "heading"

    @pydantic.field_validator("direction")
    @classmethod
    def _dir(cls, value: tuple[float, float]) -> tuple[float, float]:
        if math.hypot(*value) < 1e-9:
            raise PydanticCustomError("direction", "direction must be a non-zero (x, y) vector", {})
        return value

    @pydantic.field_validator("times_s")
    @classmethod
    def _times(cls, value: list[float]) -> list[float]:
        if any(t < 0 for t in value):
            raise PydanticCustomError("times", "push times must be non-negative", {})
        return sorted(value)


def pendulum_fall_time(angle_deg: float, length: float, g: float = GRAVITY) -> float:
    """Seconds a simple pendulum released at rest at ``angle_deg`` from the vertical takes to reach the
    bottom: ``sqrt(L / g) * K(sin(theta / 2))`` (complete elliptic integral of the first kind, by the
    arithmetic-geometric mean)."""
    k = math.sin(math.radians(angle_deg) / 2.0)
    a, b = 1.0, math.sqrt(1.0 - k * k)
    for _ in range(30):
        a, b = 0.5 * (a + b), math.sqrt(a * b)
    return math.sqrt(length / g) * math.pi / (2.0 * a)


class ImpactConfig(StrictModel):
    """A pendulum that strikes the trunk once (the paper's balancing test): a point mass ``mass`` kg on a
    massless rod of ``length`` m, released at rest ``angle_deg`` from the vertical, reaches its lowest
    point -- level with the trunk, touching its ``side`` face -- at ``time_s``; at the strike it moves at
    ``sqrt(2 g L (1 - cos angle))`` (3.21 m/s at 60 deg, 4.54 m/s at 90 deg for L = 1.2 m).

    A real MuJoCo body: a mocap pivot, a hinge and a sphere of radius ``radius`` (colliding with the
    robot only). It is released ``pendulum_fall_time(angle_deg, length)`` before ``time_s``, with its
    pivot placed where the trunk will be at ``time_s`` if it keeps its current planar velocity and yaw
    rate. ``collide_s`` after the first touch the bob stops colliding (one strike per episode).
    """

    section: ClassVar[str] = "impact"

    angle_deg: float = pydantic.Field(90.0, gt=0.0, lt=180.0)
    side: Literal["left", "right"] = "left"
    mass: float = pydantic.Field(3.8, gt=0.0)  # kg
    length: float = pydantic.Field(1.2, gt=0.0, le=5.0)  # m
    radius: float = pydantic.Field(0.05, gt=0.0, le=0.2)  # m, the bob's collision sphere
    collide_s: float = pydantic.Field(0.5, gt=0.0)
    time_s: float = 3.0  # s since reset, the strike

    @pydantic.field_validator("time_s")
    @classmethod
    def _time(cls, value: float, info: pydantic.ValidationInfo) -> float:
        angle, length = info.data.get("angle_deg"), info.data.get("length")
        if angle is None or length is None:  # their own error is reported
            return value
        fall = pendulum_fall_time(angle, length)
        if not value >= fall:
            raise PydanticCustomError(
                "time", "the strike at {t} s needs a release {f} s earlier, before the episode starts",
                {"t": value, "f": f"{fall:.3f}"},
            )
        return value

    @property
    def strike_speed(self) -> float:
        """m/s of the bob at its lowest point, from 1/2 m v^2 = m g L (1 - cos angle)."""
        return math.sqrt(2.0 * GRAVITY * self.length * (1.0 - math.cos(math.radians(self.angle_deg))))

    @property
    def release_s(self) -> float:
        return self.time_s - pendulum_fall_time(self.angle_deg, self.length)


class Go2Config(StrictModel):
    """Everything that defines a Go2 env. Unknown keys are refused (extra='forbid')."""

    section: ClassVar[str] = ""

    kp: float = pydantic.Field(C.DEFAULT_KP, ge=0.0)
    kd: float = pydantic.Field(C.DEFAULT_KD, ge=0.0)
    action_scale: float = pydantic.Field(C.ACTION_SCALE, gt=0.0)
    action_clip: float = pydantic.Field(C.ACTION_CLIP, gt=0.0)
    control_dt: float = pydantic.Field(C.CONTROL_DT, gt=0.0)
    sim_dt: float = pydantic.Field(C.SIM_DT, gt=0.0, le=0.01)
    episode_length_s: float = pydantic.Field(20.0, gt=0.0)
    terrain: Literal["flat", "slope", "rough"] = "flat"
    slope_deg: float = pydantic.Field(10.0, ge=0.0, le=30.0)
    rough_height: float = pydantic.Field(0.04, ge=0.0, le=0.15)
    terrain_seed: int = 0
    friction: float = pydantic.Field(1.0, ge=R.FRICTION_FLOOR)  # nominal sliding friction
    latency_s: float = pydantic.Field(0.0, ge=0.0, le=0.2)  # nominal proprioceptive latency
    command: CommandConfig = CommandConfig()
    push: PushConfig = PushConfig()
    randomization: RandomizationConfig = RandomizationConfig()
    min_base_height: float = pydantic.Field(0.10, ge=0.0)  # fall if the trunk gets lower (m above ground)
    max_tilt: float = pydantic.Field(1.0, gt=0.0, le=math.pi)  # fall if the trunk tilts more (rad)
    terminate_on_contact: bool = True  # strict criterion: fall if trunk, head, a hip or a thigh touches the ground
    fall_criterion: Literal["strict", "base_contact"] = "strict"  # which fall terminates (both are in info)
    impact: ImpactConfig | None = None  # a pendulum strike (the paper's balancing test)
    tracking_sigma: float = pydantic.Field(0.25, gt=0.0)
    reward_lin: float = 1.0
    reward_yaw: float = 0.5
    reward_alive: float = 0.2

    @pydantic.model_validator(mode="after")
    def _timing(self) -> Go2Config:
        ratio = self.control_dt / self.sim_dt
        if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
            raise ValueError(f"sim_dt {self.sim_dt} must divide control_dt {self.control_dt} into whole substeps")
        return self

    @property
    def decimation(self) -> int:
        return int(round(self.control_dt / self.sim_dt))

    @property
    def max_steps(self) -> int:
        return int(round(self.episode_length_s / self.control_dt))
