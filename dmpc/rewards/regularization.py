"""Rate regularizers: joint velocity and finite-difference joint acceleration."""

from __future__ import annotations

import torch

from dmpc.layout import Trajectory
from dmpc.registry import BuildContext, register_reward
from dmpc.rewards._checks import resolve_columns


@register_reward("joint_vel_l2")
class JointVelL2:
    """Penalizes joint velocity (minus the sum over steps of ||qdot_t||^2); returns (B,)."""

    name = "joint_vel_l2"

    def __init__(self, ctx: BuildContext, *, field: str = "qdot", elements: list[str | int] | None = None) -> None:
        self.x = resolve_columns(ctx, self.name, field, elements)

    def __call__(self, traj: Trajectory) -> torch.Tensor:
        v = self.x.read(traj)
        return -(v * v).sum(dim=(1, 2))


@register_reward("joint_acc_l2")
class JointAccL2:
    """Penalizes joint acceleration (minus the sum over t >= 1 of ||(qdot_t - qdot_{t-1}) / dt||^2); returns (B,).

    ``dt`` is the trajectory's time step. A one-step trajectory has no difference and scores 0.
    """

    name = "joint_acc_l2"

    def __init__(self, ctx: BuildContext, *, field: str = "qdot", elements: list[str | int] | None = None) -> None:
        self.x = resolve_columns(ctx, self.name, field, elements)

    def __call__(self, traj: Trajectory) -> torch.Tensor:
        v = self.x.read(traj)
        acc = (v[:, 1:] - v[:, :-1]) / traj.dt
        return -(acc * acc).sum(dim=(1, 2))
