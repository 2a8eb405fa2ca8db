"""Go2 locomotion env: MuJoCo physics, PD in Python, 50 Hz control, commands, pushes, randomization.

Observation (45, float32, physical units, no scaling), in this order:
    base angular velocity (3, body frame, rad/s), projected gravity (3, body frame, unit vector),
    command (3: vx, vy m/s, yaw rate rad/s), q (12, ABSOLUTE joint positions, rad), qdot (12, rad/s),
    previous action (12).
The proprioceptive blocks (angular velocity, gravity, q, qdot) are delayed by the episode's latency
(a ring buffer of physics substeps); command and previous action are not.

Action (12, float32): joint-position offsets from the nominal pose in units of ``action_scale`` rad
(0.25 by default), clipped to ``[-action_clip, action_clip]`` (6, i.e. at most 1.5 rad).
The PD torque ``clip(strength * (kp (target - q) - kd qdot), +-limits)`` is recomputed at every physics
substep, so the reported torque is exactly the applied one.

``info`` (privileged, undelayed, float64): ``state`` (48, the dmpc state vector of
:func:`dmpc.robots.go2.constants.layout`), ``observed_state`` (48, the same vector as the delayed
observation gives it: linear and angular velocity, gravity, q and qdot from ``latency_s`` ago, command
and previous action now; what a planner conditions on, equal to ``state`` without latency), ``action``
(12, the clipped action applied in the step that produced this info, zeros after reset; equal to
``state``'s ``prev_action``), ``base_height`` (m above
the ground under the trunk), ``base_pos`` (3, world), ``base_quat`` (4, w x y z), ``base_lin_vel``
(3, body frame), ``base_ang_vel`` (3, body frame), ``joint_torque`` (12, N m, mean over the step's
substeps), ``foot_pos`` (4x3, world), ``foot_contact`` (4 bool), ``mech_power`` (W, mean over the
substeps of sum_j |tau_j qdot_j|), ``command`` (3), ``time`` (s), ``domain`` (the episode's
randomized parameters, :meth:`~dmpc.robots.go2.randomization.DomainParams.as_dict`: ``added_mass``,
``com_offset`` (3), ``friction`` (the sample), ``ground_friction``, ``contact_friction`` (what the
contacts use), ``init_joint_scale`` (12), ``motor_strength`` (12), ``latency_s``; a privileged
demonstrator may read them), ``base_mass`` (kg, the trunk's mass this episode) and the fall flags:

* ``fall_strict``: the strict criterion at this step -- trunk lower than ``min_base_height``, tilt beyond
  ``max_tilt``, or ground contact of the trunk, head, a hip or a thigh (``terminate_on_contact``);
* ``base_contact`` / ``base_contact_force``: the net ground force on the trunk body (trunk box and
  head) exceeds 1 N / its norm in N;
* ``fall_base_contact``: the legged_gym family's criterion -- ``base_contact``, or |roll| or |pitch|
  beyond 3 rad.

Non-finite physics counts as a fall under both. ``fall_criterion`` (``strict`` by default) picks the one
that terminates the episode; under ``base_contact`` an episode goes on after a strict fall, so a run
can count falls both ways (a strict fall: ``fall_strict`` at any step). With ``impact`` configured,
``impact_released``, ``impact_struck`` (bools), ``impact_bob_speed`` (m/s, now) and
``impact_strike_speed`` (m/s at the first touch, NaN before) describe the pendulum.
``foot_contact`` and the contact-based fall tests use the contacts MuJoCo found at the start of the
step's last substep (one substep old); positions and velocities are current.

A dataset row for step t is ``concat(info_t["state"], a_t)`` where ``a_t`` is the action then sent to
``step`` (which equals ``info_{t+1}["action"]``).

One step is computed by :func:`step_envs` for any number of envs at once (the PD law, observations and
info as (E, ...) arrays; MuJoCo steps each env's data in turn): ``Go2Env.step`` is a batch of one,
``Go2Env.step_many`` (what ``dmpc.apps.rollout`` calls) and ``Go2VecEnv.step`` batch their envs, with
the same bits as stepping each env alone.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, ClassVar

import gymnasium
import mujoco
import numpy as np

from dmpc.errors import DmpcError
from dmpc.robots.go2 import constants as C
from dmpc.robots.go2 import randomization as R
from dmpc.robots.go2.config import (  # noqa: F401 - re-exported: the env's config lives there (no MuJoCo)
    GRAVITY,
    PAPER_SCHEDULE,
    CommandConfig,
    Go2Config,
    ImpactConfig,
    PushConfig,
    Segment,
    Vec3,
    pendulum_fall_time,
)

# ------------------------------------------------------------------------------------------------
# model


def _rough_heights(nrow: int, ncol: int, seed: int) -> np.ndarray:
    """Smooth random bumps in [0, 1] (nrow x ncol), tapered to 0 at the edges of the patch."""
    rng = np.random.default_rng(seed)
    coarse = rng.uniform(0.0, 1.0, size=(nrow // 4 + 2, ncol // 4 + 2))
    yi = np.linspace(0, coarse.shape[0] - 1.001, nrow)
    xi = np.linspace(0, coarse.shape[1] - 1.001, ncol)
    y0, x0 = np.floor(yi).astype(int), np.floor(xi).astype(int)
    fy, fx = (yi - y0)[:, None], (xi - x0)[None, :]
    c = coarse
    h = (
        c[y0][:, x0] * (1 - fy) * (1 - fx)
        + c[y0 + 1][:, x0] * fy * (1 - fx)
        + c[y0][:, x0 + 1] * (1 - fy) * fx
        + c[y0 + 1][:, x0 + 1] * fy * fx
    )
    h += 0.25 * rng.uniform(-1.0, 1.0, size=h.shape)  # fine roughness
    h = np.clip(h, 0.0, None)
    taper_r = np.minimum(np.arange(nrow), np.arange(nrow)[::-1]) / 8.0
    taper_c = np.minimum(np.arange(ncol), np.arange(ncol)[::-1]) / 8.0
    h *= np.clip(taper_r, 0, 1)[:, None] * np.clip(taper_c, 0, 1)[None, :]
    return h / max(float(h.max()), 1e-9)


def build_model(config: Go2Config | None = None) -> mujoco.MjModel:
    """Compile go2.xml with the config's timestep and terrain.

    * ``slope``: a ramp rising ``slope_deg`` over 3 m (along the ramp) from x = 1 m, a 3 m plateau, and
      the same ramp back down.
    * ``rough``: an 8 m x 6 m height field (x 1..9 m) of smooth bumps up to ``rough_height``.
    Both are 4-6 m wide and centred on y = 0; the robot starts at the origin on flat ground.
    """
    cfg = config or Go2Config()
    spec = mujoco.MjSpec.from_file(str(C.XML_PATH))
    spec.option.timestep = cfg.sim_dt
    wb = spec.worldbody
    ground = {"contype": 0, "conaffinity": 1, "group": 0, "condim": 3}
    if cfg.terrain == "slope":
        th = math.radians(cfg.slope_deg)
        length, thick, x0 = 3.0, 0.05, 1.0
        top = length * math.sin(th)
        cx = x0 + 0.5 * length * math.cos(th) + thick * math.sin(th)
        cz = 0.5 * top - thick * math.cos(th)
        wb.add_geom(
            name="slope", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.5 * length + 0.02, 2.0, thick],
            pos=[cx, 0.0, cz], quat=[math.cos(-th / 2), 0.0, math.sin(-th / 2), 0.0], material="terrain", **ground,
        )
        x1 = x0 + length * math.cos(th)
        wb.add_geom(
            name="plateau", type=mujoco.mjtGeom.mjGEOM_BOX, size=[1.5, 2.0, 0.5 * top],
            pos=[x1 + 1.5, 0.0, 0.5 * top], material="terrain", **ground,
        )
        x2 = x1 + 3.0  # mirrored ramp back down to the floor
        wb.add_geom(
            name="slope_down", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.5 * length + 0.02, 2.0, thick],
            pos=[x1 + x2 - cx, 0.0, cz], quat=[math.cos(th / 2), 0.0, math.sin(th / 2), 0.0],
            material="terrain", **ground,
        )
    elif cfg.terrain == "rough":
        nrow, ncol, rx, ry = 120, 160, 4.0, 3.0
        data = _rough_heights(nrow, ncol, cfg.terrain_seed)
        spec.add_hfield(
            name="rough", size=[rx, ry, max(cfg.rough_height, 1e-4), 0.05], nrow=nrow, ncol=ncol,
            userdata=data.ravel().tolist(),
        )
        wb.add_geom(
            name="rough", type=mujoco.mjtGeom.mjGEOM_HFIELD, hfieldname="rough", pos=[5.0, 0.0, 0.0],
            material="terrain", **ground,
        )
    if cfg.impact is not None:
        _add_pendulum(spec, cfg.impact)
    return spec.compile()


PARK_Z = -20.0  # m, where the pendulum waits before its release (below the floor; it collides with nothing)


def _add_pendulum(spec: mujoco.MjSpec, imp: ImpactConfig) -> None:
    """Mocap pivot -> hinge about the pivot's x axis -> point mass at (0, 0, -length), sphere geom."""
    pivot = spec.worldbody.add_body(name="impact_pivot", mocap=True, pos=[0.0, 0.0, PARK_Z])
    link = pivot.add_body(name="impact_bob", pos=[0.0, 0.0, 0.0])
    link.add_joint(name="impact", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[1.0, 0.0, 0.0], damping=0.0,
                   armature=0.0)
    link.mass = imp.mass
    link.ipos = [0.0, 0.0, -imp.length]
    link.inertia = [1e-6, 1e-6, 1e-6]  # a point mass: all the kinetic energy is translational
    link.explicitinertial = True
    link.add_geom(name="impact_bob", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[imp.radius, 0.0, 0.0],
                  pos=[0.0, 0.0, -imp.length], contype=0, conaffinity=1, group=2, condim=3, rgba=[0.8, 0.2, 0.1, 1])
    link.add_geom(name="impact_rod", type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.006, 0.0, 0.0],
                  fromto=[0.0, 0.0, 0.0, 0.0, 0.0, -imp.length + imp.radius], contype=0, conaffinity=0,
                  group=2, rgba=[0.3, 0.3, 0.3, 1])


def _quat_to_mat(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


# _quat_to_mat's nine entries as 1 - 2 (p_i + s p_j) on the diagonal and 2 (p_i + s p_j) off it, with
# p = the products w w .. z z of the quaternion's components (x - y is x + (-y) in IEEE arithmetic)
_PAIRS = np.array([(1, 1), (2, 2), (3, 3), (1, 2), (1, 3), (2, 3), (0, 1), (0, 2), (0, 3)])  # xx .. wz below
_XX, _YY, _ZZ, _XY, _XZ, _YZ, _WX, _WY, _WZ = range(9)
_ENTRY_I = np.array([_YY, _XY, _XZ, _XY, _XX, _YZ, _XZ, _YZ, _XX])
_ENTRY_J = np.array([_ZZ, _WZ, _WY, _WZ, _ZZ, _WX, _WY, _WX, _YY])
_ENTRY_S = np.array([1.0, -1.0, 1.0, 1.0, 1.0, -1.0, -1.0, 1.0, 1.0])
_DIAG = np.array([True, False, False, False, True, False, False, False, True])


def _quat_to_mats(q: np.ndarray) -> np.ndarray:
    """(E, 3, 3) body-to-world rotations of the (E, 4) unit quaternions (w x y z); the same arithmetic,
    so the same bits, as :func:`_quat_to_mat` row by row."""
    if q.shape[0] == 1:  # one env: the scalar formula is cheaper than the table's index operations
        return _quat_to_mat(q[0])[None]
    p = q[:, _PAIRS[:, 0]] * q[:, _PAIRS[:, 1]]
    m = 2 * (p[:, _ENTRY_I] + _ENTRY_S * p[:, _ENTRY_J])
    return np.where(_DIAG, 1 - m, m).reshape(-1, 3, 3)


def _to_body(rot: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(E, 3) world vectors ``v`` in the body frames ``rot`` (E, 3, 3): ``rot[e].T @ v[e]``."""
    return np.matmul(rot.transpose(0, 2, 1), v[:, :, None])[:, :, 0]


def _proprio_rows(qpos: np.ndarray, qvel: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """(E, 33) (angular velocity, projected gravity, q, qdot, body-frame linear velocity) of the states
    ``qpos`` (E, nq), ``qvel`` (E, nv) with base rotations ``rot`` (E, 3, 3): the latency ring buffer's rows."""
    row = np.empty((qpos.shape[0], 33))
    row[:, 0:3] = qvel[:, 3:6]
    row[:, 3:6] = -rot[:, 2, :]  # projected gravity: the world z axis in the body frame
    row[:, 6:18] = qpos[:, 7:19]
    row[:, 18:30] = qvel[:, 6:18]
    row[:, 30:33] = _to_body(rot, qvel[:, 0:3])
    return row


# ------------------------------------------------------------------------------------------------
# env


class Go2Env(gymnasium.Env):
    """Go2 velocity-command locomotion. See the module docstring for spaces, info and conventions.

    ``Go2Env(config)`` takes a :class:`Go2Config`, a dict, or keyword overrides
    (``Go2Env(terrain="slope", kp=30)``). ``reset(options={"command": (vx, vy, yaw)})`` fixes the
    command for that episode; :meth:`set_command` changes it mid-episode.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": [], "render_fps": 50}

    def __init__(self, config: Go2Config | dict[str, Any] | None = None, render_mode: str | None = None,
                 **overrides: Any) -> None:
        super().__init__()
        if render_mode is not None:
            raise DmpcError(f"render_mode: Go2Env renders through dmpc.robots.go2.render, got {render_mode!r}")
        if isinstance(config, Go2Config):
            config = config.model_dump()
        base = dict(config or {})
        base.update(overrides)
        self.config: Go2Config = Go2Config.coerce(base)
        cfg = self.config
        self._config_key = cfg.model_dump_json()  # step_many batches envs with equal keys
        self.render_mode = None
        self.model = build_model(cfg)
        self.data = mujoco.MjData(self.model)
        self._bind()
        m = self.model
        self._trunk = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "trunk")
        self._nominal_model = R.NominalModel.save(m, self._trunk)
        self._foot_sites = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, n) for n in C.FOOT_NAMES])
        foot_geoms = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n) for n in C.FOOT_NAMES]
        self._foot_geoms = np.array(foot_geoms)
        self._foot_of_geom = np.full(m.ngeom, -1)
        self._foot_of_geom[self._foot_geoms] = np.arange(4)
        self._is_ground = m.geom_group == 0
        self._is_fall = np.zeros(m.ngeom, dtype=bool)
        self._is_fall[[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n) for n in C.FALL_GEOMS]] = True
        self._is_base = np.zeros(m.ngeom, dtype=bool)
        self._is_base[[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n) for n in C.BASE_GEOMS]] = True
        self._force6 = np.zeros(6)
        self._pair_tables = self._contact_tables()
        self._flags: dict[str, Any] = {}
        self._imp_joint = self._imp_geom = self._imp_mocap = -1
        if cfg.impact is not None:
            jnt = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "impact")
            self._imp_qpos, self._imp_qvel = int(m.jnt_qposadr[jnt]), int(m.jnt_dofadr[jnt])
            self._imp_geom = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "impact_bob")
            self._imp_mocap = int(m.body_mocapid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "impact_pivot")])
            self._imp_conaffinity = int(m.geom_conaffinity[self._imp_geom])
        self._imp_state: dict[str, Any] = {}
        self._ray_group = np.array([1, 0, 0, 0, 0, 0], dtype=np.uint8)
        self._ray_geomid = np.zeros(1, dtype=np.int32)
        self._limits = np.asarray(C.TORQUE_LIMITS)
        self.action_space = gymnasium.spaces.Box(-cfg.action_clip, cfg.action_clip, (C.ACTION_DIM,), np.float32)
        self.observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (C.OBS_DIM,), np.float32)
        self.layout = C.layout()
        self.params = R.DomainParams(friction=cfg.friction, latency_s=cfg.latency_s)
        self._command = np.zeros(3)
        self._command_override: np.ndarray | None = None
        self._prev_action = np.zeros(12)
        self._steps = 0
        self._push_next = 0
        self._torque = np.zeros(12)
        self._power = 0.0
        self._delay = 0
        self._buf = np.zeros((1, 33))
        self._buf_ptr = 0
        self._needs_reset = True

    def _bind(self) -> None:
        """The handles the batched step uses every substep (views of MjData's arrays, fixed for its lifetime)."""
        self._mj = (self.model, self.data, self.data.ctrl, self.data.qpos, self.data.qvel)

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state.pop("_mj", None)  # views: a copy must take them from its own MjData
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._bind()

    # -- public helpers -------------------------------------------------------------------------
    @property
    def time(self) -> float:
        return float(self.data.time)

    @property
    def command(self) -> np.ndarray:
        return self._command.copy()

    def set_command(self, vx: float, vy: float = 0.0, yaw: float = 0.0) -> None:
        """Fix the command from now on (overrides the config's mode until the next reset)."""
        self._command_override = np.array([vx, vy, yaw], dtype=np.float64)
        self._command = self._command_override.copy()

    # -- gymnasium API --------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        options = dict(options or {})
        cmd_opt = options.pop("command", None)
        if options:
            raise DmpcError(f"reset options: unknown key '{next(iter(options))}'; valid: command")
        cfg, m, d, rng = self.config, self.model, self.data, self.np_random

        self.params = R.sample(cfg.randomization, rng, friction=cfg.friction, latency_s=cfg.latency_s)
        mujoco.mj_resetData(m, d)
        R.apply(m, d, self._nominal_model, self.params)
        mujoco.mj_resetData(m, d)

        q0 = np.clip(C.NOMINAL_Q * self.params.init_joint_scale, C.JOINT_LOWER, C.JOINT_UPPER)
        d.qpos[:3] = 0.0
        d.qpos[3:7] = (1.0, 0.0, 0.0, 0.0)
        d.qpos[7:19] = q0
        self._reset_impact()
        mujoco.mj_kinematics(m, d)
        lift = -np.inf
        for site in self._foot_sites:
            p = d.site_xpos[site]
            ground = self._ground_height(p + np.array([0.0, 0.0, 1.0]))
            lift = max(lift, ground - (p[2] - C.FOOT_RADIUS))
        d.qpos[2] = lift + 0.002
        mujoco.mj_forward(m, d)

        self._command_override = None
        if cmd_opt is not None:
            cmd = np.asarray(cmd_opt, dtype=np.float64).reshape(-1)
            if cmd.shape != (3,) or not np.all(np.isfinite(cmd)):
                raise DmpcError(f"reset options: 'command' must be 3 finite numbers (vx, vy, yaw), got {cmd_opt!r}")
            self._command_override = cmd
        if cfg.command.mode == "random":
            c = cfg.command
            self._random_command = np.array([R._uniform(rng, c.vx), R._uniform(rng, c.vy), R._uniform(rng, c.yaw)])
        self._update_command()

        self._prev_action = np.zeros(12)
        self._steps = 0
        self._push_next = 0
        self._torque = np.zeros(12)
        self._power = 0.0
        self._delay = int(round(self.params.latency_s / cfg.sim_dt))
        qpos, qvel = _gather([self])
        rot = _quat_to_mats(qpos[:, 3:7])
        self._buf = np.zeros((self._delay + 1, 33))
        self._buf[:] = _proprio_rows(qpos, qvel, rot)[0]
        self._buf_ptr = 0
        self._needs_reset = False
        obs, seen = _observations([self])
        domain = self.params.as_dict()
        return obs[0], _env_info(_info_batch([self], np.zeros((1, 12)), qpos, qvel, rot, seen, domain), 0, domain)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        a = np.asarray(action, dtype=np.float64).reshape(1, 12)
        domain = self.params.as_dict()
        obs, reward, terminated, truncated, info = step_envs([self], a, domain)
        return obs[0], float(reward[0]), bool(terminated[0]), bool(truncated[0]), _env_info(info, 0, domain)

    @staticmethod
    def step_many(envs: Sequence[Go2Env], actions: np.ndarray) -> list[tuple[np.ndarray, float, bool, bool, dict]]:
        """``[env.step(actions[i]) for i, env in enumerate(envs)]``, bit for bit, computed as one
        :func:`step_envs` batch per group of envs with equal configs (what ``dmpc.apps.rollout`` calls);
        envs of a subclass that overrides ``step`` are stepped through it, one by one."""
        if any(type(env).step is not Go2Env.step for env in envs):  # a subclass's own step is honoured
            return [env.step(a) for env, a in zip(envs, actions, strict=True)]
        actions = np.asarray(actions, dtype=np.float64).reshape(len(envs), 12)
        groups: dict[str, list[int]] = {}
        for i, env in enumerate(envs):
            groups.setdefault(env._config_key, []).append(i)
        out: list[Any] = [None] * len(envs)
        for idx in groups.values():
            group = [envs[i] for i in idx]
            obs, reward, terminated, truncated, info = step_envs(group, actions[idx], None)
            for j, i in enumerate(idx):
                row = _env_info(info, j, group[j].params.as_dict())
                out[i] = (obs[j], float(reward[j]), bool(terminated[j]), bool(truncated[j]), row)
        return out

    # -- internals -------------------------------------------------------------------------------
    def _update_command(self) -> None:
        c = self.config.command
        if self._command_override is not None:
            self._command = self._command_override.copy()
        elif c.mode == "fixed":
            self._command = np.array(c.value, dtype=np.float64)
        elif c.mode == "random":
            self._command = self._random_command.copy()
        else:
            self._command = c.at(self.data.time)

    def _apply_push(self) -> None:
        p = self.config.push
        dx, dy = np.asarray(p.direction) / math.hypot(*p.direction)
        if p.frame == "heading":
            w, x, y, z = self.data.qpos[3:7]
            yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
            c, s = math.cos(yaw), math.sin(yaw)
            dx, dy = c * dx - s * dy, s * dx + c * dy
        self.data.qvel[0] += p.speed * dx
        self.data.qvel[1] += p.speed * dy

    # -- pendulum impact ---------------------------------------------------------------------------
    def _reset_impact(self) -> None:
        imp = self.config.impact
        if imp is None:
            return
        m, d = self.model, self.data
        m.geom_conaffinity[self._imp_geom] = self._imp_conaffinity
        d.mocap_pos[self._imp_mocap] = (0.0, 0.0, PARK_Z)
        d.mocap_quat[self._imp_mocap] = (1.0, 0.0, 0.0, 0.0)
        self._imp_angle = math.radians(imp.angle_deg) * (1.0 if imp.side == "left" else -1.0)
        d.qpos[self._imp_qpos] = self._imp_angle
        d.qvel[self._imp_qvel] = 0.0
        self._imp_state = {"released": False, "struck": False, "strike_speed": float("nan"), "strike_time": None,
                           "done": False, "pivot": None}

    def _impact_before_substep(self) -> None:
        imp, d, st = self.config.impact, self.data, self._imp_state
        assert imp is not None
        if not st["released"]:
            if d.time < imp.release_s - 1e-9:  # held at its release angle, parked out of the way
                d.qpos[self._imp_qpos], d.qvel[self._imp_qvel] = self._imp_angle, 0.0
                return
            # release: put the pivot above where the trunk will be at the strike (current planar velocity
            # and yaw rate extrapolated), level with the trunk, the bob's lowest point 2 cm into its side face
            fall = imp.time_s - d.time
            w, x, y, z = d.qpos[3:7]
            yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)) + float(d.qvel[5]) * fall
            pos = d.qpos[0:3] + np.array([d.qvel[0] * fall, d.qvel[1] * fall, 0.0])
            sign = 1.0 if imp.side == "left" else -1.0
            reach = C.TRUNK_HALF_WIDTH + imp.radius - 0.02
            pivot = pos + np.array([-math.sin(yaw), math.cos(yaw), 0.0]) * sign * reach
            pivot[2] = pos[2] + imp.length
            d.mocap_pos[self._imp_mocap] = pivot
            d.mocap_quat[self._imp_mocap] = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
            d.qpos[self._imp_qpos], d.qvel[self._imp_qvel] = self._imp_angle, 0.0
            st["released"], st["pivot"] = True, pivot
        st["speed_before"] = abs(float(d.qvel[self._imp_qvel])) * imp.length

    def _impact_after_substep(self) -> None:
        imp, m, d, st = self.config.impact, self.model, self.data, self._imp_state
        assert imp is not None
        if not st["released"]:
            return
        if not st["struck"]:
            n = d.ncon
            if n and bool(np.any(d.contact.geom[:n] == self._imp_geom)):
                st["struck"], st["strike_time"] = True, float(d.time)
                st["strike_speed"] = st["speed_before"]  # the speed the touch started with
        elif d.time >= st["strike_time"] + imp.collide_s - 1e-9:
            m.geom_conaffinity[self._imp_geom] = 0  # one strike per episode
            st["done"] = True

    def _contact_tables(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Lookup tables of the contact classification: ``pair[g1, g2]`` the geom that touches the ground
        in a contact of geoms g1, g2 (g2 when g1 is ground, g1 when g2 is, else -1), and, indexed by that
        geom (-1: the last entry), its foot (or -1), whether it is a strict-fall geom, a trunk geom."""
        ground, ng = self._is_ground, self.model.ngeom
        g1, g2 = np.meshgrid(np.arange(ng), np.arange(ng), indexing="ij")
        pair = np.where(ground[g1], g2, np.where(ground[g2], g1, -1))
        return (pair, np.append(self._foot_of_geom, -1), np.append(self._is_fall, False),
                np.append(self._is_base, False))

    def _delayed(self) -> np.ndarray:
        """(33,) the proprioceptive row written ``latency_s`` ago (:func:`_proprio_rows`' order)."""
        return self._buf[(self._buf_ptr - self._delay) % self._buf.shape[0]]

    def _ground_height(self, point: np.ndarray) -> float:
        dist = mujoco.mj_ray(self.model, self.data, point, np.array([0.0, 0.0, -1.0]), self._ray_group, 1, -1,
                             self._ray_geomid)
        return float(point[2] - dist) if dist >= 0 else 0.0

# ------------------------------------------------------------------------------------------------
# the step, for E envs at once (Go2Env.step is E = 1)

_SCALARS: dict[str, type] = {
    "base_height": float, "mech_power": float, "time": float, "base_mass": float, "base_contact_force": float,
    "fall_strict": bool, "base_contact": bool, "fall_base_contact": bool, "impact_released": bool,
    "impact_struck": bool, "impact_bob_speed": float, "impact_strike_speed": float,
}


def _env_info(info: dict[str, Any], j: int, domain: Any) -> dict[str, Any]:
    """Env ``j``'s info out of a batch's (scalars as Python floats and bools), with its ``domain``."""
    return {k: domain if k == "domain" else _SCALARS[k](v[j]) if k in _SCALARS else v[j] for k, v in info.items()}


def _gather(envs: Sequence[Go2Env]) -> tuple[np.ndarray, np.ndarray]:
    """(E, nq) positions and (E, nv) velocities of the envs' MuJoCo data (copies)."""
    qpos = np.array([env.data.qpos for env in envs])
    return qpos, np.array([env.data.qvel for env in envs])


Seen = tuple[np.ndarray, np.ndarray, np.ndarray]  # (E, 33) delayed rows, (E, 3) commands, (E, 12) previous actions


def _observations(envs: Sequence[Go2Env]) -> tuple[np.ndarray, Seen]:
    """(E, 45) float32 observations and what they are made of (the info's observed state reuses it)."""
    delayed = np.array([env._delayed() for env in envs])
    cmd, prev = np.array([env._command for env in envs]), np.array([env._prev_action for env in envs])
    obs = np.concatenate([delayed[:, 0:6], cmd, delayed[:, 6:30], prev], axis=1).astype(np.float32)
    return obs, (delayed, cmd, prev)


def _contacts(envs: Sequence[Go2Env]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Feet in ground contact (E, 4), whether a strict-fall geom touches the ground (E,), and the norm
    (N) of the net ground force on the trunk body (E,); all envs' contacts classified at once through
    the geom-pair tables of :meth:`Go2Env._contact_tables`."""
    n = len(envs)
    feet, fall, base_force = np.zeros((n, 4), dtype=bool), np.zeros(n, dtype=bool), np.zeros(n)
    counts = [env.data.ncon for env in envs]
    total = sum(counts)
    if not total:
        return feet, fall, base_force
    pair, foot_of, is_fall, is_base = envs[0]._pair_tables  # one config: the same geom ids in every env
    if n == 1:
        g, owner = envs[0].data.contact.geom[:total], np.zeros(total, dtype=np.intp)
    else:
        g = np.concatenate([env.data.contact.geom[:c] for env, c in zip(envs, counts, strict=True) if c])
        owner = np.repeat(np.arange(n), counts)
    other = pair[g[:, 0], g[:, 1]]  # the non-ground geom of a ground contact, -1 for other contacts
    foot = foot_of[other]
    on_foot = foot >= 0
    feet[owner[on_foot], foot[on_foot]] = True
    fall[owner[is_fall[other]]] = True
    base = np.flatnonzero(is_base[other])
    if base.size:
        start = np.cumsum([0, *counts])
        for e in np.unique(owner[base]):
            env, net = envs[e], np.zeros(3)
            m, d = env.model, env.data
            for k in base[owner[base] == e] - start[e]:
                mujoco.mj_contactForce(m, d, int(k), env._force6)
                f = d.contact.frame[k].reshape(3, 3).T @ env._force6[:3]  # contact frame -> world
                net += f if env._is_ground[d.contact.geom[k, 1]] else -f  # same sign for every contact
            base_force[e] = float(np.linalg.norm(net))
    return feet, fall, base_force


def _info_batch(envs: Sequence[Go2Env], actions: np.ndarray, qpos: np.ndarray, qvel: np.ndarray, rot: np.ndarray,
                seen: Seen, domain: Any) -> dict[str, Any]:
    """The info of every env (the module docstring's keys) as (E, ...) arrays, from their current state
    ``qpos`` / ``qvel`` (as :func:`_gather` gives it; base rotations ``rot``) and what the observations
    were made of (``seen``, :func:`_observations`); ``domain`` is put in as given."""
    cfg = envs[0].config
    delayed, cmd, prev = seen
    lin_b, ang_b, grav = _to_body(rot, qvel[:, 0:3]), qvel[:, 3:6].copy(), -rot[:, 2, :]
    state = np.concatenate([lin_b, ang_b, grav, cmd, qpos[:, 7:19], qvel[:, 6:18], prev], axis=1)
    observed = np.concatenate([delayed[:, 30:33], delayed[:, 0:6], cmd, delayed[:, 6:30], prev], axis=1)
    for i, env in enumerate(envs):
        if env._delay == 0:
            observed[i] = state[i]
    feet, fall_contact, base_force = _contacts(envs)
    base = qpos[:, 0:3].copy()
    height = base[:, 2] - np.array([env._ground_height(base[i]) for i, env in enumerate(envs)])
    finite = np.isfinite(qpos).all(axis=1) & np.isfinite(qvel).all(axis=1)
    strict = ~finite | (height < cfg.min_base_height) | (grav[:, 2] > -math.cos(cfg.max_tilt))
    if cfg.terminate_on_contact:
        strict |= fall_contact
    upside = np.array([
        max(abs(math.atan2(r[2, 1], r[2, 2])), abs(math.asin(max(-1.0, min(1.0, -r[2, 0]))))) > C.BASE_CONTACT_MAX_ROLL
        for r in rot
    ])
    base_contact = base_force > C.BASE_CONTACT_FORCE
    info = {
        "state": state,
        "observed_state": observed,
        "action": np.array(actions, dtype=np.float64),
        "base_height": height,
        "base_pos": base,
        "base_quat": qpos[:, 3:7].copy(),
        "base_lin_vel": lin_b,
        "base_ang_vel": ang_b,
        "joint_torque": np.array([env._torque for env in envs]),
        "foot_pos": np.array([env.data.site_xpos[env._foot_sites] for env in envs]),
        "foot_contact": feet,
        "mech_power": np.array([env._power for env in envs], dtype=np.float64),
        "command": cmd,
        "time": np.array([env.data.time for env in envs]),
        "domain": domain,
        "base_mass": np.array([env.model.body_mass[env._trunk] for env in envs]),
        "fall_strict": strict,
        "base_contact": base_contact,
        "base_contact_force": base_force,
        "fall_base_contact": ~finite | base_contact | upside,
    }
    if cfg.impact is not None:
        states = [env._imp_state for env in envs]
        info["impact_released"] = np.array([st["released"] for st in states], dtype=bool)
        info["impact_struck"] = np.array([st["struck"] for st in states], dtype=bool)
        info["impact_bob_speed"] = np.array(
            [abs(float(env.data.qvel[env._imp_qvel])) * cfg.impact.length for env in envs])
        info["impact_strike_speed"] = np.array([st["strike_speed"] for st in states], dtype=np.float64)
    return info


def _advance(envs: Sequence[Go2Env], a: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The physics of one control step for clipped actions ``a`` (E, 12): ``decimation`` substeps of the
    PD law (pushes and the pendulum between them), the latency rows, torque and power means, the step
    count and the command. Returns the new (E, nq) positions, (E, nv) velocities and (E, 3, 3) rotations."""
    n, cfg = len(envs), envs[0].config
    target = C.NOMINAL_Q + cfg.action_scale * a
    gain = np.array([env.params.motor_strength for env in envs])
    kp_t, kd_g = gain * cfg.kp, gain * cfg.kd
    hi = envs[0]._limits
    lo = -hi
    qpos, qvel = _gather(envs)
    q, qd = qpos[:, 7:19], qvel[:, 6:18]  # views: the rows are refreshed in place after every substep
    torque_sum = np.zeros((n, 12))
    abs_tau, abs_qd = np.empty((cfg.decimation, n, 12)), np.empty((cfg.decimation, n, 12))
    push_times = cfg.push.times_s
    impact = [cfg.impact is not None and not env._imp_state["done"] for env in envs]
    per_substep = bool(push_times) or any(impact)
    buffered = [i for i, env in enumerate(envs) if env._delay > 0]
    rows = rot = None
    for sub in range(cfg.decimation):
        if per_substep:
            for i, env in enumerate(envs):
                if env._push_next < len(push_times) and env.data.time >= push_times[env._push_next] - 1e-9:
                    env._apply_push()
                    env._push_next += 1
                if impact[i]:
                    env._impact_before_substep()
        tau = np.minimum(np.maximum(kp_t * (target - q) - kd_g * qd, lo), hi)
        torque_sum += tau
        np.abs(tau, out=abs_tau[sub])
        np.abs(qd, out=abs_qd[sub])
        for i, env in enumerate(envs):
            m, d, ctrl, d_qpos, d_qvel = env._mj
            ctrl[:] = tau[i]
            mujoco.mj_step(m, d)
            if impact[i]:
                env._impact_after_substep()
            qpos[i], qvel[i] = d_qpos, d_qvel
        if buffered:
            rot = _quat_to_mats(qpos[:, 3:7])
            rows = _proprio_rows(qpos, qvel, rot)
            for i in buffered:
                env = envs[i]
                env._buf_ptr = (env._buf_ptr + 1) % env._buf.shape[0]
                env._buf[env._buf_ptr] = rows[i]
    if rot is None:
        rot = _quat_to_mats(qpos[:, 3:7])
    if len(buffered) < n:
        rows = _proprio_rows(qpos, qvel, rot) if rows is None else rows
        for i, env in enumerate(envs):
            if env._delay == 0:
                env._buf[0] = rows[i]
    # mean power: each substep's sum_j |tau_j| |qdot_j| (row-wise dots as one stacked matmul: the bits of
    # np.dot; np.einsum's differ), summed over the substeps in order
    dots = np.matmul(abs_tau[:, :, None, :], abs_qd[:, :, :, None])[:, :, 0, 0]  # (decimation, E)
    power_sum = np.zeros(n)
    for sub in range(cfg.decimation):
        power_sum += dots[sub]
    torque, power = torque_sum / cfg.decimation, power_sum / cfg.decimation
    for i, env in enumerate(envs):
        env._torque, env._power, env._prev_action = torque[i], float(power[i]), a[i]
        env._steps += 1
        mujoco.mj_kinematics(env.model, env.data)
        env._update_command()
    return qpos, qvel, rot


def step_envs(envs: Sequence[Go2Env], actions: np.ndarray, domain: Any
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
    """Advance the envs ``envs`` (built from one config) by one control step with ``actions`` (E, 12).

    The one implementation of the step: ``Go2Env.step`` calls it with E = 1, ``Go2VecEnv.step`` with all
    of its envs. The PD law, the observations and the info are computed for all envs at once ((E, ...)
    arrays: the per-call cost of small numpy operations is paid once, not E times); MuJoCo steps each
    env's data in turn. Returns ``obs (E, 45) float32, reward (E,), terminated (E,), truncated (E,),
    info`` (arrays stacked over envs; ``domain`` is put in as given). Envs are not reset here.
    """
    for env in envs:
        if env._needs_reset:
            raise DmpcError("Go2Env.step: call reset() first (the episode has not started or has ended)")
    n, cfg = len(envs), envs[0].config
    a = np.clip(np.asarray(actions, dtype=np.float64).reshape(n, 12), -cfg.action_clip, cfg.action_clip)
    if not np.all(np.isfinite(a)):
        raise DmpcError("Go2Env.step: action contains NaN or inf")
    qpos, qvel, rot = _advance(envs, a)
    obs, seen = _observations(envs)
    info = _info_batch(envs, a, qpos, qvel, rot, seen, domain)
    terminated = (info["fall_strict"] if cfg.fall_criterion == "strict" else info["fall_base_contact"]).copy()
    truncated = ~terminated & (np.array([env._steps for env in envs]) >= cfg.max_steps)
    reward = np.zeros(n)
    for i, env in enumerate(envs):
        env._needs_reset = bool(terminated[i] or truncated[i])
        if not terminated[i]:
            reward[i] = _reward(cfg, info["base_lin_vel"][i], info["base_ang_vel"][i], env._command)
    return obs, reward, terminated, truncated, info


def _reward(cfg: Go2Config, v: np.ndarray, w: np.ndarray, c: np.ndarray) -> float:
    """The env's scalar reward: exponential linear and yaw-rate tracking plus the alive bonus."""
    lin = math.exp(-float(((v[:2] - c[:2]) ** 2).sum()) / cfg.tracking_sigma)
    yaw = math.exp(-float((w[2] - c[2]) ** 2) / cfg.tracking_sigma)
    return cfg.reward_lin * lin + cfg.reward_yaw * yaw + cfg.reward_alive


# ------------------------------------------------------------------------------------------------
# batched


class Go2VecEnv:
    """``num_envs`` independent :class:`Go2Env` stepped as one batch by :func:`step_envs`: the PD law,
    observations and info as (N, ...) arrays, MuJoCo stepping each env's data in a plain loop (measured
    faster than ``mujoco.rollout`` here, because the PD law must run between substeps; see
    benchmarks/bench_env.py). The same bits as stepping each :class:`Go2Env` alone.

    ``step(actions (N, 12))`` returns ``obs (N, 45) float32, rewards (N,), terminated (N,), truncated
    (N,), infos`` where ``infos`` maps each info key to an array stacked over envs. Finished envs reset
    in the same step: their row of ``obs``/``infos`` is the new episode's first one, and the last
    observation and state of the finished episode are in ``infos["final_obs"]``, ``infos["final_state"]``
    (rows valid where ``infos["_final"]`` is True).
    """

    def __init__(self, num_envs: int, config: Go2Config | dict[str, Any] | None = None, *,
                 seed: int | None = None, **overrides: Any) -> None:
        if int(num_envs) < 1:
            raise DmpcError(f"num_envs: must be at least 1, got {num_envs}")
        self.num_envs = int(num_envs)
        self.envs = [Go2Env(config, **overrides) for _ in range(self.num_envs)]
        self.config = self.envs[0].config
        self.single_observation_space = self.envs[0].observation_space
        self.single_action_space = self.envs[0].action_space
        self.observation_space = gymnasium.vector.utils.batch_space(self.single_observation_space, self.num_envs)
        self.action_space = gymnasium.vector.utils.batch_space(self.single_action_space, self.num_envs)
        self.layout = C.layout()
        self._seed = seed
        self._domain: dict[str, np.ndarray] | None = None  # the envs' DomainParams stacked, rebuilt on a reset
        self._domain_of: list[Any] = []  # the DomainParams each row was stacked from

    @staticmethod
    def _stack(infos: list[dict[str, Any]]) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for key in infos[0]:
            if key == "domain":
                out[key] = {k: np.stack([np.asarray(i[key][k]) for i in infos]) for k in infos[0][key]}
            else:
                out[key] = np.stack([np.asarray(i[key]) for i in infos])
        return out

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        seed = self._seed if seed is None else seed
        results = [
            env.reset(seed=None if seed is None else seed + i, options=options) for i, env in enumerate(self.envs)
        ]
        info = self._stack([r[1] for r in results])
        self._domain = {k: v.copy() for k, v in info["domain"].items()}
        self._domain_of = [env.params for env in self.envs]
        return np.stack([r[0] for r in results]), info

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        actions = np.asarray(actions)
        if actions.shape != (self.num_envs, C.ACTION_DIM):
            raise DmpcError(f"actions: expected shape ({self.num_envs}, {C.ACTION_DIM}), got {actions.shape}")
        domain = None
        if self._domain is not None:
            for i, env in enumerate(self.envs):
                if env.params is not self._domain_of[i]:  # an env reset on its own since: its row anew
                    self._domain_row(i, env.params.as_dict())
            domain = {k: v.copy() for k, v in self._domain.items()}
        obs, rew, term, trunc, out = step_envs(self.envs, actions, domain)
        done = term | trunc
        final_obs = np.zeros((self.num_envs, C.OBS_DIM), dtype=np.float32)
        final_state = np.zeros((self.num_envs, C.STATE_DIM))
        for i in np.flatnonzero(done):
            final_obs[i], final_state[i] = obs[i], out["state"][i]
            obs[i], info = self.envs[i].reset()
            for key, value in info.items():
                if key == "domain":
                    self._domain_row(i, value)
                    for k, v in value.items():
                        out["domain"][k][i] = v
                else:
                    out[key][i] = value
        out["final_obs"], out["final_state"], out["_final"] = final_obs, final_state, done
        return obs, rew, term, trunc, out

    def _domain_row(self, i: int, domain: dict[str, Any]) -> None:
        assert self._domain is not None
        for k, v in domain.items():
            self._domain[k][i] = v
        self._domain_of[i] = self.envs[i].params

    def close(self) -> None:
        for env in self.envs:
            env.close()
