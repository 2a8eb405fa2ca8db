"""One plan on the controller's clock: the trajectory, the tick it was planned from, and how to read it.

A plan is an (E, H+1, D) trajectory whose row 0 starts at the state observed at control tick
``origin``. Row ``i`` belongs to tick ``origin + i``, so at tick ``t`` the plan's execution index
is ``i = t - origin`` and its action is row ``i``'s action columns. Past the end (``i > H``) the
last row's action is held.

``shifted(t)`` is the warm start for a plan made at tick ``t``: the same trajectory moved ``t -
origin`` rows earlier in time, its tail padded by repeating the last row.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from dmpc.errors import DmpcError


def shift_trajectory(traj: torch.Tensor, shift: int) -> torch.Tensor:
    """(E, H+1, D) -> (E, H+1, D): row j of the result is row min(j + shift, H) of ``traj``."""
    if traj.ndim != 3:
        raise DmpcError(f"shift_trajectory expects (E, H+1, D), got {tuple(traj.shape)}")
    if shift < 0:
        raise DmpcError(f"cannot shift a plan by a negative number of steps ({shift})")
    length = traj.shape[1]
    if shift == 0:
        return traj.clone()
    if shift >= length:
        return traj[:, -1:].expand(-1, length, -1).clone()
    pad = traj[:, -1:].expand(-1, shift, -1)
    return torch.cat([traj[:, shift:], pad], dim=1)


@dataclass
class PlanBuffer:
    """An accepted plan and the facts the runtime needs about it.

    ``trajectory`` (E, H+1, D) physical units; ``origin`` the tick of the state it was planned
    from; ``command`` (E, C) the command it was planned under (None when commands are not tracked);
    ``result`` the sampler's full PlanResult (None for the fake samplers in tests); ``cold`` whether
    it was planned from noise.
    """

    trajectory: torch.Tensor
    origin: int
    command: torch.Tensor | None = None
    result: Any = None
    cold: bool = True
    plan_id: int = 0

    @property
    def horizon(self) -> int:
        """H: the number of steps after the first one."""
        return self.trajectory.shape[1] - 1

    def index(self, tick: int) -> int:
        """Execution index at ``tick`` (may exceed H when the plan has run out)."""
        return tick - self.origin

    def row(self, tick: int) -> int:
        """The row read at ``tick``: the index, clamped to [0, H] (holds the last row past the end)."""
        return min(max(self.index(tick), 0), self.horizon)

    def action(self, tick: int, action_cols: slice | list[int]) -> torch.Tensor:
        """(E, A): the action columns of the row that belongs to ``tick``."""
        return self.trajectory[:, self.row(tick), action_cols]

    def shifted(self, tick: int) -> torch.Tensor:
        """(E, H+1, D) warm start for a plan made at ``tick``: shifted by ``tick - origin`` rows."""
        return shift_trajectory(self.trajectory, max(self.index(tick), 0))

    def kept_rows(self, tick: int) -> int:
        """How many leading rows of ``shifted(tick)`` are the plan's own (the rest repeat its last row)."""
        return max(self.horizon + 1 - max(self.index(tick), 0), 1)
