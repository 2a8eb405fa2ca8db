"""Domain randomization of the Go2 env, with the ranges of the paper's randomization table.

Each term is a closed range ``(low, high)`` sampled uniformly once per episode (at ``reset``); ``None``
switches that term off (its nominal value is used). ``low == high`` is allowed and means a constant.
An empty or inverted range raises :class:`~dmpc.errors.DmpcError` naming the key.

Friction guard: the paper samples friction in [0, 2]. A friction coefficient of exactly 0 (or close
to it) is physically degenerate -- no tangential contact force at all, so the feet slip forever and no
controller can walk -- and MuJoCo's soft contacts then creep without end. The sampled friction is
therefore drawn from ``[max(low, FRICTION_FLOOR), high]`` with ``FRICTION_FLOOR = 0.05``; a range
entirely below the floor is refused.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
import pydantic
from pydantic_core import PydanticCustomError

from dmpc.errors import DmpcError

if TYPE_CHECKING:
    import mujoco

FRICTION_FLOOR = 0.05

Range = tuple[float, float]


def format_validation_error(exc: pydantic.ValidationError, prefix: str = "") -> DmpcError:
    """One-line DmpcError naming the offending key path of a pydantic validation error."""
    err = exc.errors()[0]
    loc = ".".join(str(p) for p in err["loc"])
    key = ".".join(p for p in (prefix, loc) if p)
    if err["type"] == "extra_forbidden":
        return DmpcError(f"{key}: unknown key")
    msg = str(err["msg"])
    if msg.startswith("Value error, "):
        msg = msg[len("Value error, "):]
    return DmpcError(f"{key or '(config)'}: {msg}")


class StrictModel(pydantic.BaseModel):
    """pydantic model with extra='forbid' whose construction errors are one-line DmpcErrors."""

    model_config = pydantic.ConfigDict(extra="forbid")
    section: ClassVar[str] = ""

    def __init__(self, **data: Any) -> None:
        try:
            super().__init__(**data)
        except pydantic.ValidationError as exc:
            raise format_validation_error(exc, self.section) from None

    @classmethod
    def coerce(cls, value: Any) -> Any:
        """Validate ``value`` (None, a dict or an instance) into a fresh instance of ``cls``."""
        if value is None:
            value = {}
        if isinstance(value, pydantic.BaseModel):
            value = value.model_dump()
        if not isinstance(value, dict):
            raise DmpcError(f"{cls.section or 'config'}: expected a mapping, got {type(value).__name__}")
        try:
            return cls.model_validate(value)
        except pydantic.ValidationError as exc:
            raise format_validation_error(exc, cls.section) from None


def _check_range(value: Range | None) -> Range | None:
    if value is None:
        return None
    lo, hi = float(value[0]), float(value[1])
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise PydanticCustomError("range", "range bounds must be finite, got [{lo}, {hi}]", {"lo": lo, "hi": hi})
    if lo > hi:
        raise PydanticCustomError(
            "range", "inverted range [{lo}, {hi}]: low must not exceed high", {"lo": lo, "hi": hi}
        )
    return (lo, hi)


class RandomizationConfig(StrictModel):
    """Per-episode domain randomization (off unless ``enabled``); defaults are the paper's ranges."""

    section: ClassVar[str] = "randomization"

    enabled: bool = False
    added_mass: Range | None = (1.0, 3.0)  # kg added to the trunk
    com_x: Range | None = (-0.2, 0.2)  # m, trunk centre-of-mass offset
    com_y: Range | None = (-0.1, 0.1)
    com_z: Range | None = (-0.05, 0.05)
    friction: Range | None = (0.0, 2.0)  # sliding friction of every geom (floored, see module doc)
    init_joint_scale: Range | None = (0.5, 1.5)  # x nominal joint position, per joint
    motor_strength: Range | None = (0.9, 1.1)  # x torque, per joint
    latency: Range | None = (0.005, 0.045)  # s, proprioceptive delay

    @pydantic.field_validator(
        "added_mass", "com_x", "com_y", "com_z", "friction", "init_joint_scale", "motor_strength", "latency"
    )
    @classmethod
    def _range(cls, value: Range | None) -> Range | None:
        return _check_range(value)

    @pydantic.field_validator("friction")
    @classmethod
    def _friction(cls, value: Range | None) -> Range | None:
        if value is not None and value[1] < FRICTION_FLOOR:
            raise PydanticCustomError(
                "range",
                "range [{lo}, {hi}] lies below the friction floor {floor} (zero friction cannot walk)",
                {"lo": value[0], "hi": value[1], "floor": FRICTION_FLOOR},
            )
        return value

    @pydantic.field_validator("init_joint_scale", "motor_strength", "latency")
    @classmethod
    def _nonneg(cls, value: Range | None) -> Range | None:
        if value is not None and value[0] < 0:
            raise PydanticCustomError(
                "range", "range [{lo}, {hi}] must be non-negative", {"lo": value[0], "hi": value[1]}
            )
        return value


@dataclass
class DomainParams:
    """One episode's physical parameters (nominal values when randomization is off)."""

    added_mass: float = 0.0
    com_offset: np.ndarray = field(default_factory=lambda: np.zeros(3))
    friction: float = 1.0
    init_joint_scale: np.ndarray = field(default_factory=lambda: np.ones(12))
    motor_strength: np.ndarray = field(default_factory=lambda: np.ones(12))
    latency_s: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        return {
            "added_mass": float(self.added_mass),
            "com_offset": self.com_offset.copy(),
            "friction": float(self.friction),
            "init_joint_scale": self.init_joint_scale.copy(),
            "motor_strength": self.motor_strength.copy(),
            "latency_s": float(self.latency_s),
        }


def _uniform(rng: np.random.Generator, rng_range: Range, size: int | None = None) -> Any:
    lo, hi = rng_range
    return rng.uniform(lo, hi, size=size) if hi > lo else (np.full(size, lo) if size else lo)


def sample(
    cfg: RandomizationConfig, rng: np.random.Generator, *, friction: float = 1.0, latency_s: float = 0.0
) -> DomainParams:
    """Draw one episode's parameters; ``friction`` and ``latency_s`` are the nominal values."""
    p = DomainParams(friction=friction, latency_s=latency_s)
    if not cfg.enabled:
        return p
    if cfg.added_mass is not None:
        p.added_mass = float(_uniform(rng, cfg.added_mass))
    for i, r in enumerate((cfg.com_x, cfg.com_y, cfg.com_z)):
        if r is not None:
            p.com_offset[i] = float(_uniform(rng, r))
    if cfg.friction is not None:
        lo, hi = cfg.friction
        p.friction = float(_uniform(rng, (max(lo, FRICTION_FLOOR), hi)))
    if cfg.init_joint_scale is not None:
        p.init_joint_scale = np.asarray(_uniform(rng, cfg.init_joint_scale, 12), dtype=np.float64)
    if cfg.motor_strength is not None:
        p.motor_strength = np.asarray(_uniform(rng, cfg.motor_strength, 12), dtype=np.float64)
    if cfg.latency is not None:
        p.latency_s = float(_uniform(rng, cfg.latency))
    return p


@dataclass
class NominalModel:
    """The model values randomization overwrites, saved once so every episode starts from them."""

    trunk_id: int
    body_mass: float
    body_ipos: np.ndarray
    geom_friction: np.ndarray

    @classmethod
    def save(cls, model: mujoco.MjModel, trunk_id: int) -> NominalModel:
        return cls(
            trunk_id=trunk_id,
            body_mass=float(model.body_mass[trunk_id]),
            body_ipos=model.body_ipos[trunk_id].copy(),
            geom_friction=model.geom_friction.copy(),
        )


def apply(model: mujoco.MjModel, data: mujoco.MjData, nominal: NominalModel, params: DomainParams) -> None:
    """Write ``params`` into ``model`` (trunk mass and CoM, friction of every geom)."""
    import mujoco  # here, not at import: the config classes above are read without MuJoCo

    t = nominal.trunk_id
    model.body_mass[t] = nominal.body_mass + params.added_mass
    model.body_ipos[t] = nominal.body_ipos + params.com_offset
    model.geom_friction[:] = nominal.geom_friction
    model.geom_friction[:, 0] = params.friction
    mujoco.mj_setConst(model, data)
