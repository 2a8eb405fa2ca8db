"""Domain randomization of the Go2 env, with the ranges of the paper's randomization table.

Each term is a closed range ``(low, high)`` sampled uniformly once per episode (at ``reset``); ``None``
switches that term off (its nominal value is used). ``low == high`` is allowed and means a constant.
An empty or inverted range, or one with no physical meaning, raises :class:`~dmpc.errors.DmpcError`
naming the key.

What each factor does, and the code family it follows
-----------------------------------------------------
The paper's table matches the Go2 configuration of the open-source Robot Parkour Learning code (Zhuang
et al., CoRL 2023), a derivative of legged_gym (Rudin et al., ETH Zurich) on Isaac Gym. Where that code
and dmpc differ, the difference is stated.

* ``added_mass`` (kg): added to the trunk's mass -- as legged_gym's added base mass. The trunk keeps
  its nominal inertia tensor. A range that would make the trunk mass <= 0 is refused.
* ``com_x/y/z`` (m): shift of the trunk's centre of mass (``body_ipos``) -- as that code's base CoM
  offset; other links untouched. A range that would move the CoM out of the trunk's envelope
  (:data:`~dmpc.robots.go2.constants.TRUNK_ENVELOPE`: trunk box, head and hip motor housings) is refused.
* ``friction``: see ``friction_model`` below. Negative values are refused.
* ``init_joint_scale``: the initial joint positions are the nominal pose times a per-joint ratio -- as
  that code; dmpc clips the result to the joint ranges (that code does not).
* ``motor_strength``: scales the PD torque (both Kp and Kd terms), per joint, once per episode -- the
  torque-side convention of the legged_gym family's later walking codes; the parkour code scales the
  action (the position offset) instead, which leaves the damping term unscaled. Its table's range is
  [0.8, 1.2]; the paper's (and dmpc's default) [0.9, 1.1].
* ``latency`` (s): a delay of the proprioceptive observation blocks (angular velocity, gravity, joint
  positions and velocities; not the command or the previous action), sampled once per episode in
  whole physics substeps (5 ms). That code resamples it every 5 s and quantizes it to whole control
  steps (0, 1 or 2 at 50 Hz); dmpc's is finer and fixed per episode.

Friction models (``friction_model``)
------------------------------------
``isaac_average`` (the default, the paper's): the sample ``f`` is the robot's material friction, written
to every robot collision shape; the ground keeps its own (the env's ``friction``, 1.0 by default).
Isaac Gym (PhysX) combines two materials by their average, so the contact friction is
``(f + ground) / 2`` -- [0.5, 1.5] for the paper's ``f`` in [0, 2] on ground 1.0. MuJoCo instead takes
the friction of the geom with the higher ``priority`` (else the element-wise maximum), so dmpc writes
the combined value into every robot geom's sliding friction and gives robot geoms priority 1 over the
ground's 0 (go2.xml): MuJoCo then uses exactly ``(f + ground) / 2``.

``effective`` (dmpc's earlier semantics): the sample is the contact friction itself, written the same
way. A friction of exactly 0 is physically degenerate (no tangential force: no gait can make progress,
and MuJoCo's soft contacts creep without end), so under this model the sample is drawn from
``[max(low, FRICTION_FLOOR), high]`` with ``FRICTION_FLOOR = 0.05``; a range wholly below the floor is
refused. With the paper's [0, 2] about a quarter of the episodes fall below 0.5, a range the paper
never trains or tests in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
import pydantic
from pydantic_core import PydanticCustomError

from dmpc.errors import DmpcError
from dmpc.robots.go2 import constants as C

if TYPE_CHECKING:
    import mujoco

FRICTION_FLOOR = 0.05
FRICTION_MODELS: tuple[str, ...] = ("isaac_average", "effective")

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
    friction_model: str = "isaac_average"  # how the friction sample becomes the contact friction
    added_mass: Range | None = (1.0, 3.0)  # kg added to the trunk
    com_x: Range | None = (-0.2, 0.2)  # m, trunk centre-of-mass offset
    com_y: Range | None = (-0.1, 0.1)
    com_z: Range | None = (-0.05, 0.05)
    friction: Range | None = (0.0, 2.0)  # robot material (isaac_average) or contact friction (effective)
    init_joint_scale: Range | None = (0.5, 1.5)  # x nominal joint position, per joint
    motor_strength: Range | None = (0.9, 1.1)  # x PD torque, per joint
    latency: Range | None = (0.005, 0.045)  # s, proprioceptive delay

    @pydantic.field_validator("friction_model", mode="before")
    @classmethod
    def _model(cls, value: Any) -> str:
        if value not in FRICTION_MODELS:
            raise PydanticCustomError(
                "choice", "unknown friction model '{v}'; choices: {c}", {"v": value, "c": ", ".join(FRICTION_MODELS)}
            )
        return str(value)

    @pydantic.field_validator(
        "added_mass", "com_x", "com_y", "com_z", "friction", "init_joint_scale", "motor_strength", "latency"
    )
    @classmethod
    def _range(cls, value: Range | None) -> Range | None:
        return _check_range(value)

    @pydantic.field_validator("friction")
    @classmethod
    def _friction(cls, value: Range | None, info: pydantic.ValidationInfo) -> Range | None:
        if value is None:
            return value
        if value[0] < 0:
            raise PydanticCustomError(
                "range", "negative friction in [{lo}, {hi}] has no physical meaning", {"lo": value[0], "hi": value[1]}
            )
        if info.data.get("friction_model") == "effective" and value[1] < FRICTION_FLOOR:
            raise PydanticCustomError(
                "range",
                "range [{lo}, {hi}] lies below the friction floor {floor} (zero friction cannot walk)",
                {"lo": value[0], "hi": value[1], "floor": FRICTION_FLOOR},
            )
        return value

    @pydantic.field_validator("added_mass")
    @classmethod
    def _mass(cls, value: Range | None) -> Range | None:
        if value is not None and C.TRUNK_MASS + value[0] <= 0:
            raise PydanticCustomError(
                "range", "a change of {lo} kg leaves the trunk mass at {m:.3f} kg; it must stay above 0",
                {"lo": value[0], "m": C.TRUNK_MASS + value[0]},
            )
        return value

    @pydantic.field_validator("com_x", "com_y", "com_z")
    @classmethod
    def _com(cls, value: Range | None, info: pydantic.ValidationInfo) -> Range | None:
        if value is None:
            return value
        axis = "xyz".index(str(info.field_name)[-1])
        lo, hi = C.TRUNK_ENVELOPE[0][axis] - C.TRUNK_COM[axis], C.TRUNK_ENVELOPE[1][axis] - C.TRUNK_COM[axis]
        if value[0] < lo - 1e-12 or value[1] > hi + 1e-12:
            raise PydanticCustomError(
                "range", "offset range [{a}, {b}] moves the centre of mass outside the trunk (offsets in "
                "[{lo:.4f}, {hi:.4f}] m stay inside)", {"a": value[0], "b": value[1], "lo": lo, "hi": hi},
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
    """One episode's physical parameters (nominal values when randomization is off).

    ``friction`` is the sample as drawn (the robot's material under ``isaac_average``), ``ground_friction``
    the ground's material, ``contact_friction`` the sliding friction the contacts actually use.
    """

    added_mass: float = 0.0
    com_offset: np.ndarray = field(default_factory=lambda: np.zeros(3))
    friction: float = 1.0
    ground_friction: float = 1.0
    contact_friction: float = 1.0
    init_joint_scale: np.ndarray = field(default_factory=lambda: np.ones(12))
    motor_strength: np.ndarray = field(default_factory=lambda: np.ones(12))
    latency_s: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        return {
            "added_mass": float(self.added_mass),
            "com_offset": self.com_offset.copy(),
            "friction": float(self.friction),
            "ground_friction": float(self.ground_friction),
            "contact_friction": float(self.contact_friction),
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
    """Draw one episode's parameters; ``friction`` (the ground's, and the nominal contact friction) and
    ``latency_s`` are the nominal values."""
    p = DomainParams(friction=friction, ground_friction=friction, contact_friction=friction, latency_s=latency_s)
    if not cfg.enabled:
        return p
    if cfg.added_mass is not None:
        p.added_mass = float(_uniform(rng, cfg.added_mass))
    for i, r in enumerate((cfg.com_x, cfg.com_y, cfg.com_z)):
        if r is not None:
            p.com_offset[i] = float(_uniform(rng, r))
    if cfg.friction is not None:
        lo, hi = cfg.friction
        if cfg.friction_model == "effective":
            p.friction = p.contact_friction = float(_uniform(rng, (max(lo, FRICTION_FLOOR), hi)))
        else:  # isaac_average: robot material f, ground `friction`, PhysX average
            p.friction = float(_uniform(rng, (lo, hi)))
            p.contact_friction = 0.5 * (p.friction + friction)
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
    robot_geoms: np.ndarray  # ids of the robot's collision geoms (group 1)
    ground_geoms: np.ndarray  # ids of the ground and terrain geoms (group 0)

    @classmethod
    def save(cls, model: mujoco.MjModel, trunk_id: int) -> NominalModel:
        return cls(
            trunk_id=trunk_id,
            body_mass=float(model.body_mass[trunk_id]),
            body_ipos=model.body_ipos[trunk_id].copy(),
            geom_friction=model.geom_friction.copy(),
            robot_geoms=np.flatnonzero(model.geom_group == 1),
            ground_geoms=np.flatnonzero(model.geom_group == 0),
        )


def apply(model: mujoco.MjModel, data: mujoco.MjData, nominal: NominalModel, params: DomainParams) -> None:
    """Write ``params`` into ``model``: trunk mass and CoM, ``contact_friction`` into every robot geom's
    sliding friction (robot geoms out-prioritise the ground, so MuJoCo uses it as is) and
    ``ground_friction`` into the ground geoms'."""
    import mujoco  # here, not at import: the config classes above are read without MuJoCo

    t = nominal.trunk_id
    model.body_mass[t] = nominal.body_mass + params.added_mass
    model.body_ipos[t] = nominal.body_ipos + params.com_offset
    model.geom_friction[:] = nominal.geom_friction
    model.geom_friction[nominal.robot_geoms, 0] = params.contact_friction
    model.geom_friction[nominal.ground_geoms, 0] = params.ground_friction
    mujoco.mj_setConst(model, data)
