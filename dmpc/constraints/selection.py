"""What a constraint reads: its field, elements and time steps resolved against the layout.

Every built-in constraint names a field (``"q"``), optionally some of its elements
(``["RL_calf", "RR_calf"]``) and optionally the time steps it applies to. :func:`select` turns
those names into column indices of the (B, L, D) trajectory and checks them at build time;
:meth:`Selection.per_element` turns a scalar-or-list parameter into one value per element.
Errors are :class:`DmpcError` messages that start with the constraint's label, e.g.
``box 'q': low > high at element RL_calf``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from dmpc.errors import DmpcError
from dmpc.registry import BuildContext


@dataclass(frozen=True)
class Selection:
    """Columns and time steps of a (B, L, D) trajectory that one constraint reads."""

    label: str  # "<kind> '<field>'", the prefix of every message about this constraint
    cols: tuple[int, ...]  # columns of the per-step vector, in the order the elements were given
    names: tuple[str, ...]  # the elements' names (or positions), for messages
    steps: tuple[int, ...]  # sorted, distinct time steps in [0, length)
    length: int  # L, the rows of a trajectory (planner.horizon + 1)
    dim: int  # D

    @property
    def width(self) -> int:
        """k, the number of selected elements."""
        return len(self.cols)

    def fail(self, message: str) -> DmpcError:
        return DmpcError(f"{self.label}: {message}")

    def per_element(self, param: str, value: float | Sequence[float] | None, *,
                    allow_inf: bool = False) -> np.ndarray | None:
        """(k,) float64: ``value`` given once for all elements or once per element; None stays None."""
        if value is None:
            return None
        if isinstance(value, (int, float)):
            arr = np.full(self.width, float(value))
        else:
            arr = np.asarray(list(value), dtype=np.float64)
            if arr.ndim != 1 or arr.size != self.width:
                raise self.fail(f"{param} has {arr.size} values for {self.width} elements "
                                f"({', '.join(self.names)}); give one number or one per element")
        self.check_finite(param, arr, allow_inf=allow_inf)
        return arr

    def check_finite(self, param: str, arr: np.ndarray, *, allow_inf: bool = False) -> None:
        bad = np.isnan(arr) if allow_inf else ~np.isfinite(arr)
        if bad.any():
            raise self.fail(f"{param} must be finite numbers, got {arr[bad][0]}")

    def check_tau(self, tau: torch.Tensor) -> None:
        """A programming error (not a user one) when the tensor does not fit the layout and length."""
        if tau.ndim != 3 or tau.shape[1] != self.length or tau.shape[2] != self.dim:
            raise ValueError(f"{self.label}: expected a (B, {self.length}, {self.dim}) trajectory, "
                             f"got {tuple(tau.shape)}")


def select(ctx: BuildContext, kind: str, field: str, elements: Sequence[str | int] | None,
           steps: Sequence[int] | None, *, first_step: int = 0) -> Selection:
    """Resolve ``field``/``elements``/``steps`` for a constraint of ``kind``; DmpcError on bad names.

    ``steps`` may hold negative entries counted from the end (-1 is the last step); None means
    ``first_step .. L-1``, except that on a *state* field it starts at ``first_step + 1``: step 0
    holds the measured current state, which the sampler re-imposes after every projection, so a
    limit there could neither be met nor changed by planning (give ``steps`` to include it anyway).
    """
    label = f"{kind} '{field}'"
    layout = ctx.layout
    length = int(ctx.length)
    if length < 1:
        raise DmpcError(f"{label}: trajectories must have at least 1 row, got {length}")
    try:
        cols = layout.index(field, None if elements is None else list(elements))
        fdef = layout.field(field)
    except DmpcError as exc:
        raise DmpcError(f"{label}: {exc}") from None
    if elements is not None and len(elements) == 0:
        raise DmpcError(f"{label}: elements is empty; leave it out to select the whole field")
    if len(set(cols)) != len(cols):
        raise DmpcError(f"{label}: elements lists an element twice")
    offset = layout.slice(field).start
    names = tuple(fdef.elements[c - offset] if fdef.elements is not None else str(c - offset) for c in cols)
    if steps is None:
        start = first_step + 1 if fdef.kind == "state" and length > first_step + 1 else first_step
        resolved = list(range(start, length))
    else:
        if len(steps) == 0:
            raise DmpcError(f"{label}: steps is empty; leave it out to apply the constraint at every step")
        resolved = []
        for s in steps:
            t = int(s) + length if s < 0 else int(s)
            if not first_step <= t < length:
                lo = first_step - length
                raise DmpcError(f"{label}: steps entry {s} is out of range for trajectories of {length} rows "
                                f"(valid: {first_step}..{length - 1}, or {lo}..-1 from the end)")
            resolved.append(t)
        if len(set(resolved)) != len(resolved):
            raise DmpcError(f"{label}: steps lists a time step twice")
    return Selection(label=label, cols=tuple(cols), names=names, steps=tuple(sorted(resolved)),
                     length=length, dim=int(layout.dim))


def check_matrix(sel: Selection, A: Sequence[Sequence[float]], b: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """Validate ``A`` (rows x k) and ``b`` (rows,) given as nested lists; returns float64 arrays."""
    rows = [list(r) for r in A]
    if not rows:
        raise sel.fail("A has no rows")
    for i, r in enumerate(rows):
        if len(r) != sel.width:
            raise sel.fail(f"row {i} of A has {len(r)} entries for {sel.width} elements ({', '.join(sel.names)})")
    A_arr = np.asarray(rows, dtype=np.float64)
    b_arr = np.asarray(list(b), dtype=np.float64)
    if b_arr.shape != (A_arr.shape[0],):
        raise sel.fail(f"b has {b_arr.size} entries for {A_arr.shape[0]} rows of A")
    sel.check_finite("A", A_arr)
    sel.check_finite("b", b_arr)
    norms = np.linalg.norm(A_arr, axis=1)
    zero = np.flatnonzero(norms == 0.0)
    if zero.size:
        raise sel.fail(f"row {zero[0]} of A is all zeros")
    return A_arr, b_arr

