"""The ``box`` constraint: elementwise limits on a field, and rate limits across time, in closed form.

``low <= x_t <= high`` at each selected step t, per element (either bound may be left out), and,
when ``rate`` is given, ``|x_t - x_{t-1}| <= rate`` per element for every pair of consecutive steps
t-1, t that are *both* selected (all pairs t = 1..L-1 by default).

Projection (:meth:`Box.project`):

* limits only: an elementwise clamp, which *is* the Euclidean projection;
* with ``rate``: a forward sequential clamp. Step ``s_0`` (the first selected step; usually 0, the
  current state) is clamped to [low, high]; then for each later selected step t whose predecessor
  t-1 is selected, ``x_t <- clamp(x_t, max(low, x'_{t-1} - rate), min(high, x'_{t-1} + rate))``
  using the already-projected ``x'_{t-1}``; a selected step whose predecessor is not selected is
  clamped to [low, high] only. The interval is never empty (``x'_{t-1}`` lies in [low, high]), so
  the result satisfies every limit, but it is *not* the Euclidean projection: it keeps early steps
  as they are and moves later ones, and it costs L small clamps. Use the ``rate_limit`` set (or an
  :class:`~dmpc.constraints.intersection.Intersection`, which treats a box's rate rows exactly) when
  the nearest trajectory matters.

Note that the sampler re-imposes the measured state at step 0 after projecting, so when the current
state is outside the box, ``x_1`` may end up more than ``rate`` away from it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch

from dmpc.constraints.base import require_finite
from dmpc.constraints.expressible import ExpressibleSet
from dmpc.constraints.fast_projection import RowBlock, difference_rows
from dmpc.constraints.selection import Selection, select
from dmpc.errors import DmpcError
from dmpc.registry import BuildContext, register_constraint

if TYPE_CHECKING:
    import cvxpy as cp

    from dmpc.constraints.cvx_projection import CvxGrid


class Box(ExpressibleSet):
    """Elementwise limits ``low <= x_t <= high`` (+-inf where absent) and optional rate limits."""

    def __init__(self, sel: Selection, low: np.ndarray, high: np.ndarray, rate: np.ndarray | None) -> None:
        super().__init__(sel, "fast")
        self.low, self.high, self.rate = low, high, rate
        steps = set(sel.steps)
        self.pair_steps = tuple(t for t in sel.steps if t - 1 in steps) if rate is not None else ()
        self.limited = np.flatnonzero(np.isfinite(low) | np.isfinite(high))  # elements with a limit

    @property
    def exact(self) -> bool:
        """True when :meth:`project` is the Euclidean projection (no rate limit)."""
        return self.rate is None

    def project(self, tau: torch.Tensor) -> torch.Tensor:
        """Closed form: clamp (Euclidean), or the forward sequential clamp when ``rate`` is set."""
        self.sel.check_tau(tau)
        require_finite(tau, self.name)
        return self.project_recordable(tau)

    @property
    def recordable(self) -> bool:
        return True

    def project_recordable(self, tau: torch.Tensor) -> torch.Tensor:
        """The clamps of :meth:`project` without its NaN check (a fixed sequence of operations)."""
        with torch.no_grad():
            x = self._cols(tau.detach())
            lo, hi = self._bounds(x)
            out = torch.clamp(x, lo, hi)
            if self.rate is not None and self.pair_steps:
                r = torch.as_tensor(self.rate, dtype=x.dtype, device=x.device)
                steps = self.sel.steps
                for i in range(1, len(steps)):
                    if steps[i] - 1 != steps[i - 1]:
                        continue
                    prev = out[:, i - 1]
                    out[:, i] = torch.clamp(x[:, i], torch.maximum(lo, prev - r), torch.minimum(hi, prev + r))
            return self._put(tau, out)

    def project_fast(self, tau: torch.Tensor) -> torch.Tensor:
        return self.project(tau)

    def _bounds(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(low, high) as tensors of x's dtype and device, made once per dtype and device (not per call)."""
        cache: dict[tuple[torch.dtype, torch.device], tuple[torch.Tensor, torch.Tensor]] = self.__dict__.setdefault(
            "_bounds_cache", {})
        key = (x.dtype, x.device)
        if key not in cache:
            cache[key] = (torch.as_tensor(self.low, dtype=x.dtype, device=x.device),
                          torch.as_tensor(self.high, dtype=x.dtype, device=x.device))
        return cache[key]

    def blocks(self) -> list[RowBlock]:
        out = []
        S = len(self.sel.steps)
        j = self.limited
        if j.size:
            cols = np.asarray(self.sel.cols, dtype=np.int64)[j]
            n = S * j.size
            out.append(RowBlock(n_rows=n, row=np.arange(n), step=np.repeat(np.asarray(self.sel.steps), j.size),
                                col=np.tile(cols, S), val=np.ones(n),
                                lo=np.tile(self.low[j], S), hi=np.tile(self.high[j], S)))
        if self.rate is not None and self.pair_steps:
            row, step, col, val = difference_rows(self.sel.cols, self.pair_steps)
            r = np.tile(self.rate, len(self.pair_steps))
            out.append(RowBlock(n_rows=r.size, row=row, step=step, col=col, val=val, lo=-r, hi=r.copy()))
        return out

    def cvxpy_constraints(self, Z: cp.Expression, grid: CvxGrid) -> list[cp.Constraint]:
        cons: list[cp.Constraint] = []
        X = grid.take(Z, self.sel.steps, self.sel.cols)
        lo_j = np.flatnonzero(np.isfinite(self.low))
        hi_j = np.flatnonzero(np.isfinite(self.high))
        if lo_j.size:
            cons.append((X if lo_j.size == self.sel.width else X[:, lo_j]) >= self.low[lo_j][None, :])
        if hi_j.size:
            cons.append((X if hi_j.size == self.sel.width else X[:, hi_j]) <= self.high[hi_j][None, :])
        if self.rate is not None and self.pair_steps:
            prev = tuple(t - 1 for t in self.pair_steps)
            diff = grid.take(Z, self.pair_steps, self.sel.cols) - grid.take(Z, prev, self.sel.cols)
            cons += [diff <= self.rate[None, :], diff >= -self.rate[None, :]]
        return cons

    def violation(self, tau: torch.Tensor) -> torch.Tensor:
        x = self._cols(tau)
        lo, hi = self._bounds(x)
        v = torch.maximum(lo - x, x - hi).clamp_min(0.0).flatten(1).amax(-1)
        if self.rate is not None and self.pair_steps:
            xc = tau[..., list(self.sel.cols)]
            prev = [t - 1 for t in self.pair_steps]
            diff = (xc[:, list(self.pair_steps)] - xc[:, prev]).abs()
            r = torch.as_tensor(self.rate, dtype=x.dtype, device=x.device)
            v = torch.maximum(v, (diff - r).clamp_min(0.0).flatten(1).amax(-1))
        return v

    def check_feasible(self) -> None:
        """Never empty: low <= high and rate >= 0 are checked at build time (constant trajectories fit)."""


@register_constraint("box")
def box(ctx: BuildContext, *, field: str, elements: list[str | int] | None = None,
        low: float | list[float] | None = None, high: float | list[float] | None = None,
        rate: float | list[float] | None = None, steps: list[int] | None = None) -> Box:
    """Elementwise limits low <= x <= high and rate limits |x_t - x_{t-1}| <= rate, projected in closed form."""
    sel = select(ctx, "box", field, elements, steps)
    if low is None and high is None and rate is None:
        raise sel.fail("give at least one of low, high, rate")
    lo = sel.per_element("low", low, allow_inf=True)
    hi = sel.per_element("high", high, allow_inf=True)
    lo = np.full(sel.width, -np.inf) if lo is None else lo
    hi = np.full(sel.width, np.inf) if hi is None else hi
    for param, arr, bad in (("low", lo, np.inf), ("high", hi, -np.inf)):
        if (arr == bad).any():
            j = int(np.flatnonzero(arr == bad)[0])
            raise sel.fail(f"{param} is {arr[j]} at element {sel.names[j]}; the set would be empty")
    if (lo > hi).any():
        j = int(np.flatnonzero(lo > hi)[0])
        raise sel.fail(f"low > high at element {sel.names[j]} (low {lo[j]:g}, high {hi[j]:g})")
    r = sel.per_element("rate", rate)
    if r is not None and (r < 0).any():
        j = int(np.flatnonzero(r < 0)[0])
        raise DmpcError(f"{sel.label}: rate must be >= 0, got {r[j]:g} at element {sel.names[j]}")
    return Box(sel, lo, hi, r)
