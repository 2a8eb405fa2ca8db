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
   is reported uncertified and the caller solves it another way.

Each step costs O(m q + q^3) with q <= n active rows; the benchmark's 30-row polytope in 12
dimensions, points far outside, takes ~10 steps per point.
"""

from __future__ import annotations

import numpy as np

from dmpc.constraints.jit import njit


@njit
def project_polytope(y, r0, A, G, tol, max_iter, x_out, ok_out):
    """Writes the projections of ``y`` (N, n) onto ``{A x <= b_i}`` into ``x_out`` (N, n), given the
    residuals ``r0 = A y - b`` (N, m), ``G = A A^T`` and ``tol`` (N,); ``ok_out`` (N,): the active set
    converged with nonnegative multipliers (the caller checks ``A x <= b + tol``)."""
    N, n = y.shape
    m = A.shape[0]
    s = np.empty(m)
    lam = np.empty(m)
    W = np.empty(n + 1, np.int64)  # active rows (at most n independent ones)
    GW = np.empty((n + 1, m))  # G's rows of the active rows, contiguous
    L = np.empty((n + 1, n + 1))  # Cholesky factor of G_WW
    r = np.empty(n + 1)
    w = np.empty(n + 1)
    for i in range(N):
        s[:] = r0[i]
        lam[:] = 0.0
        q, ok = _active_set(s, lam, W, GW, L, r, w, G, tol[i], max_iter)
        x_out[i, :] = y[i]
        if ok:
            ok = _polish(r0[i], A, W, q, L, r, tol[i], x_out[i])
            if not ok:
                x_out[i, :] = y[i]
        ok_out[i] = ok


@njit
def _active_set(s, lam, W, GW, L, r, w, G, tol, max_iter):
    """Steps 2-4 for one point, updating s (= A x - b) and lam in place; returns (q, converged)."""
    m = s.shape[0]
    nmax = W.shape[0] - 1
    q = 0
    for _ in range(max_iter):
        # 2. the most violated row
        p, worst = -1, tol
        for k in range(m):
            if s[k] > worst and lam[k] == 0.0:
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
                q += 1
                s[p] = 0.0
                break
            # a multiplier reached zero: that row leaves W, and p is tried again
            lam[W[drop]] = 0.0
            for j in range(drop, q - 1):
                W[j] = W[j + 1]
                GW[j, :] = GW[j + 1]
            q -= 1
            _chol_factor(GW, W, q, L)
    return q, False


@njit
def _polish(r0, A, W, q, L, r, tol, x):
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
def _chol_factor(GW, W, q, L):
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
def _chol_solve(L, q, r):
    """r <- (L L^T)^-1 r for the first q entries."""
    _forward(L, q, r)
    _backward(L, q, r)


@njit
def _forward(L, q, r):
    """r <- L^-1 r (the first q entries)."""
    for i in range(q):
        acc = r[i]
        for k in range(i):
            acc -= L[i, k] * r[k]
        r[i] = acc / L[i, i]


@njit
def _backward(L, q, r):
    """r <- L^-T r (the first q entries)."""
    for i in range(q - 1, -1, -1):
        acc = r[i]
        for k in range(i + 1, q):
            acc -= L[k, i] * r[k]
        r[i] = acc / L[i, i]
