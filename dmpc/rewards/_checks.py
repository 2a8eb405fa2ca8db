"""Load-time checks shared by the built-in reward terms.

Convention for a term that reads a layout field
-----------------------------------------------
Such a term is a class registered with ``@register_reward("name")``::

    @register_reward("my_term_l2")
    class MyTermL2:
        '''Rewards ...; returns (B,).'''

        def __init__(self, ctx: BuildContext, *, field: str = "q", elements: list[str | int] | None = None,
                     target: float | list[float] = 0.0) -> None:
            self.x = resolve_columns(ctx, "my_term_l2", field, elements)
            self.target = Constant(per_element(target, self.x.width, term="my_term_l2", param="target"))

        def __call__(self, traj: Trajectory) -> torch.Tensor:
            x = self.x.read(traj)                      # (B, L, w)
            return -((x - self.target.like(x)) ** 2).sum(-1).mean(-1)

Everything that can be wrong with the parameters (unknown field, unknown element, a list whose
length does not match the selected elements, a non-positive scale) is checked in ``__init__`` with
the helpers below, which raise :class:`~dmpc.errors.DmpcError` with a one-line message that starts
``"<term>.<param>: "``. ``registry.bind`` calls ``__init__`` when the task loads, so a bad name is
refused there rather than at the first plan. ``__call__`` then only does tensor work.

Constants (targets, gains, limits) are kept as Python floats and materialized on the trajectory's
device and dtype on first use (:class:`Constant`), so terms never hard-code a device.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from dmpc.errors import DmpcError
from dmpc.layout import Layout, Trajectory
from dmpc.registry import BuildContext

ElementSpec = Sequence[str | int] | None


def _prefix(term: str, param: str) -> str:
    return f"{term}.{param}"


class Columns:
    """Resolved columns of one field (or of some of its elements); reads them from a trajectory.

    ``width`` is the number of selected columns; ``names`` are their element names (or their
    positions as strings when the field declares none).
    """

    def __init__(self, layout: Layout, field: str, elements: list[str | int] | None, cols: list[int]) -> None:
        self.layout = layout
        self.field = field
        self.elements = elements
        self.cols = cols
        self.width = len(cols)
        f = layout.field(field)
        start = layout.slice(field).start
        self.positions = [c - start for c in cols]
        self.names: tuple[str, ...] = tuple(
            f.elements[p] if f.elements is not None else str(p) for p in self.positions
        )
        contiguous = all(b == a + 1 for a, b in zip(cols, cols[1:], strict=False))
        self._slice: slice | None = slice(cols[0], cols[-1] + 1) if contiguous else None
        self._index: dict[torch.device, torch.Tensor] = {}

    def read(self, traj: Trajectory) -> torch.Tensor:
        """(B, L, width): the selected columns of ``traj`` (a view when they are contiguous)."""
        if traj.layout is not self.layout and traj.layout != self.layout:
            # A trajectory with another layout: resolve by name again (raises DmpcError if missing).
            return traj.get(self.field, self.elements)
        data = traj.data
        if self._slice is not None:
            return data[..., self._slice]
        idx = self._index.get(data.device)
        if idx is None:
            idx = torch.tensor(self.cols, dtype=torch.long, device=data.device)
            self._index[data.device] = idx
        return data.index_select(-1, idx)


def resolve_columns(
    ctx: BuildContext,
    term: str,
    field: str,
    elements: ElementSpec,
    *,
    field_param: str = "field",
    elements_param: str = "elements",
) -> Columns:
    """Resolve ``field`` / ``elements`` against ``ctx.layout``; DmpcError naming the parameter otherwise."""
    layout: Layout = ctx.layout
    try:
        layout.field(field)
    except DmpcError as exc:
        raise DmpcError(f"{_prefix(term, field_param)}: {exc}") from None
    elems = None if elements is None else list(elements)
    if elems is not None:
        if not elems:
            raise DmpcError(f"{_prefix(term, elements_param)}: empty list; leave it out to select the whole field")
        if len(set(elems)) != len(elems):
            raise DmpcError(f"{_prefix(term, elements_param)}: repeated elements {elems}")
    try:
        cols = layout.index(field, elems)
    except DmpcError as exc:
        raise DmpcError(f"{_prefix(term, elements_param)}: {exc}") from None
    return Columns(layout, field, elems, cols)


def resolve_matching(ctx: BuildContext, term: str, field: str, ref: Columns, *, field_param: str) -> Columns:
    """Columns of ``field`` that correspond element-by-element to ``ref`` (e.g. the actions of the chosen joints).

    Elements are matched by name when ``field`` declares element names, else by position inside
    ``ref``'s field, which then must have the same width as ``field``.
    """
    layout: Layout = ctx.layout
    try:
        f = layout.field(field)
    except DmpcError as exc:
        raise DmpcError(f"{_prefix(term, field_param)}: {exc}") from None
    ref_field = layout.field(ref.field)
    by_name = f.elements is not None and ref_field.elements is not None
    if by_name:
        missing = [n for n in ref.names if n not in f.elements]  # type: ignore[operator]
        if missing and ref.elements is not None:
            raise DmpcError(f"{_prefix(term, field_param)}: field '{field}' has no element(s) {missing} "
                            f"selected in '{ref.field}'")
        if not missing:
            return Columns(layout, field, list(ref.names), layout.index(field, list(ref.names)))
    if f.width != ref_field.width:
        raise DmpcError(f"{_prefix(term, field_param)}: field '{field}' (width {f.width}) does not match "
                        f"field '{ref.field}' (width {ref_field.width}) element for element")
    return Columns(layout, field, list(ref.positions), layout.index(field, list(ref.positions)))


def per_element(
    value: float | Sequence[float],
    n: int,
    *,
    term: str,
    param: str,
    finite: bool = True,
) -> list[float]:
    """Broadcast a scalar to ``n`` values or check a list has exactly ``n``; DmpcError otherwise."""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        values = [float(value)] * n
    else:
        values = [float(v) for v in value]
        if len(values) != n:
            raise DmpcError(f"{_prefix(term, param)}: {len(values)} value(s) given for {n} selected element(s); "
                            f"give one per element or a single number")
    if finite and not all(math.isfinite(v) for v in values):
        raise DmpcError(f"{_prefix(term, param)}: values must be finite, got {values}")
    if any(math.isnan(v) for v in values):
        raise DmpcError(f"{_prefix(term, param)}: NaN is not allowed")
    return values


def positive(value: float, *, term: str, param: str) -> float:
    """Check ``value`` > 0 and finite."""
    if not (math.isfinite(value) and value > 0):
        raise DmpcError(f"{_prefix(term, param)}: must be a positive number, got {value}")
    return float(value)


def non_negative(value: float, *, term: str, param: str) -> float:
    """Check ``value`` >= 0 and finite."""
    if not (math.isfinite(value) and value >= 0):
        raise DmpcError(f"{_prefix(term, param)}: must be a non-negative number, got {value}")
    return float(value)


def all_non_negative(values: Sequence[float], *, term: str, param: str) -> list[float]:
    """Check every value >= 0 (finite values were already checked by :func:`per_element`)."""
    if any(v < 0 for v in values):
        raise DmpcError(f"{_prefix(term, param)}: must be non-negative, got {list(values)}")
    return list(values)


class Constant:
    """A per-element constant kept as floats; ``like(x)`` gives it on ``x``'s device and dtype (cached)."""

    def __init__(self, values: Sequence[float]) -> None:
        self.values = [float(v) for v in values]
        self._cache: dict[tuple[torch.device, torch.dtype], torch.Tensor] = {}

    def like(self, x: torch.Tensor) -> torch.Tensor:
        key = (x.device, x.dtype)
        t = self._cache.get(key)
        if t is None:
            t = torch.tensor(self.values, dtype=x.dtype, device=x.device)
            self._cache[key] = t
        return t


def smooth_abs(x: torch.Tensor, eps: float) -> torch.Tensor:
    """|x| when ``eps`` is 0, else sqrt(x^2 + eps^2): differentiable at 0, within ``eps`` of |x|."""
    if eps > 0:
        return torch.sqrt(x * x + eps * eps)
    return x.abs()
