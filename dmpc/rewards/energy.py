"""Energy: time-integrated absolute mechanical power of the joints."""

from __future__ import annotations

import torch

from dmpc.layout import Trajectory
from dmpc.registry import BuildContext, register_reward
from dmpc.rewards._checks import (
    Columns,
    Constant,
    all_non_negative,
    non_negative,
    per_element,
    positive,
    resolve_columns,
    resolve_matching,
    smooth_abs,
)


@register_reward("mech_power_l1")
class MechPowerL1:
    """Penalizes mechanical energy (minus sum_t sum_j |torque_j,t * qdot_j,t| * dt); returns (B,).

    The torque is read from ``torque_field`` when one is given. Otherwise it is modeled from the
    action by a PD loop: torque = kp * strength * (nominal + action_scale * action_t - q_t) - kd * qdot_t, clipped
    to +-``torque_limit`` when that is set. ``kp``, ``kd``, ``strength``, ``nominal`` and
    ``torque_limit`` are one number or one value per selected joint; the action and torque fields
    are matched to the selected joints by element name (or by position when they declare none).
    ``smooth`` > 0 replaces |x| by sqrt(x^2 + smooth^2), which has a useful gradient at 0.
    """

    name = "mech_power_l1"

    def __init__(
        self,
        ctx: BuildContext,
        *,
        q_field: str = "q",
        qdot_field: str = "qdot",
        action_field: str = "action",
        elements: list[str | int] | None = None,
        torque_field: str | None = None,
        kp: float | list[float] = 40.0,
        kd: float | list[float] = 1.0,
        strength: float | list[float] = 1.0,
        nominal: float | list[float] = 0.0,
        action_scale: float = 1.0,
        torque_limit: float | list[float] | None = None,
        smooth: float = 0.0,
    ) -> None:
        t = self.name
        self.qdot = resolve_columns(ctx, t, qdot_field, elements, field_param="qdot_field")
        n = self.qdot.width
        self.smooth = non_negative(smooth, term=t, param="smooth")
        self.torque: Columns | None = None
        self.q: Columns | None = None
        self.action: Columns | None = None
        if torque_field is not None:
            self.torque = resolve_matching(ctx, t, torque_field, self.qdot, field_param="torque_field")
            return
        self.q = resolve_matching(ctx, t, q_field, self.qdot, field_param="q_field")
        self.action = resolve_matching(ctx, t, action_field, self.qdot, field_param="action_field")
        kp_v = all_non_negative(per_element(kp, n, term=t, param="kp"), term=t, param="kp")
        st_v = all_non_negative(per_element(strength, n, term=t, param="strength"), term=t, param="strength")
        self.kp = Constant([a * b for a, b in zip(kp_v, st_v, strict=True)])
        self.kd = Constant(all_non_negative(per_element(kd, n, term=t, param="kd"), term=t, param="kd"))
        self.nominal = Constant(per_element(nominal, n, term=t, param="nominal"))
        self.action_scale = positive(action_scale, term=t, param="action_scale")
        self.limit: Constant | None = None
        if torque_limit is not None:
            lim = per_element(torque_limit, n, term=t, param="torque_limit")
            for v in lim:
                positive(v, term=t, param="torque_limit")
            self.limit = Constant(lim)

    def torques(self, traj: Trajectory) -> torch.Tensor:
        """(B, L, n): the joint torques used by the term (read or PD-modeled)."""
        if self.torque is not None:
            return self.torque.read(traj)
        assert self.q is not None and self.action is not None
        q = self.q.read(traj)
        qd = self.qdot.read(traj)
        a = self.action.read(traj)
        tau = self.kp.like(q) * (self.nominal.like(q) + self.action_scale * a - q) - self.kd.like(q) * qd
        if self.limit is not None:
            lim = self.limit.like(q)
            tau = torch.maximum(torch.minimum(tau, lim), -lim)
        return tau

    def __call__(self, traj: Trajectory) -> torch.Tensor:
        power = self.torques(traj) * self.qdot.read(traj)
        return -smooth_abs(power, self.smooth).sum(dim=(1, 2)) * traj.dt
