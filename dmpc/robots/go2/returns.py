"""The Go2's finetuning return: the env's own per-step reward, computed from executed rows.

    r_t = return_lin * exp(-||v_xy,t - c_xy,t||^2 / return_sigma)
        + return_yaw * exp(-(w_z,t - c_yaw,t)^2 / return_sigma) + return_alive

(v: ``base_lin_vel``, w: ``base_ang_vel``, c: ``command`` state columns); with the finetune defaults
it is the Go2 env's reward. ``dmpc finetune`` averages r_t over each window and subtracts the fall
penalty.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from dmpc.errors import DmpcError
from dmpc.layout import Layout


@dataclass(frozen=True)
class TrackingReturn:
    """Per-step velocity-tracking return of executed rows (see the module docstring)."""

    lin: float = 1.0
    yaw: float = 0.5
    alive: float = 0.2
    sigma: float = 0.25
    lin_vel_field: str = "base_lin_vel"
    ang_vel_field: str = "base_ang_vel"
    command_field: str = "command"

    def __call__(self, rows: torch.Tensor, layout: Layout) -> torch.Tensor:
        """(R, W) executed rows -> (R,) per-step return r_t."""
        try:
            v = rows[:, layout.index(self.lin_vel_field, [0, 1])]
            w = rows[:, layout.index(self.ang_vel_field, [2])][:, 0]
            c = rows[:, layout.index(self.command_field, [0, 1, 2])]
        except DmpcError as exc:
            raise DmpcError(f"realized return: {exc} (it reads the fields {self.lin_vel_field}, "
                            f"{self.ang_vel_field}, {self.command_field})") from None
        e_xy = ((v - c[:, :2]) ** 2).sum(-1)
        e_yaw = (w - c[:, 2]) ** 2
        return (self.lin * torch.exp(-e_xy / self.sigma) + self.yaw * torch.exp(-e_yaw / self.sigma)
                + self.alive)


def tracking_return(cfg: Any) -> TrackingReturn:
    """The return of a finetune config's ``return_lin``, ``return_yaw``, ``return_alive``, ``return_sigma``."""
    return TrackingReturn(cfg.return_lin, cfg.return_yaw, cfg.return_alive, cfg.return_sigma)
