"""Projection onto a polytope by a dual active-set method, as compiled CPU loops (numba): PolytopeQP's CPU path.

For each point ``y`` (n,) with bounds ``b`` (m,) of one matrix A (m, n; unit rows) it finds

    x = argmin 1/2 ||x - y||^2  s.t.  A x <= b,        x = y - A^T lam,  lam >= 0,

by the dual method of Goldfarb and Idnani specialised to the identity Hessian, working only with
the Gram matrix ``G = A A^T`` (m, m, computed once per matrix):

1. Start at the unconstrained minimiser x = y (lam = 0, no active rows), with ``s = A y - b``.
2. Take the most violated row p (largest s_p > tol); none: done.
3. Its dual direction ``r = G_WW^-1 G_Wp`` over the active rows W (a Cholesky factor of G_WW, q x q,
   q <= n), and ``z = G_pp - G_pW r`` (= ||a_p - A_W^T r||^2, how far row p moves x).
4. Step ``t = min(t_full, t_drop)``: ``t_full = s_p / z`` makes row p tight; ``t_drop`` is the least
   ``lam_j / r_j`` over active rows with r_j > 0, the step at which a multiplier reaches zero. Then
   ``lam_W -= t r``, ``lam_p += t``, ``s -= t (G_:p - G_:W r)``. A full step adds p to W and returns to
   2; a drop removes that row from W and returns to 3 with the same p (z = 0 means p depends on W:
   only the dual moves).
5. Polish: the multipliers of the final W solved directly, ``lam_W = G_WW^-1 (A_W y - b_W)``,
   ``x = y - A_W^T lam_W``, and the KKT conditions checked to ``tol`` (as PolytopeQP's certificate):
   ``A x <= b + tol``, ``lam >= -tol``. An instance that fails, or needs more than ``max_iter`` steps,
   is reported uncertified (x = y) and the caller solves it another way.

The kernels take the points and bounds as they are and do everything per point in one pass: the
residuals ``A y - b``, the tolerance ``tol_rel (1 + max |y|)``, points already inside returned
unchanged, and the certificate's primal half ``A x <= b + tol`` (and the ball's ``||x - c|| <= R + tol``)
from x itself; they return how many points were already inside.

Each step costs O(m q + q^3) with q <= n active rows; the benchmark's 30-row polytope in 12
dimensions, points far outside, takes ~10 steps per point.
"""

from __future__ import annotations

import numpy as np

from dmpc.constraints.jit import njit

Array = np.ndarray  # float64 unless the docstring says otherwise (numba ignores annotations)


@njit
def project_polytope(y: Array, b: Array, A: Array, G: Array, tol_rel: float, max_iter: int, x_out: Array,
                     ok_out: Array) -> int:
    """Writes the projections of ``y`` (N, n) onto ``{A x <= b_i}`` into ``x_out`` (N, n), given ``G = A A^T``;
    ``b`` (C, m) with N a multiple of C (point i takes row ``i mod C``: per point, or per component of a
    candidates x components batch); ``ok_out`` (N,): certified (the active set converged with nonnegative
    multipliers and ``A x <= b + tol``, ``tol = tol_rel (1 + max |y_i|)``). Returns the number of points
    already inside."""
    N, n = y.shape
    m, C = A.shape[0], b.shape[0]
    r0 = np.empty(m)
    s = np.empty(m)
    lam = np.empty(m)
    W = np.empty(n + 1, np.int64)  # active rows (at most n independent ones)
    GW = np.empty((n + 1, m))  # G's rows of the active rows, contiguous
    L = np.empty((n + 1, n + 1))  # Cholesky factor of G_WW
    r = np.empty(n + 1)
    w = np.empty(n + 1)
    act = np.zeros(m, np.bool_)  # membership of W
    inside = 0
    for i in range(N):
        bi = b[i % C]
        ti = _residuals(y[i], bi, A, tol_rel, r0)
        x_out[i, :] = y[i]
        if _worst(r0) <= ti:
            inside += 1
            ok_out[i] = True
            continue
        s[:] = r0
        lam[:] = 0.0
        act[:] = False
        q, ok = _active_set(s, lam, W, act, 0, GW, L, r, w, G, ti, max_iter)
        ok = ok and _polish(r0, A, W, q, L, r, ti, x_out[i]) and _feasible(x_out[i], bi, A, ti)
        if not ok:
            x_out[i, :] = y[i]
        ok_out[i] = ok
    return inside


@njit
def project_polytope_ball(y: Array, b: Array, A: Array, G: Array, center: Array, radius: Array, tol_rel: float,
                          max_iter: int, x_out: Array, ok_out: Array) -> None:
    """Writes the projections of ``y`` (N, n) onto ``{A x <= b_i, ||x - c_i|| <= R_i}`` (``b`` (C, m), ``center``
    (C, n), ``radius`` (C,); row ``i mod C``) into ``x_out``; ``ok_out`` as there, and ``||x - c|| <= R + tol``.

    With the ball's multiplier mu the projection is the polytope's projection of ``z = c + theta (y - c)``,
    ``theta = 1 / (1 + mu)`` in (0, 1], and ``||x(theta) - c||`` grows with theta: theta = 1 when the
    polytope's projection of y is in the ball, else the theta where it meets the sphere. On one set of
    active rows W, x(theta) is affine in theta, so each step solves ``||x(theta) - c|| = R`` exactly on the
    current W (a quadratic), inside a bracket that bisection keeps when the step leaves it, and projects
    the new z warm-started from W; it starts where the ball alone would put y and stops when
    ``| ||x - c|| - R | <= tol`` (or theta = 1 lands inside the ball).
    """
    N, n = y.shape
    m, C = A.shape[0], b.shape[0]
    s = np.empty(m)
    lam = np.empty(m)
    W = np.empty(n + 1, np.int64)
    GW = np.empty((n + 1, m))
    L = np.empty((n + 1, n + 1))
    r = np.empty(n + 1)
    w = np.empty(n + 1)
    act = np.zeros(m, np.bool_)
    r0 = np.empty(m)  # A y - b
    Ad = np.empty(m)  # A (y - c)
    rz = np.empty(m)  # A z - b
    d = np.empty(n)
    e = np.empty(n)
    v = np.empty(n)
    for i in range(N):
        bi, c, R = b[i % C], center[i % C], radius[i % C]
        ti = _residuals(y[i], bi, A, tol_rel, r0)
        x = x_out[i]
        dn = _offset(y[i], c, A, d, Ad)
        # start where the ball alone would project y: z = c + R (y - c) / ||y - c|| (theta = 1 inside it)
        theta, lo, hi = (R / dn if dn > R else 1.0), 0.0, 1.0
        tried_one = False  # theta = 1 evaluated (then hi = 1 is a measured bound, not the default)
        for k in range(m):
            rz[k] = r0[k] - (1.0 - theta) * Ad[k]  # A z - b for z = c + theta d = y - (1 - theta) d
        s[:] = rz
        lam[:] = 0.0
        act[:] = False
        q, ok = _active_set(s, lam, W, act, 0, GW, L, r, w, G, ti, max_iter)
        for _ in range(64):
            if not ok:
                break
            for j in range(n):
                x[j] = y[i, j] if theta == 1.0 else c[j] + theta * d[j]  # z (y itself, bit for bit, at 1)
            ok = _polish(rz, A, W, q, L, r, ti, x)
            if not ok:
                break
            phi = 0.0
            for j in range(n):
                phi += (x[j] - c[j]) ** 2
            phi = np.sqrt(phi)
            if phi <= R + ti and (theta == 1.0 or phi >= R - ti):
                break  # in the ball at theta = 1, or on the sphere
            tried_one |= theta == 1.0
            if phi > R:
                hi = theta
            else:
                lo = theta  # (below the sphere at theta = 1: in the ball, done above)
            # the exact theta on W: x(theta) - c = e + theta v, e = -A_W^T G_WW^-1 (A c - b)_W,
            # v = d - A_W^T G_WW^-1 (A d)_W
            _affine_piece(rz, Ad, theta, A, W, q, L, r, d, e, v)
            nxt = _sphere_theta(e, v, R, lo, hi, tried_one)
            if not hi - lo > 1e-15 * hi:
                ok = False
                break
            theta = nxt
            for k in range(m):
                rz[k] = r0[k] - (1.0 - theta) * Ad[k]  # A z - b for z = c + theta d = y - (1 - theta) d
            q = _warm(rz, W, act, q, GW, L, lam, s, r)
            q, ok = _active_set(s, lam, W, act, q, GW, L, r, w, G, ti, max_iter)
        else:
            ok = False
        ok = ok and _in_ball(x, c, R, ti) and _feasible(x, bi, A, ti)  # the certificate's primal half
        if not ok:
            x[:] = y[i]
        ok_out[i] = ok


@njit
def project_polytope_entries(flat: Array, entries: Array, b: Array, A: Array, G: Array, tol_rel: float,
                             max_iter: int, out: Array, ok_out: Array) -> int:
    """:func:`project_polytope` of B x C points read from trajectories: point ``(j, c)`` is
    ``flat[j, entries[c]]`` (``flat`` (B, L D) float32 or float64, ``entries`` (C, n) flat indices), its
    bounds ``b[c]`` (C, m); each certified projection is written, in ``out``'s dtype, to the same entries of
    ``out`` (B, L D), the others left as they are. ``ok_out`` (B C,) as :func:`project_polytope`, point
    ``j C + c``. Returns the number of points already inside."""
    y, x = _gather(flat, entries)
    inside = project_polytope(y, b, A, G, tol_rel, max_iter, x, ok_out)
    _scatter(x, ok_out, entries, out)
    return inside


@njit
def project_polytope_ball_entries(flat: Array, entries: Array, b: Array, A: Array, G: Array, center: Array,
                                  radius: Array, tol_rel: float, max_iter: int, out: Array, ok_out: Array) -> None:
    """:func:`project_polytope_ball` of the points of :func:`project_polytope_entries` (``center`` (C, n),
    ``radius`` (C,) per component), written back the same way."""
    y, x = _gather(flat, entries)
    project_polytope_ball(y, b, A, G, center, radius, tol_rel, max_iter, x, ok_out)
    _scatter(x, ok_out, entries, out)


@njit
def _gather(flat: Array, entries: Array) -> tuple[Array, Array]:
    """The points ``flat[j, entries[c]]`` as float64 rows ``j C + c`` (B C, n), and an output buffer like them."""
    B, (C, n) = flat.shape[0], entries.shape
    y = np.empty((B * C, n))
    for j in range(B):
        for c in range(C):
            for k in range(n):
                y[j * C + c, k] = flat[j, entries[c, k]]
    return y, np.empty_like(y)


@njit
def _scatter(x: Array, ok: Array, entries: Array, out: Array) -> None:
    """Writes the certified rows of ``x`` back to their entries of ``out`` (in out's dtype)."""
    B, (C, n) = out.shape[0], entries.shape
    for j in range(B):
        for c in range(C):
            if ok[j * C + c]:
                for k in range(n):
                    out[j, entries[c, k]] = x[j * C + c, k]


@njit
def _residuals(y: Array, b: Array, A: Array, tol_rel: float, r0: Array) -> float:
    """Writes ``r0 = A y - b`` (m,); returns the point's tolerance ``tol_rel (1 + max |y|)``."""
    n, m = y.shape[0], A.shape[0]
    big = 0.0
    for j in range(n):
        big = max(big, abs(y[j]))
    for k in range(m):
        acc = -b[k]
        for j in range(n):
            acc += A[k, j] * y[j]
        r0[k] = acc
    return tol_rel * (1.0 + big)


@njit
def _worst(r0: Array) -> float:
    """The largest residual (-inf for no rows)."""
    worst = -np.inf
    for k in range(r0.shape[0]):
        worst = max(worst, r0[k])
    return worst


@njit
def _in_ball(x: Array, c: Array, R: float, tol: float) -> bool:
    """``||x - c|| <= R + tol``."""
    dist = 0.0
    for j in range(x.shape[0]):
        dist += (x[j] - c[j]) ** 2
    return np.sqrt(dist) <= R + tol


@njit
def _feasible(x: Array, b: Array, A: Array, tol: float) -> bool:
    """``A x <= b + tol`` row by row."""
    n, m = x.shape[0], A.shape[0]
    for k in range(m):
        acc = -b[k]
        for j in range(n):
            acc += A[k, j] * x[j]
        if acc > tol:
            return False
    return True


@njit
def _offset(y: Array, c: Array, A: Array, d: Array, Ad: Array) -> float:
    """Writes ``d = y - c`` (n,) and ``Ad = A d`` (m,); returns ``||d||``."""
    n, m = y.shape[0], A.shape[0]
    dn = 0.0
    for j in range(n):
        d[j] = y[j] - c[j]
        dn += d[j] * d[j]
    for k in range(m):
        acc = 0.0
        for j in range(n):
            acc += A[k, j] * d[j]
        Ad[k] = acc
    return np.sqrt(dn)


@njit
def _sphere_theta(e: Array, v: Array, R: float, lo: float, hi: float, tried_one: bool) -> float:
    """The next theta: the root of ``||e + theta v|| = R`` inside (lo, hi) when there is one, else 1 (when
    theta = 1 is still untried and the sphere lies beyond it), else the bracket's midpoint."""
    a2, b2, c2 = 0.0, 0.0, -R * R
    for j in range(e.shape[0]):
        a2 += v[j] * v[j]
        b2 += 2.0 * e[j] * v[j]
        c2 += e[j] * e[j]
    disc = b2 * b2 - 4.0 * a2 * c2
    if a2 > 1e-300 and disc >= 0.0:
        root = (-b2 + np.sqrt(disc)) / (2.0 * a2)
        if lo < root < hi:
            return root
        if root >= hi == 1.0 and not tried_one:
            return 1.0  # the sphere lies beyond theta = 1 on this piece: try y itself
    elif a2 <= 1e-300 and hi == 1.0 and not tried_one:
        return 1.0  # x does not move with theta on this piece
    return 0.5 * (lo + hi)


@njit
def _affine_piece(rz: Array, Ad: Array, theta: float, A: Array, W: Array, q: int, L: Array, r: Array, d: Array,
                  e: Array, v: Array) -> None:
    """e and v of x(theta') - c = e + theta' v on the active rows W (see project_polytope_ball)."""
    n = d.shape[0]
    e[:] = 0.0
    v[:] = d
    for j in range(q):  # (A c - b)_W = (A z - b)_W - theta (A d)_W
        r[j] = rz[W[j]] - theta * Ad[W[j]]
    _chol_solve(L, q, r)
    for j in range(q):
        for k in range(n):
            e[k] -= r[j] * A[W[j], k]
    for j in range(q):
        r[j] = Ad[W[j]]
    _chol_solve(L, q, r)
    for j in range(q):
        for k in range(n):
            v[k] -= r[j] * A[W[j], k]


@njit
def _active_set(s: Array, lam: Array, W: Array, act: Array, q: int, GW: Array, L: Array, r: Array, w: Array,
                G: Array, tol: float, max_iter: int) -> tuple[int, bool]:
    """Steps 2-4 for one point from q active rows W (their factor in L, multipliers >= 0 in lam), updating
    s (= A x - b), lam, W and act (W's membership) in place; returns (q, converged)."""
    m = s.shape[0]
    nmax = W.shape[0] - 1
    for _ in range(max_iter):
        # 2. the most violated row
        p, worst = -1, tol
        for k in range(m):
            if s[k] > worst and not act[k]:
                p, worst = k, s[k]
        if p < 0:
            return q, True
        while True:
            # 3. the dual direction r over W and z = ||a_p - A_W^T r||^2 = G_pp - ||w||^2, w = L^-1 G_Wp
            for j in range(q):
                r[j] = GW[j, p]
            _forward(L, q, r)
            z = G[p, p]
            for j in range(q):
                w[j] = r[j]
                z -= r[j] * r[j]
            _backward(L, q, r)
            # 4. the step: full (row p tight) or partial (an active multiplier reaches zero)
            t_drop, drop = np.inf, -1
            for j in range(q):
                if r[j] > 1e-12:
                    ratio = lam[W[j]] / r[j]
                    if ratio < t_drop:
                        t_drop, drop = ratio, j
            t_full = s[p] / z if z > 1e-12 else np.inf
            t = min(t_full, t_drop)
            if t == np.inf:  # row p cannot be met with the active rows kept: the set is empty
                return q, False
            for j in range(q):
                lam[W[j]] -= t * r[j]
            lam[p] += t
            if t_full < np.inf:  # x moves by -t (a_p - A_W^T r): s by -t (G_:p - G_:W r)
                for k in range(m):
                    s[k] -= t * G[p, k]
                for j in range(q):
                    c = t * r[j]
                    for k in range(m):
                        s[k] += c * GW[j, k]
            if t_full <= t_drop:  # p joins W: the factor's new row is w, its diagonal sqrt(z)
                if q == nmax or z <= 1e-10:
                    return q, False
                for j in range(q):
                    L[q, j] = w[j]
                L[q, q] = np.sqrt(z)
                W[q] = p
                GW[q, :] = G[p]
                act[p] = True
                q += 1
                s[p] = 0.0
                break
            # a multiplier reached zero: that row leaves W, and p is tried again
            lam[W[drop]] = 0.0
            q = _remove(W, act, GW, L, q, drop)
    return q, False


@njit
def _remove(W: Array, act: Array, GW: Array, L: Array, q: int, j: int) -> int:
    """Row W[j] leaves W (the factor rebuilt); returns the new q."""
    act[W[j]] = False
    for k in range(j, q - 1):
        W[k] = W[k + 1]
        GW[k, :] = GW[k + 1]
    _chol_factor(GW, W, q - 1, L)
    return q - 1


@njit
def _warm(r0: Array, W: Array, act: Array, q: int, GW: Array, L: Array, lam: Array, s: Array, r: Array) -> int:
    """A dual-feasible start from the previous active rows for a new point with residuals r0 = A z - b:
    the multipliers ``G_WW^-1 r0_W``, the most negative row dropped until none is, then lam and s set for
    x = z - A_W^T lam_W (the projection onto W's rows alone). Returns q."""
    m = s.shape[0]
    while q > 0:
        for j in range(q):
            r[j] = r0[W[j]]
        _chol_solve(L, q, r)
        worst, jw = 0.0, -1
        for j in range(q):
            if r[j] < worst:
                worst, jw = r[j], j
        if jw < 0:
            break
        q = _remove(W, act, GW, L, q, jw)
    lam[:] = 0.0
    s[:] = r0
    for j in range(q):
        lam[W[j]] = r[j]
        for k in range(m):
            s[k] -= r[j] * GW[j, k]
    for j in range(q):
        s[W[j]] = 0.0
    return q


@njit
def _polish(r0: Array, A: Array, W: Array, q: int, L: Array, r: Array, tol: float, x: Array) -> bool:
    """Step 5: lam_W = G_WW^-1 (A_W y - b_W) solved directly, x = y - A_W^T lam_W (x holds y); False when
    a multiplier is negative."""
    n = x.shape[0]
    for j in range(q):
        r[j] = r0[W[j]]
    _chol_solve(L, q, r)
    for j in range(q):
        if r[j] < -tol:
            return False
        for c in range(n):
            x[c] -= r[j] * A[W[j], c]
    return True


@njit
def _chol_factor(GW: Array, W: Array, q: int, L: Array) -> bool:
    """L L^T = G_WW (the first q active rows); False when it is not positive definite (dependent rows)."""
    for i in range(q):
        for j in range(i + 1):
            acc = GW[i, W[j]]
            for k in range(j):
                acc -= L[i, k] * L[j, k]
            if i == j:
                if acc <= 1e-10:
                    return False
                L[i, i] = np.sqrt(acc)
            else:
                L[i, j] = acc / L[j, j]
    return True


@njit
def _chol_solve(L: Array, q: int, r: Array) -> None:
    """r <- (L L^T)^-1 r for the first q entries."""
    _forward(L, q, r)
    _backward(L, q, r)


@njit
def _forward(L: Array, q: int, r: Array) -> None:
    """r <- L^-1 r (the first q entries)."""
    for i in range(q):
        acc = r[i]
        for k in range(i):
            acc -= L[i, k] * r[k]
        r[i] = acc / L[i, i]


@njit
def _backward(L: Array, q: int, r: Array) -> None:
    """r <- L^-T r (the first q entries)."""
    for i in range(q - 1, -1, -1):
        acc = r[i]
        for k in range(i + 1, q):
            acc -= L[k, i] * r[k]
        r[i] = acc / L[i, i]
