"""Fixed facts about the Go2-class robot: names, joint order, nominal pose, limits, the dmpc layout.

Joint order everywhere (qpos[7:], qvel[6:], actuators, actions, observation blocks, layout elements):
FR, FL, RR, RL legs x hip, thigh, calf, i.e. ``FR_hip, FR_thigh, FR_calf, FL_hip, ...``.

Conventions
-----------
* ``q`` in the observation, the state and the layout is the ABSOLUTE joint position in rad (not the
  offset from the nominal pose), so posture targets and joint ranges read directly in URDF terms.
* Action ``a`` (12, dimensionless) is a joint-position offset from the nominal pose:
  ``target = NOMINAL_Q + ACTION_SCALE * clip(a, -ACTION_CLIP, ACTION_CLIP)``, i.e. one action unit is
  0.25 rad and the target offset is bounded to +-1.5 rad.
* Torque: ``tau = clip(strength * (kp * (target - q) - kd * qdot), -TORQUE_LIMITS, TORQUE_LIMITS)``,
  computed in Python at every physics substep.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dmpc.layout import Field, Layout

ROBOT_NAME = "go2"
GYM_ID = "dmpc/Go2-v0"
XML_PATH = Path(__file__).with_name("go2.xml")

LEGS: tuple[str, ...] = ("FR", "FL", "RR", "RL")
JOINT_KINDS: tuple[str, ...] = ("hip", "thigh", "calf")
JOINT_NAMES: tuple[str, ...] = tuple(f"{leg}_{kind}" for leg in LEGS for kind in JOINT_KINDS)
FOOT_NAMES: tuple[str, ...] = tuple(f"{leg}_foot" for leg in LEGS)
NUM_JOINTS = 12

# Geoms of the trunk body (the legged_gym family's "base"): ground contact there is the base-contact fall.
BASE_GEOMS: tuple[str, ...] = ("trunk", "head")
# Geoms whose contact with the ground is a fall under the strict criterion: trunk, head, hips and thighs.
FALL_GEOMS: tuple[str, ...] = BASE_GEOMS + tuple(f"{leg}_{k}" for leg in LEGS for k in ("hip", "thigh"))
BASE_CONTACT_FORCE = 1.0  # N, net ground force on the trunk body above which it counts as a base contact
BASE_CONTACT_MAX_ROLL = 3.0  # rad, |roll| or |pitch| beyond which the base-contact criterion also falls

# Nominal standing pose (legged_gym / unitree_rl_gym Go2 default joint angles).
NOMINAL_Q = np.array(
    [-0.1, 0.8, -1.5, 0.1, 0.8, -1.5, -0.1, 1.0, -1.5, 0.1, 1.0, -1.5], dtype=np.float64
)
NOMINAL_Q.setflags(write=False)

# Unitree Go2 peak torques: 23.7 N m hip/thigh, 45.43 N m calf (knee).
TORQUE_LIMITS = np.tile(np.array([23.7, 23.7, 45.43]), 4)
TORQUE_LIMITS.setflags(write=False)

_FRONT = [(-1.0472, 1.0472), (-1.5708, 3.4907), (-2.7227, -0.83776)]
_REAR = [(-1.0472, 1.0472), (-0.5236, 4.5379), (-2.7227, -0.83776)]
JOINT_RANGES = np.array(_FRONT + _FRONT + _REAR + _REAR, dtype=np.float64)
JOINT_RANGES.setflags(write=False)
JOINT_LOWER = JOINT_RANGES[:, 0]
JOINT_UPPER = JOINT_RANGES[:, 1]

# Geometry (URDF): hip joint origins in the trunk frame, hip-to-thigh lateral offset, link lengths.
HIP_OFFSETS = np.array(
    [[0.1934, -0.0465, 0.0], [0.1934, 0.0465, 0.0], [-0.1934, -0.0465, 0.0], [-0.1934, 0.0465, 0.0]]
)
HIP_OFFSETS.setflags(write=False)
THIGH_OFFSET_Y = np.array([-0.0955, 0.0955, -0.0955, 0.0955])  # signed: right legs negative
THIGH_OFFSET_Y.setflags(write=False)
THIGH_LENGTH = 0.213
CALF_LENGTH = 0.213
FOOT_RADIUS = 0.022
TOTAL_MASS = 15.017  # kg, from the MJCF (6.921 + 4 x 2.024)
TRUNK_MASS = 6.921  # kg
TRUNK_COM = (0.021112, 0.0, -0.005366)  # m, trunk centre of mass in the trunk frame (MJCF inertial pos)
# Trunk envelope (trunk frame, m): bounding box of the trunk box, the head and the four hip motor housings
# at zero joint angles (x: rear hip housing -0.1934 - 0.046 .. head front 0.285 + 0.05; y: +-(0.0465 + 0.08
# + 0.02); z: trunk box bottom -0.057 .. head top 0.01 + 0.05). A randomized CoM must stay inside it.
TRUNK_ENVELOPE = ((-0.2394, -0.1465, -0.057), (0.335, 0.1465, 0.06))
TRUNK_HALF_WIDTH = 0.04675  # m, half the trunk box's width (its side faces, where the pendulum strikes)

DEFAULT_KP = 40.0
DEFAULT_KD = 1.0
ACTION_SCALE = 0.25  # rad per action unit
ACTION_CLIP = 6.0  # |a| bound, so the target offset is at most 1.5 rad
CONTROL_DT = 0.02  # 50 Hz
SIM_DT = 0.005  # 4 physics substeps per control step

OBS_DIM = 45
STATE_FIELDS: tuple[tuple[str, int, tuple[str, ...] | None], ...] = (
    ("base_lin_vel", 3, ("x", "y", "z")),
    ("base_ang_vel", 3, ("x", "y", "z")),
    ("gravity", 3, ("x", "y", "z")),
    ("command", 3, ("vx", "vy", "yaw")),
    ("q", 12, JOINT_NAMES),
    ("qdot", 12, JOINT_NAMES),
    ("prev_action", 12, JOINT_NAMES),
)
STATE_DIM = sum(w for _, w, _ in STATE_FIELDS)  # 48
ACTION_DIM = 12


def layout() -> Layout:
    """The dmpc per-step vector of the Go2 planner: 48 state columns then the 12-wide action.

    ``info["state"]`` of :class:`~dmpc.robots.go2.env.Go2Env` holds exactly the state part (in this
    order, physical units, body-frame velocities); ``info["action"]`` the action part.
    """
    fields = [Field(name, width, "state", elems) for name, width, elems in STATE_FIELDS]
    fields.append(Field("action", ACTION_DIM, "action", JOINT_NAMES))
    return Layout(tuple(fields))


def action_to_target(action: np.ndarray, action_scale: float = ACTION_SCALE, clip: float = ACTION_CLIP) -> np.ndarray:
    """Joint-position targets (rad) of an action (..., 12)."""
    return NOMINAL_Q + action_scale * np.clip(action, -clip, clip)


def target_to_action(target: np.ndarray, action_scale: float = ACTION_SCALE, clip: float = ACTION_CLIP) -> np.ndarray:
    """Inverse of :func:`action_to_target` (clipped to the action bound)."""
    return np.clip((np.asarray(target) - NOMINAL_Q) / action_scale, -clip, clip)
