"""The interface every constraint set implements."""

from __future__ import annotations

from abc import ABC, abstractmethod

import torch


class ConstraintSet(ABC):
    """A closed convex set C of (B, H, D) trajectories with a projection onto it.

    ``project`` returns the trajectory nearest in the Euclidean norm (exactly, or to the stated
    tolerance of a fast path); ``violation`` returns (B,), the largest amount by which any
    inequality or equality of the set is broken (0 inside C).
    """

    name: str = "constraint"

    @abstractmethod
    def project(self, tau: torch.Tensor) -> torch.Tensor:
        """(B, H, D) -> (B, H, D): Euclidean projection onto C. Differentiability not required."""

    @abstractmethod
    def violation(self, tau: torch.Tensor) -> torch.Tensor:
        """(B,): max violation of the set's inequalities and equalities, 0 when inside."""

    def check_feasible(self) -> None:
        """Raise DmpcError when C is empty. Called once when the task loads."""
