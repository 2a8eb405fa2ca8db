"""The frame the batched solvers over one fixed matrix share (the ADMM, the polytope QP): A's shape and
device constants built once per device."""

from __future__ import annotations

from typing import Generic, TypeVar

import numpy as np
import torch

C = TypeVar("C")


class MatrixSolver(Generic[C]):
    """A solver for a fixed (m, n) matrix ``A``; subclasses build their device constants in ``_build_const``."""

    A: np.ndarray
    _consts: dict[str, C]

    @property
    def m(self) -> int:
        return self.A.shape[0]

    @property
    def n(self) -> int:
        return self.A.shape[1]

    def _const(self, device: torch.device) -> C:
        """The constants on ``device``, built on its first use."""
        key = str(device)
        if key not in self._consts:
            self._consts[key] = self._build_const(device)
        return self._consts[key]

    def _build_const(self, device: torch.device) -> C:
        raise NotImplementedError
