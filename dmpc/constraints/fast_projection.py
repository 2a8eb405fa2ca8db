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
into one problem whose batch is candidates x components; only the bounds, centers and radii differ
between them. Each stack is solved by the cheapest exact method its structure allows:

* one entry (bounds on a single value, e.g. boxes): a clamp to the intersected interval;
* a chain (rows that bound x_t - x_{t-1} of consecutive entries, plus bounds on single entries: a
  rate limit, a box with a rate, or both on the same element): the dynamic programme of
  :mod:`dmpc.constraints.chain`, exact in n steps;
* inequality rows on a few entries (a polytope on some elements at each step, alone or with boxes on
  them): :class:`~dmpc.constraints.polytope_qp.PolytopeQP` (a guess of the active rows, an exact solve on
  them, a KKT certificate), the instances it does not certify through the ADMM below; on the CPU its
  compiled kernels read the entries from the trajectories and write the projections back themselves;
* anything else (balls, equalities, sets coupled across many entries): a
  :class:`~dmpc.constraints.admm.BatchedADMM` with polishing.

Entries that no row touches are left as they are.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from dmpc.constraints.admm import AdmmSettings, BallRows, BatchedADMM
from dmpc.constraints.chain import ChainEngine
from dmpc.constraints.polytope_qp import PolytopeQP
from dmpc.errors import DmpcError

CPU = torch.device("cpu")

if TYPE_CHECKING:
    import scipy.sparse as sp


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
    """Components that share one local problem: their entries (C, n) and per-row bounds (C, m).

    ``solve`` maps the components' points (B, C, n) to their projections.
    """

    entries: np.ndarray  # (C, n) flat indices step * D + col
    lo: np.ndarray
    hi: np.ndarray

    def __post_init__(self) -> None:
        self._cache: dict[tuple[str, str], torch.Tensor] = {}
        self._instances: dict[tuple[str, str, int], torch.Tensor] = {}

    def tensor(self, name: str, device: torch.device) -> torch.Tensor:
        """The array attribute ``name`` on ``device`` (entries as long, the rest float64), cached."""
        key = (name, str(device))
        if key not in self._cache:
            a = getattr(self, name)
            dtype = torch.long if name == "entries" else torch.float64
            self._cache[key] = torch.as_tensor(a if a is not None else np.zeros((0, 0)), dtype=dtype, device=device)
        return self._cache[key]

    def solve(self, y: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def project_into(self, flat: torch.Tensor, out: torch.Tensor) -> bool:
        """Solve the group straight from the (B, L D) trajectories ``flat`` into ``out`` where the group has a
        path for it; False (the default) when it did not, and the caller gathers the entries for :meth:`solve`."""
        return False


@dataclass
class _ClampGroup(_Group):
    """One entry per component: the rows bound it to the interval [lower, upper] (C, 1)."""

    lower: np.ndarray | None = None
    upper: np.ndarray | None = None

    def solve(self, y: torch.Tensor) -> torch.Tensor:
        return torch.minimum(torch.maximum(y, self.tensor("lower", y.device)), self.tensor("upper", y.device))


@dataclass
class _ChainGroup(_Group):
    """Each component is a chain (see :mod:`dmpc.constraints.chain`)."""

    engine: ChainEngine | None = None

    def solve(self, y: torch.Tensor) -> torch.Tensor:
        assert self.engine is not None
        return self.engine.solve(y)


@dataclass
class _AdmmGroup(_Group):
    """Anything else: one batched ADMM over candidates x components."""

    engine: BatchedADMM | None = None
    center: np.ndarray | None = None
    radius: np.ndarray | None = None

    def per_instance(self, name: str, B: int, device: torch.device) -> torch.Tensor | None:
        """The (C, k) array ``name`` repeated for B candidates, (B * C, k): one row per solver instance
        (cached per batch size: the arrays never change, and a plan projects the same B every step)."""
        if getattr(self, name) is None:
            return None
        key = (name, str(device), B)
        if key not in self._instances:
            t = self.tensor(name, device)
            C, k = t.shape
            self._instances[key] = t.expand(B, C, k).reshape(B * C, k)
        return self._instances[key]

    def solve(self, y: torch.Tensor) -> torch.Tensor:
        assert self.engine is not None
        B, C, n = y.shape
        x = self.engine.solve(y.reshape(B * C, n), *(self.per_instance(k, B, y.device)
                                                     for k in ("lo", "hi", "center", "radius")))
        return x.reshape(B, C, n)


@dataclass
class _PolytopeGroup(_AdmmGroup):
    """Inequality rows on a few entries: :class:`PolytopeQP` on the one-sided rows ``sign * a_r x <= bound``,
    the ADMM (``engine``, on the original rows) for the instances the QP does not certify."""

    qp: PolytopeQP | None = None
    bound: np.ndarray | None = None  # (C, m1): the one-sided rows' bounds per component

    def solve(self, y: torch.Tensor) -> torch.Tensor:
        assert self.engine is not None
        B, C, n = y.shape
        yf = y.reshape(B * C, n)
        x, ok = self._certified(yf, B)
        if not bool(ok.all()):
            bad = torch.nonzero(~ok).squeeze(-1)
            args = (None if (t := self.per_instance(k, B, y.device)) is None else t[bad]
                    for k in ("lo", "hi", "center", "radius"))
            x[bad] = self.engine.solve(yf[bad], *args)  # type: ignore[arg-type]
        return x.reshape(B, C, n)

    def _certified(self, yf: torch.Tensor, B: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The QP's projections of the (B * C, n) instances and which of them it certified."""
        assert self.qp is not None
        return self.qp.solve(yf, self.per_instance("bound", B, yf.device))

    def project_into(self, flat: torch.Tensor, out: torch.Tensor) -> bool:
        """The compiled CPU kernels on the trajectories themselves (:meth:`PolytopeQP.solve_entries`): no torch
        gather, cast or scatter around them (at B = 16 those took a quarter of the polytope-and-ball call). Off
        the CPU, in another dtype, or when a point is not certified, False: the generic path solves the group."""
        if flat.device.type != "cpu" or flat.dtype not in (torch.float32, torch.float64) or out.dtype != flat.dtype:
            return False
        assert self.qp is not None
        return self.qp.solve_entries(flat.numpy(), out.numpy(), *self._kernel_arrays())

    def _kernel_arrays(self) -> tuple[np.ndarray, ...]:
        """(entries, bounds) as the kernels take them: int64 and float64, views of the cached CPU tensors."""
        return self.tensor("entries", CPU).numpy(), self.tensor("bound", CPU).numpy()


@dataclass
class _PolytopeBallGroup(_PolytopeGroup):
    """Inequality rows and one 2-norm ball on all of a component's entries: :meth:`PolytopeQP.solve_ball`
    (``||x - ball_center|| <= ball_radius`` in entry order), the ADMM for what it does not certify."""

    ball_center: np.ndarray | None = None  # (C, n)
    ball_radius: np.ndarray | None = None  # (C, 1)

    def _certified(self, yf: torch.Tensor, B: int) -> tuple[torch.Tensor, torch.Tensor]:
        assert self.qp is not None
        return self.qp.solve_ball(yf, *(self.per_instance(k, B, yf.device)  # type: ignore[misc]
                                        for k in ("bound", "ball_center", "ball_radius")))

    def _kernel_arrays(self) -> tuple[np.ndarray, ...]:
        """(entries, bounds, ball centers, radii (C,)) as the kernels take them."""
        return (*super()._kernel_arrays(), self.tensor("ball_center", CPU).numpy(),
                self.tensor("ball_radius", CPU).numpy().reshape(-1))


def _polytope_ball(local: np.ndarray, eq: np.ndarray, balls: Sequence[BallRows], lo: np.ndarray, hi: np.ndarray,
                   ctr: np.ndarray, rad: np.ndarray) -> tuple[np.ndarray, ...] | None:
    """(one-sided rows A1 (m1, n), their bounds (C, m1), ball center (C, n) in entry order, radius (C, 1))
    when the component is inequality rows plus one 2-norm ball that selects each of its entries once; else None."""
    n = local.shape[1]
    if len(balls) != 1 or balls[0].p != 2 or balls[0].rows.shape != (1, n) or n > POLYTOPE_MAX_ENTRIES:
        return None
    brows = balls[0].rows[0]
    sel = local[brows]
    cols = np.argmax(np.abs(sel), axis=1)
    if not (np.array_equal(sel, np.eye(n)[cols]) and np.unique(cols).size == n):
        return None
    rest = np.setdiff1d(np.arange(local.shape[0]), brows)
    if rest.size == 0 or eq[rest].any() or (rows := _one_sided(local[rest], lo[:, rest], hi[:, rest])) is None:
        return None
    center = np.empty((ctr.shape[0], n))
    center[:, cols] = ctr[:, brows]
    return rows[0], rows[1], center, rad[:, brows[:1]]


POLYTOPE_MAX_ENTRIES = 32  # larger components (rows coupling many steps) stay on the ADMM


def _one_sided(local: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Interval rows ``lo <= a_r x <= hi`` (C components) as one-sided rows ``A1 x <= bound`` (m1, n), (C, m1).

    None when a row's bound is finite in some components and infinite in others (the rows must be the
    same for the whole stack) or when no bound is finite."""
    fin_hi, fin_lo = np.isfinite(hi), np.isfinite(lo)
    if (fin_hi.any(0) != fin_hi.all(0)).any() or (fin_lo.any(0) != fin_lo.all(0)).any():
        return None
    up, down = fin_hi.all(0), fin_lo.all(0)
    if not (up.any() or down.any()):
        return None
    return np.vstack([local[up], -local[down]]), np.hstack([hi[:, up], -lo[:, down]])


def _stack_rows(blocks: Sequence[RowBlock], dim: int) -> tuple | None:
    """One row system for all blocks: (entries, A (CSR, unit interval rows, parallel rows merged), lo, hi,
    center, radius, ball group id (-1 = interval row), p); None when there are no rows."""
    import scipy.sparse as sp  # here, not at import: validating a task needs no scipy
    rows, ents, vals = [], [], []
    lo, hi, center, radius, group_id, p_of = [], [], [], [], [], []
    offset = 0
    n_groups = 0
    for blk in blocks:
        if blk.n_rows == 0:
            continue
        rows.append(blk.row + offset)
        ents.append(blk.step * dim + blk.col)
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
        return None
    uniq, var = np.unique(np.concatenate(ents), return_inverse=True)
    A = sp.coo_matrix((np.concatenate(vals), (np.concatenate(rows), var)), shape=(offset, uniq.size)).tocsr()
    A.sum_duplicates()
    lo_a, hi_a = np.concatenate(lo), np.concatenate(hi)
    gid = np.concatenate(group_id)
    # unit-norm interval rows (balls are plain selections and keep their scale)
    norms = np.sqrt(np.asarray(A.multiply(A).sum(axis=1)).ravel())
    scale = np.where((gid < 0) & (norms > 0), norms, 1.0)
    A = (sp.diags(1.0 / scale) @ A).tocsr()
    merged = _merge_parallel_rows(A, lo_a / scale, hi_a / scale, np.concatenate(center), np.concatenate(radius),
                                  gid, np.concatenate(p_of))
    A, lo_a, hi_a, ctr_a, rad_a, gid, p_a = merged
    return uniq, A.tocsr(), lo_a, hi_a, ctr_a, rad_a, gid, p_a


def _components(A: sp.csr_matrix, gid: np.ndarray, n_vars: int) -> tuple[np.ndarray, np.ndarray]:
    """(component of each entry, component of each row) of the bipartite entry-row graph; a ball's rows
    are bound together."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    M = A.shape[0]
    coo = A.tocoo()
    edges_r = [coo.row + n_vars]
    edges_c = [coo.col]
    for g in np.unique(gid[gid >= 0]):
        members = np.flatnonzero(gid == g)
        edges_r.append(members[:-1] + n_vars)
        edges_c.append(members[1:] + n_vars)
    er, ec = np.concatenate(edges_r), np.concatenate(edges_c)
    graph = sp.coo_matrix((np.ones(er.size), (er, ec)), shape=(n_vars + M, n_vars + M))
    _, label = connected_components(graph, directed=False)
    return label[:n_vars], label[n_vars:]


class FastProjector:
    """Euclidean projection onto the intersection of the given row blocks, for (B, L, D) tensors."""

    def __init__(self, blocks: Sequence[RowBlock], length: int, dim: int,
                 settings: AdmmSettings | None = None, *, structured: bool = True) -> None:
        self.length = length
        self.dim = dim
        self.settings = settings or AdmmSettings()
        self.structured = structured  # False: every stack through the ADMM (the old fast path, for benchmarks)
        self.groups: list[_Group] = []
        self._compile(list(blocks))

    # -- compilation ----------------------------------------------------------------------------
    def _compile(self, blocks: list[RowBlock]) -> None:
        """Stack the blocks into one row system, split it into independent components, and give each
        family of identical components the cheapest exact solver (clamp, chain DP, or ADMM)."""
        stacked = _stack_rows(blocks, self.dim)
        if stacked is None:
            return
        uniq, A, lo_a, hi_a, ctr_a, rad_a, gid, p_a = stacked
        var_label, row_label = _components(A, gid, uniq.size)
        interval = gid < 0
        buckets: dict[tuple, list[tuple[np.ndarray, np.ndarray]]] = {}
        for lab in np.unique(row_label):
            r_idx = np.flatnonzero(row_label == lab)
            v_idx = np.flatnonzero(var_label == lab)
            local = A[r_idx][:, v_idx].toarray()
            eq = interval[r_idx] & (lo_a[r_idx] == hi_a[r_idx])
            key = (local.shape, local.tobytes(), eq.tobytes(), _ball_key(gid[r_idx], p_a[r_idx]))
            buckets.setdefault(key, []).append((r_idx, v_idx))
        for members in buckets.values():
            r0, v0 = members[0]
            R = np.stack([r for r, _ in members])
            Vs = np.stack([v for _, v in members])
            eq = interval[r0] & (lo_a[r0] == hi_a[r0])
            self.groups.append(self._group(A[r0][:, v0].toarray(), eq, _ball_rows(gid[r0], p_a[r0]),
                                           uniq[Vs], lo_a[R], hi_a[R], ctr_a[R], rad_a[R]))

    def _group(self, local: np.ndarray, eq: np.ndarray, balls: tuple, entries: np.ndarray, lo_g: np.ndarray,
               hi_g: np.ndarray, ctr_g: np.ndarray, rad_g: np.ndarray) -> _Group:
        """The solver for a family of components that share the local row matrix ``local``."""
        if balls and self.structured and (pb := _polytope_ball(local, eq, balls, lo_g, hi_g, ctr_g, rad_g)):
            return _PolytopeBallGroup(entries, lo_g, hi_g, BatchedADMM(local, eq, balls, self.settings),
                                      center=ctr_g, radius=rad_g, qp=PolytopeQP(pb[0]), bound=pb[1],
                                      ball_center=pb[2], ball_radius=pb[3])
        if balls or not self.structured:
            return _AdmmGroup(entries, lo_g, hi_g, BatchedADMM(local, eq, balls, self.settings),
                              center=ctr_g if balls else None, radius=rad_g if balls else None)
        if local.shape[1] == 1:
            low, high = _interval_of_rows(local[:, 0], lo_g, hi_g)
            if (low > high).any():
                raise DmpcError("the constraint set is empty (the bounds on one entry contradict each other)")
            return _ClampGroup(entries, lo_g, hi_g, lower=low, upper=high)
        if (chain := _chain_bounds(local, lo_g, hi_g)) is not None:
            engine = ChainEngine(*chain)
            if engine.empty:
                raise DmpcError("the constraint set is empty (no sequence meets the step and entry bounds)")
            return _ChainGroup(entries, lo_g, hi_g, engine=engine)
        engine = BatchedADMM(local, eq, (), self.settings)
        if not eq.any() and local.shape[1] <= POLYTOPE_MAX_ENTRIES and (rows := _one_sided(local, lo_g, hi_g)):
            return _PolytopeGroup(entries, lo_g, hi_g, engine, qp=PolytopeQP(rows[0]), bound=rows[1])
        return _AdmmGroup(entries, lo_g, hi_g, engine)

    # -- projection -----------------------------------------------------------------------------
    def project(self, tau: torch.Tensor) -> torch.Tensor:
        """(B, L, D) -> (B, L, D) in tau's dtype and device (computed in float64). The input must be finite.

        The groups' entries are disjoint, so each group reads its entries from the input, solves them in
        float64 and writes them back in tau's dtype; the other entries are copied as they are."""
        B = tau.shape[0]
        flat = tau.detach().reshape(B, self.length * self.dim)
        out = flat.clone()
        for g in self.groups:
            if g.project_into(flat, out):
                continue
            idx = g.tensor("entries", tau.device)
            out[:, idx] = g.solve(flat[:, idx].to(torch.float64)).to(out.dtype)
        return out.reshape(tau.shape)

    @property
    def engines(self) -> list[BatchedADMM]:
        """The ADMM engines, polytopes' fallbacks included (their ``info`` says what the last solve did)."""
        return [g.engine for g in self.groups if isinstance(g, _AdmmGroup) and g.engine is not None]

    @property
    def polytopes(self) -> list[PolytopeQP]:
        """The polytope solvers (their ``info`` says what the last solve did)."""
        return [g.qp for g in self.groups if isinstance(g, _PolytopeGroup) and g.qp is not None]


def _interval_of_rows(a: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows ``lo <= a_r x <= hi`` on one entry x, as one interval per component: (C, 1) lower and upper."""
    pos = a > 0
    lower = np.where(pos, lo / np.where(a == 0, 1.0, a), hi / np.where(a == 0, 1.0, a)).max(-1, keepdims=True)
    upper = np.where(pos, hi / np.where(a == 0, 1.0, a), lo / np.where(a == 0, 1.0, a)).min(-1, keepdims=True)
    return lower, upper


def _chain_bounds(local: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, ...] | None:
    """(lower, upper, low, high) of a chain when every row of ``local`` (m x n) is a step or an entry bound.

    A chain: each row has one nonzero (a bound on one entry) or two opposite ones on consecutive
    entries ``c (x_{i+1} - x_i)``, and every consecutive pair has exactly one such row (parallel rows
    were merged). Returns None for any other structure. ``lo``/``hi`` are the rows' bounds (C, m).
    """
    m, n = local.shape
    nz = local != 0
    count = nz.sum(1)
    if n < 2 or (count == 0).any() or (count > 2).any():
        return None
    C = lo.shape[0]
    lower, upper = np.full((C, n - 1), -np.inf), np.full((C, n - 1), np.inf)
    low, high = np.full((C, n), -np.inf), np.full((C, n), np.inf)
    seen = np.zeros(n - 1, bool)
    for r in range(m):
        cols = np.flatnonzero(nz[r])
        if cols.size == 1:
            j, a = cols[0], local[r, cols[0]]
            l_r, h_r = (lo[:, r] / a, hi[:, r] / a) if a > 0 else (hi[:, r] / a, lo[:, r] / a)
            low[:, j], high[:, j] = np.maximum(low[:, j], l_r), np.minimum(high[:, j], h_r)
            continue
        i, k = cols
        c = local[r, k]
        if k != i + 1 or local[r, i] != -c or seen[i]:
            return None
        seen[i] = True
        l_r, h_r = (lo[:, r] / c, hi[:, r] / c) if c > 0 else (hi[:, r] / c, lo[:, r] / c)
        lower[:, i], upper[:, i] = l_r, h_r
    if not seen.all():
        return None
    return lower, upper, low, high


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
