"""An example reward plugin kept outside the package: a task loads it with

    plugins: [examples/plugins/foot_spread.py]

It registers one term, `hip_spread_l2`, that rewards hip abduction angles near a target spread.
"""

from __future__ import annotations

import torch

from dmpc import BuildContext, DmpcError, Trajectory, register_reward


@register_reward("hip_spread_l2")
class HipSpreadL2:
    """Rewards hip abduction near +-spread (left legs out positive, right legs negative); returns (B,)."""

    def __init__(self, ctx: BuildContext, *, spread: float = 0.15, field: str = "q",
                 left: list[str] = ["FL_hip", "RL_hip"], right: list[str] = ["FR_hip", "RR_hip"]) -> None:  # noqa: B006
        if spread < 0:
            raise DmpcError(f"hip_spread_l2: spread must be >= 0, got {spread}")
        self.left = ctx.layout.index(field, left)
        self.right = ctx.layout.index(field, right)
        self.spread = spread

    def __call__(self, traj: Trajectory) -> torch.Tensor:
        x = traj.data
        err = (x[..., self.left] - self.spread).square().sum(-1) + (x[..., self.right] + self.spread).square().sum(-1)
        return -err.mean(-1)
