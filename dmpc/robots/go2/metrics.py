"""What ``dmpc run`` measures on the Go2 besides stability and rewards, and its ``steps.csv`` columns.

Over every executed env step of a run (all episodes):

- ``velocity_error`` E_v = mean_t ||v_xy - c_xy|| / ||c_xy|| over the steps whose planar command is
  non-zero (v: ``base_lin_vel`` in the body frame, c: the command);
- ``energy_per_meter`` = sum_t mech_power dt / horizontal distance travelled (J/m);
- ``mean_power`` (W) and ``distance`` (m, horizontal path length of the trunk);
- ``tracking_lin_exp`` = mean_t exp(-||v_xy - c_xy||^2 / 0.25) and ``tracking_yaw_exp`` = mean_t
  exp(-(w_z - c_yaw)^2 / 0.25): the exponential tracking measures of the paper's Table I protocol (the
  legged_gym family's tracking rewards, sigma 0.25), 1 when tracking is perfect.
"""

from __future__ import annotations

from typing import Any

import numpy as np


class Go2Metrics:
    """Accumulates the Go2's summary measures over a run; :meth:`step` also gives the CSV values."""

    columns = ("vx", "vy", "vz", "yaw_rate", "cmd_vx", "cmd_vy", "cmd_yaw", "base_height", "mech_power", "base_x",
               "base_y")
    labels = {"velocity_error": ("velocity error E_v", ".1%"), "energy_per_meter": ("energy per meter (J/m)", ".1f"),
              "mean_power": ("mean mechanical power (W)", ".1f"), "distance": ("distance travelled (m)", ".1f"),
              "tracking_lin_exp": ("tracking exp(-|v - c|^2 / 0.25), planar", ".4f"),
              "tracking_yaw_exp": ("tracking exp(-(w - c)^2 / 0.25), yaw", ".4f")}
    sigma = 0.25

    def __init__(self, dt: float) -> None:
        self.dt = float(dt)
        self.vel_err: list[float] = []
        self.power: list[float] = []
        self.energy = 0.0
        self.distance = 0.0
        self.positions: dict[int, np.ndarray] = {}
        self.track_lin: list[float] = []
        self.track_yaw: list[float] = []

    def start(self, key: int, info: dict[str, Any]) -> None:
        """Env episode ``key`` starts from the reset ``info``."""
        self.positions[key] = np.asarray(info["base_pos"][:2], dtype=np.float64)

    def step(self, key: int, info: dict[str, Any]) -> list[Any]:
        """Account one step of episode ``key``; returns the values of :attr:`columns`."""
        v, c = np.asarray(info["base_lin_vel"]), np.asarray(info["command"])
        cmd_norm = float(np.linalg.norm(c[:2]))
        if cmd_norm > 1e-6:
            self.vel_err.append(float(np.linalg.norm(v[:2] - c[:2]) / cmd_norm))
        self.track_lin.append(float(np.exp(-float(np.sum((v[:2] - c[:2]) ** 2)) / self.sigma)))
        w = np.asarray(info["base_ang_vel"])
        self.track_yaw.append(float(np.exp(-float((w[2] - c[2]) ** 2) / self.sigma)))
        power = float(info["mech_power"])
        self.power.append(power)
        self.energy += power * self.dt
        pos = np.asarray(info["base_pos"][:2], dtype=np.float64)
        self.distance += float(np.linalg.norm(pos - self.positions[key]))
        self.positions[key] = pos
        return [*np.round(v, 4), round(float(w[2]), 4), *np.round(c, 4), round(float(info["base_height"]), 4),
                round(power, 3), round(float(pos[0]), 4), round(float(pos[1]), 4)]

    def summary(self) -> dict[str, float | None]:
        return {
            "velocity_error": float(np.mean(self.vel_err)) if self.vel_err else None,
            "energy_per_meter": self.energy / self.distance if self.distance > 1e-3 else None,
            "mean_power": float(np.mean(self.power)) if self.power else 0.0,
            "distance": self.distance,
            "tracking_lin_exp": float(np.mean(self.track_lin)) if self.track_lin else None,
            "tracking_yaw_exp": float(np.mean(self.track_yaw)) if self.track_yaw else None,
        }
