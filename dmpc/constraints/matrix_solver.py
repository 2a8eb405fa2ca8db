"""The frame the batched solvers over one fixed matrix share (the ADMM, the polytope QP): A's shape and
device constants built once per device."""

from __future__ import annotations

from typing import Generic, TypeVar

import numpy as np
import torch

C = TypeVar("C")


class MatrixSolver(Generic[C]):
    """A solver for a fixed (m, n) matrix ``A``; subclasses build their device constants in ``_build_const``."""

    A: np.ndarray  # (m, n) float64
    m: int  # rows of A: one per constraint
    n: int  # columns of A: the point's dimension
    _consts: dict[str, C]

    def _set_matrix(self, A: np.ndarray) -> None:
        """Store ``A`` as a contiguous float64 (m, n) array and its shape as ``m``, ``n``."""
        self.A = np.ascontiguousarray(A, dtype=np.float64)
        if self.A.ndim != 2:
            raise ValueError(f"A must be (m, n); got shape {self.A.shape}")
        self.m, self.n = self.A.shape

    def _const(self, device: torch.device) -> C:
        """The constants on ``device``, built on its first use."""
        key = str(device)
        if key not in self._consts:
            self._consts[key] = self._build_const(device)
        return self._consts[key]

    def _build_const(self, device: torch.device) -> C:
        raise NotImplementedError
