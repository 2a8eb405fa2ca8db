"""Body-rate terms: penalize the base's angular velocity about chosen body axes."""

from __future__ import annotations

import torch

from dmpc.layout import Trajectory
from dmpc.registry import register_reward


@register_reward("base_ang_vel_xy_l2")
def base_ang_vel_xy_l2(traj: Trajectory, *, field: str = "base_ang_vel",
                       elements: list[str | int] | None = None) -> torch.Tensor:
    """Penalizes roll and pitch rate (minus the step-mean of w_x^2 + w_y^2, rad^2/s^2); returns (B,).

    R = -(1/L) sum_t ||w_t||^2 over ``elements`` of ``field`` (default the body-frame x and y
    components of the base angular velocity, i.e. roll and pitch rate; the yaw rate is left to the
    velocity-tracking term).
    """
    w = traj.get(field, ["x", "y"] if elements is None else elements)
    return -(w * w).sum(-1).mean(-1)
