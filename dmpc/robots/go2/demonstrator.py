"""Scripted trotting demonstrator for the Go2 env (a stand-in for the paper's PPO demonstrator).

How it walks
------------
* A phase clock drives a trot: diagonal pairs FR+RL and FL+RR alternate, each leg in stance for the
  fraction ``duty`` of the cycle. The clock runs at ``gait_freq`` Hz, faster when the commanded speed
  would otherwise need strides longer than the legs can reach at the chosen height.
* Stance feet sweep backwards (in the trunk frame) with the commanded planar velocity and yaw rate,
  which drives the trunk at the command through the PD stiffness; small integrators on the velocity
  and yaw-rate errors trim the sweep. Swing feet follow a raised arc (``step_height``) to a
  Raibert-style foothold ``nominal + v_cmd T_stance / 2 + k_v (v - v_cmd)`` that uses the measured
  (privileged) base velocity.
* Analytic leg IK (hip abduction + 2-link planar thigh/calf) turns foot targets into joint angles.
  Foot targets are expressed in the trunk frame, so the PD stiffness also levels the trunk.
* Because a Kp = 40 PD sags by centimetres under the robot's weight, the stance legs add feedforward
  torques ``tau_ff = -J^T f``: the forces ``f`` are the least-squares split, over the stance feet, of
  a desired trunk wrench (weight, height and horizontal-velocity feedback, roll/pitch stiffness and
  damping, yaw-rate damping), clipped to a friction pyramid. They are folded into the position target
  as ``q_target = q_des + (tau_ff + kd qdot_des) / kp``. A slow integrator on the height error
  removes the remaining sag.
* Crouched legs hit their limits first: the forward reach is capped by base height (else the knee /
  thigh touches the ground; with the privileged keys below, a swing foot's also by its hip's measured
  height, which a sagging or pitched trunk lowers), footholds shift back, and the swing height is capped so
  the leg keeps ``min_leg`` m of length (else the calf hits its joint limit).
* The height and the command are ramped (0.25 m/s; 2 m/s^2, 4 rad/s^2) so a fresh episode first
  settles to its height, then accelerates; for at least 0.06 s after reset all four legs are in
  stance (longer with privileged contacts, below), and the command waits (trotting in place) until the
  trunk is level and still, at most 0.3 s -- a randomized initial pose drops the robot onto uneven legs.

Privileged inputs (a teacher may know what the env randomized)
--------------------------------------------------------------
``act(obs, info)`` reads, besides ``obs`` (command) and ``info["base_lin_vel"]``/``["base_height"]``:

* ``info["domain"]`` -> :class:`Plant` (once per episode): the total mass (weight feedforward), the
  whole-body centre of mass (the wrench is split about it, and the nominal footholds move with its
  horizontal shift so the trot's support lines pass under it; a forward shift also raises the base
  height until the knees clear the ground, and one of more than 5 cm back raises it to at least
  0.23 m), the contact friction (horizontal foot forces are clipped to ``min(0.6, 0.7 mu)`` of the
  normal force) and the per-joint motor strength (the feedforward torque is divided by it, so the PD
  delivers what was meant).
* ``info["state"]``: attitude, angular velocity and joint angles now, not the latency-delayed
  observation.
* ``info["foot_contact"]``: the wrench is split only over stance feet that have touched down (from
  reset on: a foot still in the air after the drop carries no share), and a stance foot that has not
  touched down yet (a late touchdown, a leg left short by the randomized initial pose) reaches further
  down at 0.4 m/s, up to 8 cm (the extension fades once it has touched). The four-leg start lasts until
  all four feet touch and the trunk is level and still (at least 0.06 s, at most 0.5 s): a robot whose
  CoM the episode shifted far forward or back lands on one pair of feet, and a trot started then tips
  it over.

Without those keys (a plain gymnasium info, or :func:`unprivileged` of one) it drives the nominal
robot from the observation.

Diversity knobs (``reset(..., base_height=, step_height=, gait_freq=, duty=, stance_width=,
foot_x_offset=, action_noise=)``) let a data collector vary the gait per episode;
:meth:`Demonstrator.sample_params` draws them from the ranges the benchmark validates. Commands outside
vx in [-1, 1] m/s, vy in [-0.5, 0.5] m/s, yaw rate in [-1, 1] rad/s, or parameters outside ``RANGES``,
raise DmpcError.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np

from dmpc.errors import DmpcError
from dmpc.robots.go2 import constants as C

GRAVITY = 9.81
COMMAND_LIMITS = np.array([1.0, 0.5, 1.0])  # |vx| m/s, |vy| m/s, |yaw rate| rad/s
PHASE_OFFSETS = np.array([0.0, 0.5, 0.5, 0.0])  # FR, FL, RR, RL: diagonal pairs in phase
# Forward reach (m, foot centre ahead of the hip) that keeps the thigh's knee end >= 6 cm above flat
# ground, by base height (computed with leg_ik; the knee drops as a crouched foot reaches forward).
KNEE_H = (0.18, 0.20, 0.22, 0.25, 0.27, 0.30)
KNEE_XMAX = (0.02, 0.035, 0.052, 0.095, 0.152, 0.30)
# Centre of mass of the four legs together at the nominal pose, trunk frame (m; from go2.xml: 8.096 kg).
LEGS_COM = (-0.0241, 0.0, -0.0276)
NOMINAL_COM = (
    (C.TRUNK_MASS * np.asarray(C.TRUNK_COM) + (C.TOTAL_MASS - C.TRUNK_MASS) * np.asarray(LEGS_COM)) / C.TOTAL_MASS
)


@dataclass(frozen=True)
class Gains:
    """Controller constants (tuned on flat ground with benchmarks/bench_demonstrator.py)."""

    height_kp: float = 320.0  # N/m, trunk height error -> vertical force
    height_kd: float = 120.0  # N s/m, vertical velocity damping
    height_ki: float = 0.5  # 1/s, integrator on the height error (m of extra leg extension)
    height_int_max: float = 0.04  # m
    vel_kp: float = 12.0  # 1/s, horizontal velocity error -> horizontal force (times mass)
    vel_ki: float = 0.3  # 1/s, velocity-error integrator trimming the stance sweep
    vel_int_max: float = 0.2  # m/s
    yaw_ki: float = 0.6  # 1/s, yaw-rate-error integrator trimming the stance sweep
    yaw_int_max: float = 0.5  # rad/s
    att_kp: float = 60.0  # N m/rad, roll/pitch stiffness
    att_kd: float = 3.0  # N m s/rad, roll/pitch damping
    yaw_kd: float = 15.0  # N m s/rad, yaw-rate tracking moment
    wrench_reg: float = 1e-4  # Tikhonov term of the force split
    moment_weight: float = 10.0  # weight of moment rows against force rows in the split
    friction_ratio: float = 0.6  # |f_xy| <= ratio * f_z
    stance_kd_ff: float = 0.5  # fraction of kd * qdot_des fed forward on stance legs (1 on swing legs)
    reach_margin: float = -0.015  # m subtracted from KNEE_XMAX (negative: allow a little more)
    min_leg: float = 0.14  # m, shortest hip-to-foot height during swing
    stride_fill: float = 0.8  # fraction of the reachable half-stride a stride may use
    lateral_stride_weight: float = 1.0  # vy counts this much towards the stride length
    max_freq: float = 4.5  # Hz
    touchdown_max: tuple[float, float] = (0.15, 0.08)  # m, foothold deviation bound (x, y)
    height_ramp: float = 0.25  # m/s
    command_ramp: tuple[float, float, float] = (2.0, 2.0, 4.0)  # m/s^2, m/s^2, rad/s^2
    # privileged adaptation to the episode's physical parameters (see Plant)
    com_footholds: float = 1.0  # fraction of the whole-body CoM shift the nominal footholds follow
    com_wrench: bool = True  # moments of the force split about the true CoM (else the trunk origin)
    reach_allow: float = 0.06  # m of forward reach kept free beyond a forward CoM shift (raises the height)
    rear_shift: float = 0.05  # m, a whole-body CoM this far behind the nominal one ...
    rear_min_height: float = 0.23  # m ... raises a lower base height to this (a crouched, rear-heavy trot dives)
    hip_reach: bool = True  # (privileged) a swing foot's forward reach also capped by its hip's measured height
    friction_safety: float = 0.7  # |f_xy| <= min(friction_ratio, friction_safety * mu) * f_z
    strength_comp: bool = True  # divide the feedforward torque by the episode's motor strength
    search_rate: float = 0.4  # m/s, a stance foot without ground contact extends downwards at this rate
    search_max: float = 0.08  # m
    search_decay: float = 0.2  # m/s, the extension fades once the foot has touched
    start_stance_s: float = 0.06  # s on all four legs after reset before the trot clock starts (the drop)
    start_settle_s: float = 0.5  # s, longest the four-leg start waits (privileged contacts) for all feet down and a
    # level, still trunk: a front- or rear-heavy robot lands on two feet and tips if the trot starts then
    start_hold_s: float = 0.3  # s, longest the command waits at zero after reset (trotting in place) for a level,
    # still trunk: a randomized initial pose drops the robot onto uneven legs

    undelayed: bool = True  # read attitude, angular velocity and joints from info["state"] (not the delayed obs)


@dataclass(frozen=True)
class Plant:
    """What the demonstrator knows of the robot it drives this episode (privileged: read from the env's
    ``info["domain"]``, nominal without it): total mass (kg), whole-body centre of mass at the nominal
    pose (trunk frame, m), contact friction, per-joint motor strength."""

    mass: float = C.TOTAL_MASS
    com: tuple[float, float, float] = (0.0, 0.0, 0.0)
    friction: float = 1.0
    strength: tuple[float, ...] = (1.0,) * 12

    @classmethod
    def from_domain(cls, domain: dict[str, Any] | None) -> Plant:
        """The plant of an env whose ``info["domain"]`` is ``domain`` (None: the nominal robot)."""
        dom = domain or {}
        added = float(dom.get("added_mass", 0.0))
        off = np.asarray(dom.get("com_offset", np.zeros(3)), dtype=np.float64).reshape(3)
        trunk = C.TRUNK_MASS + added
        legs = C.TOTAL_MASS - C.TRUNK_MASS
        com = (trunk * (np.asarray(C.TRUNK_COM) + off) + legs * np.asarray(LEGS_COM)) / (trunk + legs)
        mu = float(dom.get("contact_friction", dom.get("friction", 1.0)))
        strength = np.asarray(dom.get("motor_strength", np.ones(12)), dtype=np.float64).reshape(12)
        return cls(mass=trunk + legs, com=tuple(float(c) for c in com), friction=mu,
                   strength=tuple(float(x) for x in strength))


@dataclass
class DemoParams:
    """Per-episode gait parameters (defaults shown; accepted values in ``RANGES``)."""

    base_height: float = 0.27  # m, trunk height above the ground
    step_height: float = 0.08  # m, swing apex above the stance foot height
    gait_freq: float = 2.5  # Hz, full trot cycles per second
    duty: float = 0.5  # stance fraction of a cycle
    stance_width: float = 0.0  # m, extra lateral foot offset (outwards)
    foot_x_offset: float = -0.02  # m, all footholds shifted forward (negative: backward)
    action_noise: float = 0.0  # std of Gaussian noise added to the action (action units)
    kv: float = 0.08  # s, Raibert velocity-feedback gain
    mass: float = C.TOTAL_MASS  # kg assumed for the weight feedforward (add randomized mass here)


# Accepted parameter ranges. benchmarks/bench_demonstrator.py validates the sub-ranges drawn by
# Demonstrator.sample_params; each bound here was spot-checked with 16-30 random-command 10 s episodes.
RANGES: dict[str, tuple[float, float]] = {
    "base_height": (0.18, 0.30),
    "step_height": (0.03, 0.12),
    "gait_freq": (2.2, 3.5),
    "duty": (0.45, 0.65),
    "stance_width": (0.0, 0.05),
    "foot_x_offset": (-0.05, 0.02),
    "action_noise": (0.0, 0.15),
    "kv": (0.03, 0.3),
    "mass": (10.0, 25.0),
}

def make_params(**params: Any) -> DemoParams:
    """DemoParams from keyword overrides; DmpcError on unknown names or values outside RANGES."""
    valid = {f.name for f in fields(DemoParams)}
    for key, val in params.items():
        if key not in valid:
            raise DmpcError(f"demonstrator.{key}: unknown parameter; valid: {', '.join(sorted(valid))}")
        lo, hi = RANGES[key]
        ok = isinstance(val, (int, float, np.floating, np.integer)) and not isinstance(val, bool)
        if not (ok and lo <= float(val) <= hi):
            raise DmpcError(f"demonstrator.{key}: {val!r} is outside the accepted range [{lo}, {hi}]")
    return DemoParams(**{**asdict(DemoParams()), **{k: float(v) for k, v in params.items()}})


PRIVILEGED_KEYS: tuple[str, ...] = ("domain", "state", "foot_contact")


def unprivileged(info: dict[str, Any]) -> dict[str, Any]:
    """``info`` without the keys that tell the demonstrator what the env randomized (:data:`PRIVILEGED_KEYS`).

    Fed this, the demonstrator drives the nominal robot from the latency-delayed observation, as a
    controller that knows nothing of the episode's mass, CoM, friction or motor strength would.
    """
    return {k: v for k, v in info.items() if k not in PRIVILEGED_KEYS}


def check_command(command: np.ndarray) -> np.ndarray:
    """The command as a float array; DmpcError when it lies outside the demonstrator's range."""
    cmd = np.asarray(command, dtype=np.float64).reshape(-1)
    if cmd.shape != (3,) or not np.all(np.isfinite(cmd)):
        raise DmpcError(f"command: expected 3 finite numbers (vx, vy, yaw), got {command!r}")
    bad = np.abs(cmd) > COMMAND_LIMITS + 1e-6
    if bad.any():
        name = ("vx", "vy", "yaw")[int(np.argmax(bad))]
        lim = COMMAND_LIMITS[int(np.argmax(bad))]
        raise DmpcError(f"command.{name}: {cmd[int(np.argmax(bad))]:g} is outside the demonstrator's range +-{lim:g}")
    return cmd


# ------------------------------------------------------------------------------------------------
# leg kinematics (all four legs at once; positions are foot centres relative to the hip joint, trunk frame)


def _leg_plane(q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The terms leg_fk and leg_jacobian share, each (4,) for q (12,): (a, x, zp, s2, c2).

    a is the hip angle; x (forward) and zp (down) place the foot in the leg's plane before the hip
    rotation, x = -l1 sin(b) - s2 and zp = -l1 cos(b) - c2 for thigh b and calf c, where
    s2 = l2 sin(b + c) and c2 = l2 cos(b + c) are the calf's parts.
    """
    q = q.reshape(4, 3)
    a, b, c = q[:, 0], q[:, 1], q[:, 2]
    l1, l2 = C.THIGH_LENGTH, C.CALF_LENGTH
    s2, c2 = l2 * np.sin(b + c), l2 * np.cos(b + c)
    return a, -l1 * np.sin(b) - s2, -l1 * np.cos(b) - c2, s2, c2


def leg_fk(q: np.ndarray) -> np.ndarray:
    """(4, 3) foot positions relative to each hip joint origin, in the trunk frame, for q (12,)."""
    a, x, zp, _, _ = _leg_plane(q)
    d = C.THIGH_OFFSET_Y
    y = d * np.cos(a) - zp * np.sin(a)
    z = d * np.sin(a) + zp * np.cos(a)
    return np.stack([x, y, z], axis=1)


def leg_jacobian(q: np.ndarray) -> np.ndarray:
    """(4, 3, 3) d foot / d (hip, thigh, calf) per leg, trunk frame."""
    a, x, zp, s2, c2 = _leg_plane(q)
    d = C.THIGH_OFFSET_Y
    # in the leg plane: d x / d (b, c) = (zp, -c2), d zp / d (b, c) = (-x, s2)
    sa, ca = np.sin(a), np.cos(a)
    jac = np.zeros((4, 3, 3))
    jac[:, 0, 1], jac[:, 0, 2] = zp, -c2
    jac[:, 1, 0], jac[:, 1, 1], jac[:, 1, 2] = -d * sa - zp * ca, sa * x, -sa * s2
    jac[:, 2, 0], jac[:, 2, 1], jac[:, 2, 2] = d * ca - zp * sa, -ca * x, ca * s2
    return jac


def leg_ik(p: np.ndarray) -> np.ndarray:
    """Joint angles (12,) that put each foot at ``p`` (4, 3) relative to its hip, trunk frame.

    Unreachable targets are projected onto the workspace; the knee always bends backwards.
    """
    l1, l2, d = C.THIGH_LENGTH, C.CALF_LENGTH, C.THIGH_OFFSET_Y
    px, py, pz = p[:, 0], p[:, 1], p[:, 2]
    zp = -np.sqrt(np.maximum(py * py + pz * pz - d * d, 1e-6))
    a = np.arctan2(pz, py) - np.arctan2(zp, d)
    a = (a + np.pi) % (2 * np.pi) - np.pi
    r = np.clip(np.hypot(px, zp), 0.06, l1 + l2 - 1e-3)
    cos_c = np.clip((r * r - l1 * l1 - l2 * l2) / (2 * l1 * l2), -1.0, 1.0)
    c = -np.arccos(cos_c)
    alpha = np.arctan2(-px, -zp)
    b = alpha - np.arctan2(l2 * np.sin(c), l1 + l2 * np.cos(c))
    q = np.stack([a, b, c], axis=1).reshape(12)
    return np.clip(q, C.JOINT_LOWER, C.JOINT_UPPER)


def level_rotation(gravity_body: np.ndarray) -> np.ndarray:
    """Rotation R (trunk -> level yaw-aligned frame) taking the measured gravity direction to -z."""
    g = np.asarray(gravity_body, dtype=np.float64)
    g = g / max(float(np.linalg.norm(g)), 1e-9)
    down = np.array([0.0, 0.0, -1.0])
    axis = np.cross(g, down)
    s, c = float(np.linalg.norm(axis)), float(np.dot(g, down))
    if s < 1e-9:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    k = axis / s
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * kx + (1 - c) * (kx @ kx)


# ------------------------------------------------------------------------------------------------


class Demonstrator:
    """Scripted trot that outputs Go2Env actions.

    ``Demonstrator(config)`` takes the env's :class:`~dmpc.robots.go2.env.Go2Config` (or a dict, or
    None for defaults) for kp, kd, action scale/clip and control dt. ``reset(env_or_seed, **params)``
    starts a new episode (params: the fields of :class:`DemoParams`); ``act(obs, info)`` returns the
    (12,) action. It reads the command from ``obs`` and the privileged ``info`` keys ``base_lin_vel``,
    ``base_height`` and, when present, ``state``, ``foot_contact`` and ``domain`` (see the module
    docstring); ``plant`` is what it read from ``domain`` this episode.
    """

    def __init__(self, config: Any = None, gains: Gains | None = None) -> None:
        from dmpc.robots.go2.env import Go2Config  # local import: keeps the kinematics importable alone

        if isinstance(config, Go2Config):
            config = config.model_dump()
        self.config = Go2Config.coerce(config)
        self.gains = gains or Gains()
        self.params = DemoParams()
        self.rng = np.random.default_rng()
        self._hip_xy = C.HIP_OFFSETS[:, :2] + np.stack([np.zeros(4), C.THIGH_OFFSET_Y], axis=1)
        self.reset(None)

    # -- episode ----------------------------------------------------------------------------------
    def reset(self, env_or_seed: Any = None, **params: Any) -> DemoParams:
        """Start an episode. ``env_or_seed``: an int seed, a numpy Generator, an env (its ``np_random``
        seeds the action noise), or None. Unknown or out-of-range parameters raise DmpcError."""
        if isinstance(env_or_seed, np.random.Generator):
            self.rng = env_or_seed
        elif env_or_seed is None or isinstance(env_or_seed, (int, np.integer)):
            self.rng = np.random.default_rng(env_or_seed)
        else:
            src = getattr(getattr(env_or_seed, "unwrapped", env_or_seed), "np_random", None)
            self.rng = np.random.default_rng(int(src.integers(2**62)) if src is not None else None)
        self.params = make_params(**params)
        self._phase = 0.0
        self._t = 0.0
        self._holding = True
        self._starting = True
        self._initialized = False
        self._in_stance = np.ones(4, dtype=bool)
        self._foot = np.zeros((4, 2))  # stance foot targets (trunk frame, relative to the trunk origin)
        self._lift = np.zeros((4, 2))  # swing start positions
        self._h_ref = self.params.base_height
        self._cmd_ref = np.zeros(3)
        self._h_int = 0.0
        self._v_int = np.zeros(2)
        self._yaw_int = 0.0
        self._prev_q_des: np.ndarray | None = None
        self.plant: Plant | None = None  # read from the first info of the episode
        self._h_goal = self.params.base_height
        self._search = np.zeros(4)  # m, ground-search extension per leg
        self._touched = np.zeros(4, dtype=bool)  # stance feet that touched the ground since their stance began
        return self.params

    @property
    def starting(self) -> bool:
        """Whether the episode's four-leg start is still on (the trot clock has not begun)."""
        return self._starting

    @staticmethod
    def sample_params(rng: np.random.Generator) -> dict[str, float]:
        """A random parameter set for diverse data collection (the ranges the benchmark validates)."""
        return {
            "base_height": float(rng.uniform(0.18, 0.30)),
            "step_height": float(rng.uniform(0.05, 0.10)),
            "gait_freq": float(rng.uniform(2.2, 3.0)),
            "duty": float(rng.uniform(0.5, 0.6)),
            "stance_width": float(rng.uniform(0.0, 0.03)),
            "foot_x_offset": float(rng.uniform(-0.03, -0.01)),
            "action_noise": float(rng.uniform(0.0, 0.1)),
        }

    # -- control ------------------------------------------------------------------------------------
    def act(self, obs: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        """The (12,) env action for this control step."""
        cfg, p, g = self.config, self.params, self.gains
        dt = cfg.control_dt
        obs = np.asarray(obs, dtype=np.float64)
        contacts = "foot_contact" in info  # privileged foot contacts (the start, the ground search, the reach cap)
        omega_b, gravity, cmd, q = obs[0:3], obs[3:6], check_command(obs[6:9]), obs[9:21]
        if g.undelayed and "state" in info:  # privileged: the state now, not the latency-delayed observation
            state = np.asarray(info["state"], dtype=np.float64)
            omega_b, gravity, q = state[3:6], state[6:9], state[12:24]
        if self.plant is None:
            self.plant = Plant.from_domain(info.get("domain"))
            shift = self.plant.com[0] - NOMINAL_COM[0]  # m, the whole-body CoM ahead of the nominal one
            fwd = max(0.0, g.com_footholds * shift)
            if fwd > 0:  # footholds ahead of the hips need a taller stance (else the knees touch the ground)
                need = float(np.interp(fwd + g.reach_allow, KNEE_XMAX, KNEE_H))
                self._h_goal = max(p.base_height, min(need, RANGES["base_height"][1]))
            if -shift > g.rear_shift:  # crouched with the footholds shifted back, the front legs fold and the head hits
                self._h_goal = max(self._h_goal, g.rear_min_height)
        plant = self.plant
        com = g.com_footholds * (np.asarray(plant.com) - NOMINAL_COM)  # foothold shift: the CoM's, trunk frame
        rot = level_rotation(gravity)  # trunk -> level frame
        v_lvl = rot @ np.asarray(info["base_lin_vel"], dtype=np.float64)
        w_lvl = rot @ omega_b
        height = float(info["base_height"])

        # reference ramps: first settle to the height, then accelerate
        if not self._initialized:
            self._h_ref = float(np.clip(height, *RANGES["base_height"]))
        self._h_ref += float(np.clip(self._h_goal - self._h_ref, -g.height_ramp * dt, g.height_ramp * dt))
        rate = np.asarray(g.command_ramp) * dt * (1.0 if abs(self._h_goal - self._h_ref) < 0.01 else 0.25)
        level = float(gravity[2]) < -0.99 and float(np.linalg.norm(w_lvl[:2])) < 0.5  # tilt < 8 deg, still
        if self._starting:  # four legs down until the drop has settled (all feet touching, trunk level)
            settled = not contacts or (bool(np.all(info["foot_contact"])) and level)
            self._starting = self._t < g.start_stance_s or (self._t < g.start_settle_s and not settled)
        if self._holding:  # released for good once the trunk is level and still (or at start_hold_s)
            steady = level and not self._starting
            self._holding = self._t < g.start_hold_s and not steady
            if self._holding:
                rate = rate * 0.0
        self._cmd_ref += np.clip(cmd - self._cmd_ref, -rate, rate)
        cmd = self._cmd_ref.copy()
        h_ref = self._h_ref

        # reach limits of a crouched leg -> foothold shift and stride-limited gait frequency
        x_max = float(np.interp(h_ref, KNEE_H, KNEE_XMAX)) - g.reach_margin
        x_shift = min(0.0, 0.5 * (x_max - 0.10))
        half_stride = max(x_max - x_shift - max(com[0], 0.0), 0.03)
        foot_speed = abs(cmd[0]) + g.lateral_stride_weight * abs(cmd[1]) + 0.25 * abs(cmd[2])
        freq = max(p.gait_freq, foot_speed * p.duty / (2.0 * g.stride_fill * half_stride))
        freq = float(min(freq, max(g.max_freq, p.gait_freq)))
        t_stance = p.duty / freq
        nominal = self._hip_xy.copy()
        nominal[:, 0] += p.foot_x_offset + x_shift
        nominal[:, 1] += np.sign(C.THIGH_OFFSET_Y) * p.stance_width
        nominal += com[None, :2]  # the support polygon's centre under the true CoM

        # velocity / yaw-rate integrators trim the commanded stance sweep
        self._v_int = np.clip(self._v_int + g.vel_ki * (cmd[:2] - v_lvl[:2]) * dt, -g.vel_int_max, g.vel_int_max)
        self._yaw_int = float(
            np.clip(self._yaw_int + g.yaw_ki * (cmd[2] - w_lvl[2]) * dt, -g.yaw_int_max, g.yaw_int_max)
        )
        v_sweep, yaw_sweep = cmd[:2] + self._v_int, cmd[2] + self._yaw_int

        def twist(xy: np.ndarray) -> np.ndarray:
            """Velocity of trunk-fixed points xy (n, 2) under the sweep twist."""
            return v_sweep[None, :] + yaw_sweep * np.stack([-xy[:, 1], xy[:, 0]], axis=1)

        if not self._initialized:
            self._foot = nominal.copy()
            self._initialized = True

        starting = self._starting
        self._t += dt
        if not starting:
            self._phase = (self._phase + freq * dt) % 1.0
        phase = (self._phase + PHASE_OFFSETS) % 1.0
        stance = (phase < p.duty) | starting
        swing_s = np.clip((phase - p.duty) / (1.0 - p.duty), 0.0, 1.0)

        touchdown = nominal + twist(nominal) * (0.5 * t_stance) + p.kv * (v_lvl[None, :2] - cmd[None, :2])
        td_max = np.asarray(g.touchdown_max)
        touchdown = nominal + np.clip(touchdown - nominal, -td_max, td_max)

        foot_z = -(h_ref - C.FOOT_RADIUS)
        step_h = max(min(p.step_height, -foot_z - g.min_leg), 0.02)
        xy = np.zeros((4, 2))
        z = np.full(4, foot_z)
        for i in range(4):
            if stance[i]:
                if not self._in_stance[i]:
                    self._foot[i] = touchdown[i]
                else:
                    self._foot[i] -= twist(self._foot[i : i + 1])[0] * dt
                xy[i] = self._foot[i]
            else:
                if self._in_stance[i]:
                    self._lift[i] = self._foot[i]
                s = swing_s[i]
                xy[i] = self._lift[i] + (touchdown[i] - self._lift[i]) * (s * s * (3.0 - 2.0 * s))
                z[i] += step_h * math.sin(math.pi * s)
            self._in_stance[i] = stance[i]

        # ground search (privileged contacts): a stance foot that has not touched down yet -- a late touchdown,
        # a leg left short by the initial pose -- reaches further down; the extension fades once it has touched
        contact = np.asarray(info["foot_contact"], dtype=bool) if contacts else stance
        self._touched = stance & (contact | self._touched)
        self._search = np.where(stance & ~self._touched, np.minimum(self._search + g.search_rate * dt, g.search_max),
                                np.maximum(self._search - g.search_decay * dt, 0.0))
        self._search[~stance] = 0.0
        z -= self._search

        self._h_int = float(np.clip(self._h_int + g.height_ki * (h_ref - height) * dt, -g.height_int_max,
                                    g.height_int_max))
        z -= self._h_int
        reach = np.full(4, x_max)
        if g.hip_reach and contacts:  # a swing foot lands no farther forward than its hip's height allows
            hip_h = height + C.HIP_OFFSETS @ rot[2]  # a low hip (pitched trunk, sag) folds its knee lower
            reach = np.where(stance, reach, np.minimum(reach, np.interp(hip_h, KNEE_H, KNEE_XMAX) - g.reach_margin))
        xy[:, 0] = np.clip(xy[:, 0], C.HIP_OFFSETS[:, 0] - 0.2, C.HIP_OFFSETS[:, 0] + reach)
        xy[:, 1] = np.clip(xy[:, 1], nominal[:, 1] - 0.1, nominal[:, 1] + 0.1)
        q_des = leg_ik(np.concatenate([xy, z[:, None]], axis=1) - C.HIP_OFFSETS)

        mass = p.mass + plant.mass - C.TOTAL_MASS  # privileged randomized mass
        mu = min(g.friction_ratio, g.friction_safety * plant.friction)
        com_ref = np.asarray(plant.com) if g.com_wrench else np.zeros(3)
        forces = self._stance_forces(self._touched, q, rot, gravity, v_lvl, w_lvl, height, h_ref, cmd, mass, mu,
                                     com_ref)  # split over the feet that have touched down
        tau_ff = -np.einsum("lij,li->lj", leg_jacobian(q_des), forces @ rot).reshape(12)
        if g.strength_comp:
            tau_ff = tau_ff / np.asarray(plant.strength)
        qd_des = np.zeros(12) if self._prev_q_des is None else (q_des - self._prev_q_des) / dt
        self._prev_q_des = q_des
        kd_ff = np.where(np.repeat(stance, 3), g.stance_kd_ff, 1.0) * cfg.kd * qd_des
        target = q_des + (tau_ff + kd_ff) / max(cfg.kp, 1e-6)

        action = (target - C.NOMINAL_Q) / cfg.action_scale
        if p.action_noise > 0:
            action = action + self.rng.normal(0.0, p.action_noise, size=12)
        return np.clip(action, -cfg.action_clip, cfg.action_clip).astype(np.float32)

    def _stance_forces(
        self, stance: np.ndarray, q: np.ndarray, rot: np.ndarray, gravity: np.ndarray, v_lvl: np.ndarray,
        w_lvl: np.ndarray, height: float, h_ref: float, cmd: np.ndarray, mass: float, mu: float,
        com: np.ndarray,
    ) -> np.ndarray:
        """(4, 3) ground forces on the stance feet (level frame) realising the desired trunk wrench."""
        g = self.gains
        forces = np.zeros((4, 3))
        idx = np.flatnonzero(stance)
        if idx.size == 0:
            return forces
        g_unit = gravity / max(float(np.linalg.norm(gravity)), 1e-9)
        tilt = np.cross(g_unit, np.array([0.0, 0.0, -1.0]))  # rotation vector trunk -> level (small angles)
        wrench = np.zeros(6)
        wrench[:2] = mass * g.vel_kp * (cmd[:2] - v_lvl[:2])
        wrench[2] = mass * GRAVITY + g.height_kp * (h_ref - height) - g.height_kd * v_lvl[2]
        wrench[3:5] = -g.att_kp * tilt[:2] - g.att_kd * w_lvl[:2]
        wrench[5] = g.yaw_kd * (cmd[2] - w_lvl[2])
        feet = (leg_fk(q) + C.HIP_OFFSETS - com) @ rot.T  # measured foot positions about the CoM, level frame
        amat = np.zeros((6, 3 * idx.size))
        for k, leg in enumerate(idx):
            r = feet[leg]
            amat[0:3, 3 * k : 3 * k + 3] = np.eye(3)
            amat[3:6, 3 * k : 3 * k + 3] = np.array([[0, -r[2], r[1]], [r[2], 0, -r[0]], [-r[1], r[0], 0]])
        wts = np.array([1.0, 1.0, 1.0, g.moment_weight, g.moment_weight, g.moment_weight]) ** 2
        lhs = amat.T @ (wts[:, None] * amat) + g.wrench_reg * np.eye(3 * idx.size)
        sol = np.linalg.solve(lhs, amat.T @ (wts * wrench)).reshape(-1, 3)
        sol[:, 2] = np.maximum(sol[:, 2], 0.0)
        lim = mu * sol[:, 2:3]
        sol[:, :2] = np.clip(sol[:, :2], -lim, lim)
        forces[idx] = sol
        return forces


class BatchedDemonstrator:
    """One :class:`Demonstrator` per env of a :class:`~dmpc.robots.go2.env.Go2VecEnv`.

    ``act(obs (N, 45), infos)`` takes the vec env's stacked infos and returns (N, 12). After a step in
    which env ``i`` finished (``infos["_final"][i]``), call ``reset_index(i, ...)`` before the next act.
    """

    def __init__(self, num_envs: int, config: Any = None, gains: Gains | None = None) -> None:
        self.demos = [Demonstrator(config, gains) for _ in range(int(num_envs))]

    def reset(self, seeds: list[int | None] | None = None, params: list[dict[str, Any]] | None = None) -> None:
        n = len(self.demos)
        seeds = seeds if seeds is not None else [None] * n
        params = params if params is not None else [{}] * n
        for demo, seed, prm in zip(self.demos, seeds, params, strict=True):
            demo.reset(seed, **prm)

    def reset_index(self, i: int, seed: int | None = None, **params: Any) -> None:
        self.demos[i].reset(seed, **params)

    def act(self, obs: np.ndarray, infos: dict[str, Any]) -> np.ndarray:
        out = np.zeros((len(self.demos), C.ACTION_DIM), dtype=np.float32)
        for i, demo in enumerate(self.demos):
            row: dict[str, Any] = {
                "base_lin_vel": infos["base_lin_vel"][i], "base_height": float(infos["base_height"][i])
            }
            for key in ("state", "foot_contact", "foot_pos"):
                if key in infos:
                    row[key] = infos[key][i]
            if "domain" in infos:
                row["domain"] = {k: v[i] for k, v in infos["domain"].items()}
            out[i] = demo.act(obs[i], row)
        return out


def run_episode(
    env: Any, demo: Demonstrator, command: Any, *, seconds: float | None = None, seed: int | None = None,
    **params: Any,
) -> dict[str, Any]:
    """Roll one episode with a fixed command; returns fall flag, steps, mean velocities and distance."""
    cmd = check_command(command)
    obs, info = env.reset(seed=seed, options={"command": cmd})
    demo.reset(seed, **params)
    base = env.unwrapped if hasattr(env, "unwrapped") else env
    steps = int(round((seconds if seconds is not None else base.config.episode_length_s) / base.config.control_dt))
    start = info["base_pos"].copy()
    vel, yaw_rate, heights = [], [], []
    fell = False
    n = 0
    for n in range(1, steps + 1):  # noqa: B007
        obs, _, terminated, truncated, info = env.step(demo.act(obs, info))
        vel.append(info["base_lin_vel"][:2])
        yaw_rate.append(info["base_ang_vel"][2])
        heights.append(info["base_height"])
        if terminated:
            fell = True
            break
        if truncated:
            break
    skip = min(len(vel) // 4, int(1.0 / base.config.control_dt))  # ignore the first second
    v = np.asarray(vel[skip:]) if vel[skip:] else np.zeros((1, 2))
    return {
        "fell": fell,
        "steps": n,
        "mean_vel": v.mean(axis=0),
        "mean_yaw_rate": float(np.mean(yaw_rate[skip:])) if yaw_rate[skip:] else 0.0,
        "mean_height": float(np.mean(heights[skip:])) if heights[skip:] else 0.0,
        "displacement": info["base_pos"] - start,
    }
