"""Reward terms of the example plugin package."""

from __future__ import annotations

import torch

from dmpc import Trajectory, register_reward


@register_reward("action_magnitude_l2")
def action_magnitude_l2(traj: Trajectory, *, field: str = "action", scale: float = 1.0) -> torch.Tensor:
    """Rewards small actions, -scale * mean_t ||a_t||^2; returns (B,)."""
    return -scale * traj.get(field).square().sum(-1).mean(-1)
