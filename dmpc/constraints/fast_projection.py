"""The fast path: constraint rows over trajectory entries, split into independent batched ADMM problems.

A convex set describes itself to the fast path as :class:`RowBlock`\\ s: linear rows
``r(tau) = sum_j val_j * tau[b, step_j, col_j]`` (the same rows for every candidate b), each with
an interval ``lo <= r <= hi`` (``lo == hi``: an equality) or, in groups of k consecutive rows, a
p-norm ball (center, radius). :class:`FastProjector` assembles the rows of one or several sets,
normalizes interval rows to unit norm, merges rows that are equal up to sign (two boxes on one joint,
a box's rate limit and a ``rate_limit`` on the same joint) into one row with the intersected bounds,
and splits the trajectory entries into connected components
(entries that share no row are independent problems). Components with the same local matrix and cone
structure (e.g. the same polytope at every step, or the same rate limit on every joint) are stacked
into one :class:`~dmpc.constraints.admm.BatchedADMM` whose batch is candidates x components; only
the bounds, centers and radii differ between them. Entries that no row touches are left as they are.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp
import torch
from scipy.sparse.csgraph import connected_components

from dmpc.constraints.admm import AdmmSettings, BallRows, BatchedADMM


@dataclass(frozen=True)
class RowBlock:
    """Rows of one constraint: nonzeros (row, step, col, val) and the cone of the rows.

    ``cone == "interval"``: row r must lie in [lo[r], hi[r]] (infinite bounds allowed).
    ``cone == "ball"``: rows come in consecutive groups of ``ball_size``; group g's values must lie in
    the ``p``-norm ball of radius ``radius[g]`` around ``center[g*size:(g+1)*size]``.
    """

    n_rows: int
    row: np.ndarray  # (nnz,) int
    step: np.ndarray  # (nnz,) int
    col: np.ndarray  # (nnz,) int
    val: np.ndarray  # (nnz,) float64
    cone: str = "interval"
    lo: np.ndarray | None = None  # (n_rows,)
    hi: np.ndarray | None = None  # (n_rows,)
    p: float = 2.0
    ball_size: int = 0
    center: np.ndarray | None = None  # (n_rows,)
    radius: np.ndarray | None = None  # (n_rows // ball_size,)


def per_step_rows(A: np.ndarray, cols: Sequence[int], steps: Sequence[int]) -> tuple[np.ndarray, ...]:
    """Nonzeros of the rows ``A @ tau[step, cols]`` for every step (rows ordered step-major)."""
    m, k = A.shape
    S = len(steps)
    r_loc, j = np.nonzero(A)
    row = (np.arange(S)[:, None] * m + r_loc[None, :]).ravel()
    step = np.repeat(np.asarray(steps, dtype=np.int64), r_loc.size)
    col = np.tile(np.asarray(cols, dtype=np.int64)[j], S)
    val = np.tile(A[r_loc, j], S)
    return row, step, col, val


def difference_rows(cols: Sequence[int], steps: Sequence[int]) -> tuple[np.ndarray, ...]:
    """Nonzeros of the rows ``tau[t, c] - tau[t-1, c]`` for t in steps, c in cols (rows ordered step-major)."""
    k = len(cols)
    S = len(steps)
    base = np.arange(S * k)
    t = np.repeat(np.asarray(steps, dtype=np.int64), k)
    c = np.tile(np.asarray(cols, dtype=np.int64), S)
    row = np.concatenate([base, base])
    step = np.concatenate([t, t - 1])
    col = np.concatenate([c, c])
    val = np.concatenate([np.ones(S * k), -np.ones(S * k)])
    return row, step, col, val


@dataclass
class _Group:
    """Components that share one local problem: their entries (C, n) and per-row data (C, m)."""

    engine: BatchedADMM
    entries: np.ndarray  # (C, n) flat indices step * D + col
    lo: np.ndarray
    hi: np.ndarray
    center: np.ndarray | None
    radius: np.ndarray | None
    _dev: dict[str, tuple[torch.Tensor, ...]] | None = None

    def tensors(self, device: torch.device) -> tuple[torch.Tensor, ...]:
        if self._dev is None:
            self._dev = {}
        key = str(device)
        if key not in self._dev:
            def t(a: np.ndarray | None) -> torch.Tensor:
                return torch.as_tensor(a if a is not None else np.zeros((0, 0)), dtype=torch.float64, device=device)
            self._dev[key] = (torch.as_tensor(self.entries, dtype=torch.long, device=device),
                              t(self.lo), t(self.hi), t(self.center), t(self.radius))
        return self._dev[key]


class FastProjector:
    """Euclidean projection onto the intersection of the given row blocks, for (B, H, D) tensors."""

    def __init__(self, blocks: Sequence[RowBlock], horizon: int, dim: int,
                 settings: AdmmSettings | None = None) -> None:
        self.horizon = horizon
        self.dim = dim
        self.settings = settings or AdmmSettings()
        self.groups: list[_Group] = []
        self._compile(list(blocks))

    # -- compilation ----------------------------------------------------------------------------
    def _compile(self, blocks: list[RowBlock]) -> None:
        rows, ents, vals = [], [], []
        lo, hi, center, radius, group_id, p_of = [], [], [], [], [], []
        offset = 0
        n_groups = 0
        for blk in blocks:
            if blk.n_rows == 0:
                continue
            rows.append(blk.row + offset)
            ents.append(blk.step * self.dim + blk.col)
            vals.append(blk.val)
            if blk.cone == "interval":
                assert blk.lo is not None and blk.hi is not None
                lo.append(blk.lo)
                hi.append(blk.hi)
                center.append(np.zeros(blk.n_rows))
                radius.append(np.zeros(blk.n_rows))
                group_id.append(np.full(blk.n_rows, -1))
                p_of.append(np.zeros(blk.n_rows))
            else:
                assert blk.center is not None and blk.radius is not None and blk.ball_size > 0
                lo.append(np.full(blk.n_rows, -np.inf))
                hi.append(np.full(blk.n_rows, np.inf))
                center.append(blk.center)
                radius.append(np.repeat(blk.radius, blk.ball_size))
                g = blk.n_rows // blk.ball_size
                group_id.append(n_groups + np.repeat(np.arange(g), blk.ball_size))
                p_of.append(np.full(blk.n_rows, blk.p))
                n_groups += g
            offset += blk.n_rows
        if offset == 0:
            return
        M = offset
        row = np.concatenate(rows)
        ent = np.concatenate(ents)
        val = np.concatenate(vals)
        lo_a, hi_a = np.concatenate(lo), np.concatenate(hi)
        ctr_a, rad_a = np.concatenate(center), np.concatenate(radius)
        gid, p_a = np.concatenate(group_id), np.concatenate(p_of)
        uniq, var = np.unique(ent, return_inverse=True)
        V = uniq.size
        A = sp.coo_matrix((val, (row, var)), shape=(M, V)).tocsr()
        A.sum_duplicates()
        # unit-norm interval rows (balls are plain selections and keep their scale)
        norms = np.sqrt(np.asarray(A.multiply(A).sum(axis=1)).ravel())
        interval = gid < 0
        scale = np.where(interval & (norms > 0), norms, 1.0)
        A = (sp.diags(1.0 / scale) @ A).tocsr()
        lo_a, hi_a = lo_a / scale, hi_a / scale
        A, lo_a, hi_a, ctr_a, rad_a, gid, p_a = _merge_parallel_rows(A, lo_a, hi_a, ctr_a, rad_a, gid, p_a)
        interval = gid < 0
        M = A.shape[0]
        # connected components over entries and rows (ball groups bind their rows together)
        coo = A.tocoo()
        edges_r = [coo.row + V]
        edges_c = [coo.col]
        for g in np.unique(gid[gid >= 0]):
            members = np.flatnonzero(gid == g)
            edges_r.append(members[:-1] + V)
            edges_c.append(members[1:] + V)
        er, ec = np.concatenate(edges_r), np.concatenate(edges_c)
        graph = sp.coo_matrix((np.ones(er.size), (er, ec)), shape=(V + M, V + M))
        _, label = connected_components(graph, directed=False)
        var_label, row_label = label[:V], label[V:]
        A_dense_rows = A.tocsr()
        buckets: dict[tuple, list[tuple[np.ndarray, np.ndarray]]] = {}
        for lab in np.unique(row_label):
            r_idx = np.flatnonzero(row_label == lab)
            v_idx = np.flatnonzero(var_label == lab)
            local = A_dense_rows[r_idx][:, v_idx].toarray()
            g_local = gid[r_idx]
            eq = interval[r_idx] & (lo_a[r_idx] == hi_a[r_idx])
            key = (local.shape, local.tobytes(), eq.tobytes(), _ball_key(g_local, p_a[r_idx]))
            buckets.setdefault(key, []).append((r_idx, v_idx))
        for members in buckets.values():
            r0, _ = members[0]
            first_local = A_dense_rows[r0][:, members[0][1]].toarray()
            g_local = gid[r0]
            eq = interval[r0] & (lo_a[r0] == hi_a[r0])
            balls = _ball_rows(g_local, p_a[r0])
            R = np.stack([r for r, _ in members])
            Vs = np.stack([v for _, v in members])
            has_balls = bool(balls)
            engine = BatchedADMM(first_local, eq, balls, self.settings)
            self.groups.append(_Group(
                engine=engine, entries=uniq[Vs], lo=lo_a[R], hi=hi_a[R],
                center=ctr_a[R] if has_balls else None, radius=rad_a[R] if has_balls else None))

    # -- projection -----------------------------------------------------------------------------
    def project(self, tau: torch.Tensor) -> torch.Tensor:
        """(B, H, D) -> (B, H, D) in tau's dtype and device (computed in float64)."""
        B = tau.shape[0]
        flat = tau.detach().reshape(B, self.horizon * self.dim).to(torch.float64)
        if self.groups and not bool(torch.isfinite(flat).all()):
            raise ValueError("cannot project a trajectory with NaN/inf entries")
        out = flat.clone()
        for g in self.groups:
            entries, lo, hi, center, radius = g.tensors(tau.device)
            C, n = entries.shape
            y = flat[:, entries].reshape(B * C, n)
            m = lo.shape[1]
            x = g.engine.solve(
                y, lo.expand(B, C, m).reshape(B * C, m), hi.expand(B, C, m).reshape(B * C, m),
                center.expand(B, C, m).reshape(B * C, m) if g.center is not None else None,
                radius.expand(B, C, m).reshape(B * C, m) if g.radius is not None else None)
            out[:, entries] = x.reshape(B, C, n)
        return out.reshape(tau.shape).to(tau.dtype)

    @property
    def engines(self) -> list[BatchedADMM]:
        return [g.engine for g in self.groups]


def _merge_parallel_rows(A: sp.csr_matrix, lo: np.ndarray, hi: np.ndarray,
                         *rest: np.ndarray) -> tuple[Any, ...]:
    """Merge unit-norm interval rows that are equal up to sign into one row with the intersected bounds.

    Two sets often bound the same quantity (a joint-limit box and a tightened box on the same joint, a
    box's rate limit and a ``rate_limit`` on the same joint); keeping both rows makes the active set
    degenerate, which slows ADMM and confuses the polish. ``rest`` = (center, radius, group id, p).
    """
    center, radius, gid, p = rest
    keys: dict[bytes, int] = {}
    keep: list[int] = []
    lo, hi = lo.copy(), hi.copy()
    for r in range(A.shape[0]):
        if gid[r] >= 0:
            keep.append(r)
            continue
        start, end = A.indptr[r], A.indptr[r + 1]
        cols, vals = A.indices[start:end], A.data[start:end]
        order = np.argsort(cols)
        cols, vals = cols[order], vals[order]
        sign = 1.0 if vals.size == 0 or vals[0] > 0 else -1.0
        key = cols.tobytes() + np.round(sign * vals, 12).tobytes()
        first = keys.get(key)
        if first is None:
            keys[key] = r
            keep.append(r)
            if sign < 0:  # store the kept row with a positive leading coefficient
                A.data[start:end] *= -1.0
                lo[r], hi[r] = -hi[r], -lo[r]
            continue
        l_r, h_r = (lo[r], hi[r]) if sign > 0 else (-hi[r], -lo[r])
        lo[first], hi[first] = max(lo[first], l_r), min(hi[first], h_r)
    if len(keep) == A.shape[0]:
        return A, lo, hi, center, radius, gid, p
    k = np.asarray(keep)
    return A[k], lo[k], hi[k], center[k], radius[k], gid[k], p[k]


def _ball_key(gid: np.ndarray, p: np.ndarray) -> tuple:
    """Structure of the ball groups among a component's rows, independent of global group ids."""
    out = []
    for g in np.unique(gid[gid >= 0]):
        local = np.flatnonzero(gid == g)
        out.append((float(p[local[0]]), tuple(local.tolist())))
    return tuple(sorted(out))


def _ball_rows(gid: np.ndarray, p: np.ndarray) -> list[BallRows]:
    """One BallRows per (p, size) among the component's ball groups."""
    by_kind: dict[tuple[float, int], list[np.ndarray]] = {}
    for g in np.unique(gid[gid >= 0]):
        local = np.flatnonzero(gid == g)
        by_kind.setdefault((float(p[local[0]]), local.size), []).append(local)
    return [BallRows(rows=np.stack(groups), p=kp) for (kp, _), groups in sorted(by_kind.items())]
