"""Command tracking: exponential kernels on base velocity error."""

from __future__ import annotations

import math

import torch

from dmpc.errors import DmpcError
from dmpc.layout import Trajectory
from dmpc.registry import BuildContext, register_reward
from dmpc.rewards._checks import Columns, Constant, non_negative, positive, resolve_columns


@register_reward("velocity_tracking_exp")
class VelocityTrackingExp:
    """Rewards base velocity that follows the command (step-mean of exp kernels on xy and yaw-rate error); returns (B,).

    R = (1/L) sum_t [exp(-||v_xy,t - c_xy,t||^2 / sigma) + yaw_weight * exp(-(w_z,t - c_yaw,t)^2 / sigma_yaw)].
    v_xy is ``lin_vel_elements`` of ``lin_vel_field`` (default its first two components), w_z is
    ``yaw_element`` of ``ang_vel_field`` (default its third), and the command (vx, vy, yaw_rate) is
    ``command_elements`` of ``command_field``, or the fixed ``target`` (vx, vy, yaw_rate) when given.
    ``sigma_yaw`` defaults to ``sigma``. The value lies in [0, 1 + yaw_weight].
    """

    name = "velocity_tracking_exp"

    def __init__(
        self,
        ctx: BuildContext,
        *,
        lin_vel_field: str = "base_lin_vel",
        ang_vel_field: str = "base_ang_vel",
        command_field: str = "command",
        lin_vel_elements: list[str | int] | tuple[str | int, ...] = (0, 1),
        yaw_element: str | int = 2,
        command_elements: list[str | int] | tuple[str | int, ...] = (0, 1, 2),
        target: list[float] | None = None,
        sigma: float = 0.25,
        sigma_yaw: float | None = None,
        yaw_weight: float = 0.5,
    ) -> None:
        t = self.name
        self.v = resolve_columns(ctx, t, lin_vel_field, list(lin_vel_elements),
                                 field_param="lin_vel_field", elements_param="lin_vel_elements")
        if self.v.width != 2:
            raise DmpcError(f"{t}.lin_vel_elements: select exactly 2 components (x, y), got {self.v.width}")
        self.w = resolve_columns(ctx, t, ang_vel_field, [yaw_element],
                                 field_param="ang_vel_field", elements_param="yaw_element")
        self.sigma = positive(sigma, term=t, param="sigma")
        self.sigma_yaw = self.sigma if sigma_yaw is None else positive(sigma_yaw, term=t, param="sigma_yaw")
        self.yaw_weight = non_negative(yaw_weight, term=t, param="yaw_weight")
        self.cmd: Columns | None = None
        self.target: Constant | None = None
        if target is not None:
            if len(target) != 3:
                raise DmpcError(f"{t}.target: give 3 values (vx, vy, yaw_rate), got {len(target)}")
            vals = [float(x) for x in target]
            if not all(math.isfinite(x) for x in vals):
                raise DmpcError(f"{t}.target: values must be finite, got {vals}")
            self.target = Constant(vals)
        else:
            self.cmd = resolve_columns(ctx, t, command_field, list(command_elements),
                                       field_param="command_field", elements_param="command_elements")
            if self.cmd.width != 3:
                raise DmpcError(f"{t}.command_elements: select exactly 3 components (vx, vy, yaw_rate), "
                                f"got {self.cmd.width}")

    def __call__(self, traj: Trajectory) -> torch.Tensor:
        v = self.v.read(traj)  # (B, L, 2)
        wz = self.w.read(traj)[..., 0]  # (B, L)
        if self.cmd is not None:
            c = self.cmd.read(traj)
        else:
            assert self.target is not None
            c = self.target.like(v).expand(v.shape[0], v.shape[1], 3)
        e_xy = ((v - c[..., :2]) ** 2).sum(-1)
        e_yaw = (wz - c[..., 2]) ** 2
        r = torch.exp(-e_xy / self.sigma) + self.yaw_weight * torch.exp(-e_yaw / self.sigma_yaw)
        return r.mean(-1)
