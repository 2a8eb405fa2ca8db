"""The chain projection's programme as compiled CPU loops (numba): the CPU path of :mod:`dmpc.constraints.chain`.

The torch programme in :mod:`dmpc.constraints.chain` runs one batched operator per step of the
recursion over all chains at once; with 192 chains of 12 (a rate limit on the Go2 action at B = 16)
its ~200 operators cost ~4 us each in dispatch alone, far more than their arithmetic. Here the same
dynamic programme runs chain by chain as plain loops compiled by numba (:mod:`dmpc.constraints.jit`):
the same breakpoints, the same updates in the same order, in float64. Results equal the torch
programme's to round-off (not bit for bit: a tie between breakpoints may be broken the other way);
both are tested against cvxpy. Importing this module imports numba.
"""

from __future__ import annotations

import numpy as np

from dmpc.constraints.jit import njit

Array = np.ndarray  # float64 unless the docstring says otherwise (numba ignores annotations)


@njit
def project_chains(y: Array, lower: Array, upper: Array, dlo: Array, dhi: Array, scale: Array, box: bool,
                   out: Array) -> None:
    """Writes into ``out`` (B, C, n) the projection of every chain ``y[i, c]`` (B, C, n), all float64.

    ``lower``/``upper`` (C, n-1) bound the steps; with ``box``, ``dlo``/``dhi`` (C, n) are the entry
    bounds' domain (:func:`dmpc.constraints.chain.chain_domain`) and ``scale`` (C,) the largest finite
    entry bound. As the torch programme: the step bounds alone first, the bounded programme where that
    leaves the domain, and a chain that meets every bound returned as it is.
    """
    B, C, n = y.shape
    P = 2 + 4 * max(n - 1, 0)
    work = np.empty((6, max(P, n)))  # one workspace for every chain: breakpoints, values, slopes, bounds, x*
    for i in range(B):
        for c in range(C):
            yc, xc = y[i, c], out[i, c]
            if _inside(yc, lower[c], upper[c], dlo[c], dhi[c], box):
                xc[:] = yc  # a chain that meets every bound is its own projection, bit for bit
                continue
            _dp(yc, lower[c], upper[c], dlo[c], dhi[c], 0.0, False, xc, work)
            if box and not _inside_entries(xc, dlo[c], dhi[c]):
                _dp(yc, lower[c], upper[c], dlo[c], dhi[c], scale[c], True, xc, work)


@njit
def _inside(y: Array, lower: Array, upper: Array, dlo: Array, dhi: Array, box: bool) -> bool:
    for t in range(y.shape[0] - 1):
        d = y[t + 1] - y[t]
        if not (d >= lower[t] and d <= upper[t]):
            return False
    return not box or _inside_entries(y, dlo, dhi)


@njit
def _inside_entries(x: Array, dlo: Array, dhi: Array) -> bool:
    for t in range(x.shape[0]):  # noqa: SIM110 - numba compiles no generator
        if not (x[t] >= dlo[t] and x[t] <= dhi[t]):
            return False
    return True


@njit
def _dp(y: Array, lower: Array, upper: Array, dlo: Array, dhi: Array, bound_scale: float, box: bool, out: Array,
        work: Array) -> None:
    """One chain's programme (see dmpc.constraints.chain): forward over t, then the clamped backward pass."""
    n = y.shape[0]
    if n == 1:
        out[0] = min(max(y[0], dlo[0]), dhi[0]) if box else y[0]
        return
    # finite step bounds and the sentinels' distance (chain._finite_bounds)
    K = 0.0
    for t in range(n):
        K = max(K, abs(y[t]))
    if box:
        K = max(K, bound_scale)
    R = 2.0 * K + 1.0
    lo, up, xs = work[3, :n - 1], work[4, :n - 1], work[5, :n]
    total = 0.0
    for t in range(n - 1):
        lo[t] = max(lower[t], -R)
        up[t] = min(upper[t], R)
        total += abs(lo[t]) + abs(up[t])
    W = 2.0 * (K + total + 1.0)
    P = 2 + (4 if box else 2) * (n - 1)
    tie = 1e-12 * P * W
    b, v, s = work[0, :P], work[1, :P], work[2, :P]
    b[0], b[1] = -W, W  # two sentinels keep the zero bracketed
    v[0], v[1] = b[0] - y[0], b[1] - y[0]  # g_0(x) = x - y_0, slope 1
    s[0], s[1] = 1.0, 1.0
    if box:
        _forward_box(y, lo, up, dlo, dhi, b, v, xs)
    else:
        _forward_steps(y, lo, up, tie, b, v, s, xs)
    # backward: x_{n-1} = x*_{n-1}; x_{t-1} = clamp(x*_{t-1}, x_t - upper_t, x_t - lower_t)
    out[n - 1] = xs[n - 1]
    for t in range(n - 1, 0, -1):
        out[t - 1] = min(max(xs[t - 1], out[t] - up[t - 1]), out[t] - lo[t - 1])


@njit
def _forward_steps(y: Array, lo: Array, up: Array, tie: float, b: Array, v: Array, s: Array, xs: Array) -> None:
    """The forward pass with step bounds only (chain._dp_steps): x*_t into ``xs``.

    One pass over the breakpoints per step shifts them, adds the next quadratic and finds the next
    step's smallest nonnegative value (its piece's slope in ``s`` gives the zero).
    """
    n = y.shape[0]
    m = 2  # breakpoints in use
    ir = 0 if 0.0 <= v[0] <= v[1] else 1  # v[0] < 0 < v[1] at the start: the sentinels
    for t in range(n):
        sr = s[ir]
        x = b[ir] - v[ir] / sr
        xs[t] = x
        if t == n - 1:
            return
        lt, ut, yt = lo[t], up[t], y[t + 1]
        # the inner minimum shifts each side; a breakpoint within round-off of x* goes left
        b[m], b[m + 1] = x + lt, x + ut  # the split piece's left part ends at x* + lower; the flat one at x* + upper
        s[m], s[m + 1] = sr, 0.0
        v[m], v[m + 1] = 0.0, 0.0
        ir, best = -1, np.inf
        for j in range(m + 2):
            if j < m:
                b[j] += lt if v[j] <= tie else ut
            s[j] += 1.0
            vj = (v[j] + b[j]) - yt
            v[j] = vj
            if vj >= 0.0 and vj < best:
                ir, best = j, vj
        m += 2


@njit
def _forward_box(y: Array, lo: Array, up: Array, dlo: Array, dhi: Array, b: Array, v: Array, xs: Array) -> None:
    """The forward pass with entry bounds (chain._dp_box): x*_t, clamped to the domain, into ``xs``."""
    n = y.shape[0]
    m = 2  # breakpoints in use
    il, ir = _neighbours(v, m)
    for t in range(n):
        # 1. the zero of g_t between its two neighbours in value order, clamped to the domain
        bl, vl, vr = b[il], v[il], v[ir]
        z = bl + vl * (bl - b[ir]) / (vr - vl)
        x = min(max(z, dlo[t]), dhi[t])
        g = 0.0 if x == z else _value_at_clamp(b, v, m, x, z)
        xs[t] = x
        if t == n - 1:
            return
        # 2. the inner minimum: shift each side, mark the flat piece (jumps where clamped), add the quadratic
        lt, ut, yt = lo[t], up[t], y[t + 1]
        for j in range(m):
            if (b[j] >= x) if v[j] > 0.0 else (b[j] > x):
                v[j] = max(v[j], 0.0)
                b[j] += ut
            else:
                v[j] = min(v[j], 0.0)
                b[j] += lt
        b[m], b[m + 1], b[m + 2], b[m + 3] = x + lt, x + lt, x + ut, x + ut
        v[m], v[m + 1], v[m + 2], v[m + 3] = min(g, 0.0), 0.0, 0.0, max(g, 0.0)
        m += 4
        il, ir = -1, -1
        for j in range(m):
            vj = (v[j] + b[j]) - yt
            v[j] = vj
            if vj < 0.0:
                if il < 0 or vj > v[il]:
                    il = j
            elif ir < 0 or vj < v[ir]:
                ir = j


@njit
def _neighbours(v: Array, m: int) -> tuple[int, int]:
    """The largest negative value's index and the smallest nonnegative one's (ties: the first)."""
    il, ir = -1, -1
    for j in range(m):
        if v[j] < 0.0:
            if il < 0 or v[j] > v[il]:
                il = j
        elif ir < 0 or v[j] < v[ir]:
            ir = j
    return il, ir


@njit
def _value_at_clamp(b: Array, v: Array, m: int, x: float, z: float) -> float:
    """g at the clamped minimiser x: its left limit when x < z, right limit when x > z (chain._value_at_clamp)."""
    il, ir = -1, -1
    for j in range(m):
        left = b[j] <= x if x > z else b[j] < x
        if left:
            if il < 0 or v[j] > v[il]:
                il = j
        elif ir < 0 or v[j] < v[ir]:
            ir = j
    bl, br, vl, vr = b[il], b[ir], v[il], v[ir]
    return vl + (vr - vl) * (x - bl) / (br - bl)
