"""Exact Euclidean projection onto a chain: bounded steps between consecutive entries, optionally bounds.

For a batch of sequences ``y`` (..., n) it returns the nearest ``x`` (in the Euclidean norm) with

    lower_t <= x_t - x_{t-1} <= upper_t      for t = 1 .. n-1
    low_t   <= x_t           <= high_t       for t = 0 .. n-1   (optional)

where any bound may be infinite. A ``rate_limit`` asks exactly this of each selected element across
time, and a ``box`` with ``rate`` (or a box and a rate limit on the same element) asks both.

Method: dynamic programming over t, exact (to round-off) after n steps, with no iteration and no
tolerance. The cost-to-come ``f_t(x)``, the least ``1/2 sum_{s <= t} (x_s - y_s)^2`` over x_0..x_{t-1}
with x_t = x, is convex and piecewise quadratic; its derivative ``g_t`` is nondecreasing and piecewise
linear (with upward jumps where a bound cuts it off). ``g_t`` is stored as breakpoints (position,
value; without entry bounds also the slope of the piece to the left) in no particular order:
because g_t is monotone, the largest negative value and the smallest nonnegative one are the two
breakpoints around its zero. One step:

1. ``x*_t``: the zero of g_t (linear interpolation between those two), clamped to the domain of f_t,
   which the bounds make an interval ``[dlo_t, dhi_t]`` computed once per set;
2. ``f_{t+1}(x) = 1/2 (x - y_{t+1})^2 + min {f_t(x') : lower_{t+1} <= x - x' <= upper_{t+1}}``: the
   inner minimum moves the part of g_t left of x*_t right by ``lower``, the part right of it by
   ``upper``, and is flat (zero) in between, so breakpoints shift by lower or upper and two new ones
   (four when clamped: the jump on each side) mark the flat piece; then the quadratic adds
   ``x - y_{t+1}`` to every value.

Backward: ``x_{n-1} = x*_{n-1}`` and ``x_{t-1} = clamp(x*_{t-1}, x_t - upper_t, x_t - lower_t)``.
Every step is a fixed handful of batched tensor operations over all sequences at once (no loop over
the batch); the sequential recursion over the n steps is the algorithm. It costs O(n^2) per sequence
(the breakpoint list grows by 2 or 4 per step), works on any device and computes in float64.

Speed. On the CPU, :class:`ChainEngine` runs the same programme chain by chain as loops compiled by
numba (:mod:`dmpc.constraints.chain_kernel`): a rate limit at B = 16 on the Go2 action (192 chains
of 12) takes ~0.15 ms there against ~0.65 ms for the batched operators below, whose cost is their
count (~200) times the per-operator overhead. On other devices (and without numba) the batched
programme runs; it has no branch on values, so each of its two variants is replayed as a
``torch.jit.trace`` (the same operators without Python between them: the same output bit for bit)
once an argument signature (shapes, dtype, device) is hot, as the sampler's every-step projection
makes it (:mod:`dmpc.constraints.replay`); one-off shapes stay eager.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from dmpc.constraints import jit
from dmpc.constraints.replay import replay


def chain_domain(lower: np.ndarray, upper: np.ndarray, low: np.ndarray, high: np.ndarray) -> tuple[np.ndarray, ...]:
    """The domain ``[dlo_t, dhi_t]`` of each step's cost-to-come: the values x_t that some x_0..x_{t-1} allow.

    Arrays are (..., n-1) for the step bounds and (..., n) for the entry bounds; returns (dlo, dhi), (..., n).
    An empty interval anywhere means the chain set is empty.
    """
    n = low.shape[-1]
    dlo = np.empty(np.broadcast_shapes(low.shape, lower.shape[:-1] + (n,)))
    dhi = np.empty_like(dlo)
    dlo[..., 0], dhi[..., 0] = low[..., 0], high[..., 0]
    for t in range(1, n):  # build time, not per projection
        dlo[..., t] = np.maximum(low[..., t], dlo[..., t - 1] + lower[..., t - 1])
        dhi[..., t] = np.minimum(high[..., t], dhi[..., t - 1] + upper[..., t - 1])
    return dlo, dhi


def project_chain(y: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor,
                  dlo: torch.Tensor | None = None, dhi: torch.Tensor | None = None,
                  bound_scale: torch.Tensor | None = None) -> torch.Tensor:
    """(..., n) float64 -> (..., n): the exact projection onto the chain set (see the module docstring).

    ``lower``/``upper`` broadcast to (..., n-1). With entry bounds, pass their :func:`chain_domain`
    ``dlo``/``dhi`` (broadcast to (..., n)) and ``bound_scale`` (broadcast to (..., 1)), the largest
    finite ``|low|``, ``|high|``; without, leave all three None.

    With entry bounds, the step bounds alone are projected first: where that projection already
    meets the entry bounds it is the answer (the set only shrank), and only the other sequences run
    the programme with bounds, which costs about twice as much per step.
    """
    n = y.shape[-1]
    box = dlo is not None
    if n == 1:
        return torch.clamp(y, dlo, dhi) if box else y.clone()
    x = replay(_dp_steps, y, lower, upper)
    if box:
        assert dhi is not None and bound_scale is not None
        off = ((x < dlo) | (x > dhi)).any(-1)
        if bool(off.all()) and off.shape == y.shape[:-1]:  # every sequence: the full batch, a hot signature
            x = replay(_dp_box, y, lower, upper, dlo, dhi, bound_scale)
        elif bool(off.any()):
            shape = torch.broadcast_shapes(y.shape[:-1], lower.shape[:-1], dlo.shape[:-1], bound_scale.shape[:-1])

            def flat(a: torch.Tensor) -> torch.Tensor:
                return a.expand(shape + a.shape[-1:]).reshape(-1, a.shape[-1])

            rows = off.expand(shape).reshape(-1).nonzero().squeeze(-1)
            sub = _dp_box(*(flat(a)[rows] for a in (y, lower, upper, dlo, dhi, bound_scale)))
            x = flat(x).index_copy(0, rows, sub).reshape(shape + (n,))
    # a sequence that already meets every bound is its own projection: return it bit for bit
    d = y[..., 1:] - y[..., :-1]
    inside = ((d >= lower) & (d <= upper)).all(-1, keepdim=True)
    if box:
        inside &= ((y >= dlo) & (y <= dhi)).all(-1, keepdim=True)
    return torch.where(inside, y, x)


def _finite_bounds(y: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor,
                   bound_scale: torch.Tensor | None) -> tuple[torch.Tensor, ...]:
    """(lo, up, W): finite step bounds and the sentinels' distance, for (..., n) points y.

    The projection lies in [-K, K] (K = max |y| and the largest finite entry bound): clamping to
    it keeps every constraint and moves no entry away from y. So a step bound beyond +-(2K + 1)
    never binds and stands in for an infinite one, and no zero of any g_t lies beyond +-W.
    """
    K = y.abs().amax(-1, keepdim=True)
    if bound_scale is not None:
        K = torch.maximum(K, bound_scale)
    R = 2.0 * K + 1.0
    lo = torch.maximum(lower, -R)
    up = torch.minimum(upper, R)
    return lo, up, 2.0 * (K + (lo.abs() + up.abs()).sum(-1, keepdim=True) + 1.0)


def _backward(xs: list[torch.Tensor], lo: list[torch.Tensor], up: list[torch.Tensor]) -> torch.Tensor:
    """x_{n-1} = x*_{n-1}; x_{t-1} = clamp(x*_{t-1}, x_t - upper_t, x_t - lower_t) (per-step columns)."""
    out = [xs[-1]]
    for t in range(len(xs) - 1, 0, -1):
        out.append(torch.clamp(xs[t - 1], out[-1] - up[t - 1], out[-1] - lo[t - 1]))
    out.reverse()
    return torch.cat(out, -1)


def _dp_steps(y: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor) -> torch.Tensor:
    """The programme with step bounds only (n >= 2): g_t is continuous, two breakpoints per step.

    Each breakpoint also keeps the slope of the piece to its left, so one neighbour finds the zero:
    ``x* = b - v / s`` at the breakpoint with the smallest nonnegative value, where ``1 / v`` is
    largest (unused slots hold +inf, and 1 / inf = 0). A breakpoint within round-off of x* (value at
    most ``tie``) goes left with the left part, onto x* + lower where the new breakpoint has its slope:
    left on the right, it would sit on the new flat piece's end with another piece's slope.
    """
    n = y.shape[-1]
    inf = torch.inf
    lo, up, W = _finite_bounds(y, lower, upper, None)
    shape = torch.broadcast_shapes(y.shape[:-1], lo.shape[:-1])
    P = 2 + 2 * (n - 1)
    tie = 1e-12 * P * W  # values are sums of at most P terms of size at most W
    b = y.new_full(shape + (P,), inf)  # unused slots: position and value +inf (never a neighbour)
    v = y.new_full(shape + (P,), inf)
    s = y.new_ones(shape + (P,))
    b[..., 0:1] = -W  # two sentinels keep the zero bracketed
    b[..., 1:2] = W
    v[..., 0:2] = b[..., 0:2] - y[..., 0:1]  # g_0(x) = x - y_0, slope 1
    offsets = torch.stack([lo, up], -1)  # where each step's two new breakpoints go, relative to x*
    ys = y.expand(shape + (n,)).unbind(-1)  # per-step columns, taken once
    los, ups = lo.unsqueeze(-1).unbind(-2), up.unsqueeze(-1).unbind(-2)
    xs: list[torch.Tensor] = []
    for t in range(n):
        # 1. the zero of g_t on the piece left of its smallest nonnegative breakpoint
        _, ir = v.reciprocal().max(-1, keepdim=True)
        sr = s.gather(-1, ir)
        x = b.gather(-1, ir) - v.gather(-1, ir) / sr
        xs.append(x)
        if t == n - 1:
            break
        # 2. the inner minimum: shift each side, split the piece at x* around a flat one, add the quadratic
        b.add_(torch.where(v <= tie, los[t], ups[t]))
        k = 2 + 2 * t
        torch.add(x, offsets[..., t, :], out=b[..., k:k + 2])
        s[..., k:k + 1] = sr  # the left part of the split piece ends at x* + lower
        s[..., k + 1:k + 2] = 0.0  # the flat piece ends at x* + upper
        v[..., k:k + 2] = 0.0
        s.add_(1.0)
        v.add_(b).sub_(ys[t + 1].unsqueeze(-1))
    return _backward(xs, los, ups)


def _dp_box(y: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor, dlo: torch.Tensor, dhi: torch.Tensor,
            bound_scale: torch.Tensor) -> torch.Tensor:
    """The programme with entry bounds (n >= 2): g_t jumps where a bound cuts it (a jump is two breakpoints
    at one position, its left and right limits), so the zero lies between its two neighbours in value order."""
    n = y.shape[-1]
    inf = torch.inf
    lo, up, W = _finite_bounds(y, lower, upper, bound_scale)
    shape = torch.broadcast_shapes(y.shape[:-1], lo.shape[:-1])
    per_step = 4
    P = 2 + per_step * (n - 1)
    b = y.new_full(shape + (P,), inf)  # unused slots: position and value +inf (never a neighbour)
    v = y.new_full(shape + (P,), inf)
    b[..., 0:1] = -W  # two sentinels keep the zero bracketed
    b[..., 1:2] = W
    v[..., 0:2] = b[..., 0:2] - y[..., 0:1]  # g_0(x) = x - y_0
    # where each step's new breakpoints go, relative to x*: (..., n-1, 4)
    offsets = torch.stack([lo, lo, up, up], -1)
    ys = y.expand(shape + (n,)).unbind(-1)  # per-step columns, taken once (each step is a few ops)
    los, ups = lo.unsqueeze(-1).unbind(-2), up.unsqueeze(-1).unbind(-2)
    xs: list[torch.Tensor] = []
    for t in range(n):
        # 1. the zero of g_t between its two neighbours in value order, clamped to the domain
        neg = v < 0
        vl, il = torch.where(neg, v, -inf).max(-1, keepdim=True)
        vr, ir = torch.where(neg, inf, v).min(-1, keepdim=True)
        bl = b.gather(-1, il)
        z = torch.addcdiv(bl, vl * (bl - b.gather(-1, ir)), vr - vl)
        x = torch.clamp(z, dlo[..., t:t + 1], dhi[..., t:t + 1])
        g = _value_at_clamp(b, v, x, z)
        xs.append(x)
        if t == n - 1:
            break
        # 2. the inner minimum: shift each side, mark the flat piece, add the next quadratic
        right = torch.where(v > 0, b >= x, b > x)
        v = torch.where(right, v.clamp_min(0.0), v.clamp_max(0.0))  # no-op unless clamped: cut at the domain
        b.add_(torch.where(right, ups[t], los[t]))
        k = 2 + per_step * t
        torch.add(x, offsets[..., t, :], out=b[..., k:k + per_step])
        v[..., k:k + per_step] = 0.0
        v[..., k:k + 1] = g.clamp_max(0.0)  # left of the flat piece: g_t at its lower-clamped end
        v[..., k + 3:k + 4] = g.clamp_min(0.0)  # right of it: g_t at its upper-clamped end
        v.add_(b).sub_(ys[t + 1].unsqueeze(-1))
    return _backward(xs, los, ups)


def _value_at_clamp(b: torch.Tensor, v: torch.Tensor, x: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """g at the clamped minimiser x (0 where x is the zero z): its left limit when x < z, right limit when x > z.

    Breakpoints at the same position as x belong to the left (x > z) or right (x < z) side, so the
    interpolation picks the limit from the side the clamp came from.
    """
    left = torch.where(x > z, b <= x, b < x)
    vl, il = torch.where(left, v, -torch.inf).max(-1, keepdim=True)
    vr, ir = torch.where(left, torch.inf, v).min(-1, keepdim=True)
    bl, br = b.gather(-1, il), b.gather(-1, ir)
    g = vl + (vr - vl) * (x - bl) / (br - bl)
    return torch.where(x == z, torch.zeros_like(g), g)


class ChainEngine:
    """The chain projection for C chains that share their length n, each with its own bounds.

    ``lower``/``upper`` are (C, n-1) step bounds, ``low``/``high`` (C, n) entry bounds or None. The
    domain and the bound scale are computed once; :meth:`solve` projects (B, C, n) points.
    """

    def __init__(self, lower: np.ndarray, upper: np.ndarray, low: np.ndarray | None = None,
                 high: np.ndarray | None = None) -> None:
        self.lower = np.asarray(lower, dtype=np.float64)
        self.upper = np.asarray(upper, dtype=np.float64)
        self.n = self.lower.shape[-1] + 1
        self.box = low is not None and bool(np.isfinite(low).any() or np.isfinite(high).any())
        self._dev: dict[str, tuple[torch.Tensor, ...]] = {}
        self._args: tuple[np.ndarray, ...] | None = None  # the compiled kernel's per-chain arrays
        if self.box:
            assert low is not None and high is not None
            self.low = np.asarray(low, dtype=np.float64)
            self.high = np.asarray(high, dtype=np.float64)
            self.dlo, self.dhi = chain_domain(self.lower, self.upper, self.low, self.high)
            finite = np.where(np.isfinite(self.low), np.abs(self.low), 0.0)
            finite = np.maximum(finite, np.where(np.isfinite(self.high), np.abs(self.high), 0.0))
            self.scale = finite.max(-1, keepdims=True)

    @property
    def empty(self) -> bool:
        """True when some chain admits no sequence at all (its bounds contradict each other)."""
        return bool(self.box and (self.dlo > self.dhi).any())

    def _tensors(self, device: torch.device) -> tuple[torch.Tensor, ...]:
        key = str(device)
        if key not in self._dev:
            arrays = [self.lower, self.upper] + ([self.dlo, self.dhi, self.scale] if self.box else [])
            self._dev[key] = tuple(torch.as_tensor(a, dtype=torch.float64, device=device) for a in arrays)
        return self._dev[key]

    def solve(self, y: torch.Tensor) -> torch.Tensor:
        """(B, C, n) float64 -> (B, C, n): each chain's exact projection (compiled loops on the CPU, else torch)."""
        if y.device.type == "cpu" and (kernel := jit.kernel("dmpc.constraints.chain_kernel", "project_chains")):
            return self._solve_compiled(y, kernel)
        t = self._tensors(y.device)
        return project_chain(y, *t) if self.box else project_chain(y, t[0], t[1])

    def _solve_compiled(self, y: torch.Tensor, kernel: Callable[..., None]) -> torch.Tensor:
        if self._args is None:
            C, n = self.lower.shape[0], self.n
            box = (self.dlo, self.dhi, self.scale[:, 0]) if self.box else (np.zeros((C, n)),) * 2 + (np.zeros(C),)
            self._args = tuple(np.ascontiguousarray(np.broadcast_to(a, (C,) + a.shape[1:]))
                               for a in (self.lower, self.upper, *box))
        yn = np.ascontiguousarray(y.detach().numpy(), dtype=np.float64)
        out = np.empty_like(yn)
        lower, upper, dlo, dhi, scale = self._args
        kernel(yn, lower, upper, dlo, dhi, scale, self.box, out)
        return torch.from_numpy(out)
