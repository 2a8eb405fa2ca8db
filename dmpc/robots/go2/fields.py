"""What each field of the Go2's layout means: units, frame, and a line of description (``dmpc layout``)."""

from __future__ import annotations

from dmpc.robots import FieldDoc

FIELD_DOCS: dict[str, FieldDoc] = {
    "base_lin_vel": FieldDoc("m/s", "body", "trunk linear velocity, in the trunk's own frame (x forward, y left)"),
    "base_ang_vel": FieldDoc("rad/s", "body", "trunk angular velocity (roll, pitch, yaw rates) in the trunk frame"),
    "gravity": FieldDoc("1", "body", "unit gravity direction in the trunk frame ((0, 0, -1) when level)"),
    "command": FieldDoc("m/s, m/s, rad/s", "body", "commanded forward and lateral velocity and yaw rate"),
    "q": FieldDoc("rad", "joint", "joint positions (FR, FL, RR, RL legs; hip, thigh, calf)"),
    "qdot": FieldDoc("rad/s", "joint", "joint velocities"),
    "prev_action": FieldDoc("action units", "joint", "the previous step's action (the PD target offsets)"),
    "action": FieldDoc("action units (x 0.25 rad)", "joint",
                       "PD target offsets from the nominal pose: q_target = q_nominal + 0.25 * a (Kp 40, Kd 1)"),
}
