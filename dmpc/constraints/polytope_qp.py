"""Exact batched projections onto polytopes: a guess of the active rows, an exact solve on them, a KKT certificate.

For N points ``y`` (N, n) and bounds ``b`` (N, m) of one matrix A (m, n; rows of unit norm, as the fast
projector normalizes them) :class:`PolytopeQP` returns the Euclidean projection of every point onto
``{x : A x <= b}`` and says which instances it certified exact; the caller solves the others another way
(:class:`~dmpc.constraints.fast_projection.FastProjector` sends them to the batched ADMM).

On the CPU a dual active-set method compiled by numba runs first (:mod:`dmpc.constraints.polytope_kernel`,
certified by the same KKT test; ~0.5 ms for the 192 points below, against ~3.7 ms for the batched
programme) and the batched programme takes only what it did not certify (in the tests and benchmarks:
nothing). On other devices, or with ``PolytopeSettings(compiled=False)``, the batched programme runs
alone. It works in float64:

1. Points already inside (``A y <= b + tol``) are returned unchanged.
2. The guess: ``dual_iters`` (30) accelerated projected-gradient steps on the dual
   ``min_{lam >= 0} 1/2 lam^T G lam - lam^T (A y - b)``, ``G = A A^T`` (one m x m product each), then
   ``schedule[0]`` (2) Mehrotra predictor-corrector interior-point steps on
   ``min 1/2 ||x - y||^2 s.t. A x + s = b, s >= 0`` started from them (lam + 0.002 v, s >= 0.01 v, v the
   point's largest violation: scale-free) and kept dual feasible (``x = y - A^T lam`` throughout, so only
   s, lam and the primal residual are carried): one batched Cholesky factor of the n x n matrix
   ``I + A^T diag(lam / s) A`` and two solves per step. Every instance takes the same steps (no branch on
   values), so the stage is one traced function once its signature is hot.
3. Rows with ``lam_i > threshold * s_i`` are guessed active (W), and the projection onto ``{A_W x = b_W}`` is
   solved exactly in the dual: ``lam_W = G_WW^-1 (A_W y - b_W)`` with ``G = A A^T`` (the active rows
   gathered first, a batched Cholesky with a 1e-12 ridge, which keeps duplicated or dependent active rows
   solvable), ``x = y - A_W^T lam_W``.
4. Certificate: the KKT conditions to ``tol = 1e-9 (1 + max |y|)`` per instance, as the ADMM's polish
   (``A x <= b + tol``, ``lam >= -tol`` and ``|a_i x - b_i| <= tol`` on W; stationarity holds by
   construction). A failed guess is corrected ``rounds - 1`` times (once by default: violated rows join
   W, rows with a negative multiplier leave); instances still uncertified take the next entry of
   ``schedule`` in more interior-point steps and try again. Those left after the last entry are reported
   uncertified.

Why both: on the benchmark's 30-row polytope in 12 dimensions with points far outside (entries
~ N(0, 2^2)), 7 to 12 rows are active at the projection. Measured on 20 batches of 192 points: the
guess of 30 dual-gradient steps alone is certified by one exact solve for 44 % of the points (100
steps: 94 %; a step costs about one twentieth of an interior-point step); one interior-point step from
it raises that to 73 %, two to 84 %, and 97 % after the correction. The rest certify at the second or
third attempt. Primal-dual active-set corrections alone, from a dual-gradient guess, cycled on some
points, which is why the correction runs only once before more interior-point steps.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from dmpc.constraints import jit
from dmpc.constraints.matrix_solver import MatrixSolver
from dmpc.constraints.replay import replay

F64 = torch.float64
LAM_FLOOR = 0.002  # interior-point start: lam = dual-gradient lam + LAM_FLOOR v,
S_FLOOR = 0.01  # s = max(b - A x, S_FLOOR v); v = the point's largest violation (scale-free)


@dataclass(frozen=True)
class PolytopeSettings:
    """Interior-point steps before each exact attempt, corrections per attempt, and the certificate's tolerance."""

    dual_iters: int = 30  # accelerated projected-gradient steps on the dual before the interior point
    schedule: tuple[int, ...] = (2, 2, 3, 5, 8)  # interior-point steps before each attempt
    rounds: int = 2  # exact solves per attempt (the first guess, then corrections)
    threshold: float = 10.0  # a row is guessed active when lam > threshold * s
    tol: float = 1e-9  # KKT tolerance, relative to 1 + max |y| (as AdmmSettings.polish_tol)
    ridge: float = 1e-12  # added to the diagonal of G_WW (unit rows: G has a unit diagonal)
    compiled: bool = True  # on the CPU, the compiled active-set method first (polytope_kernel)
    max_steps: int = 0  # its step budget per point (0: 4 m + 10)


@dataclass
class PolytopeInfo:
    """What the last :meth:`PolytopeQP.solve` did (for tests and benchmarks)."""

    inside: int = 0  # instances already in the set (returned unchanged)
    certified: list[int] = field(default_factory=list)  # instances certified at each attempt
    uncertified: int = 0  # instances left for the caller


@dataclass
class _Const:
    A: torch.Tensor  # (m, n)
    At: torch.Tensor  # (n, m) contiguous
    AA: torch.Tensor  # (m, n * n): row r is the outer product a_r a_r^T
    eye: torch.Tensor  # (1, n * n)
    G: torch.Tensor  # (m, m) = A A^T
    M: torch.Tensor  # (m, m) = I - G / L, the dual gradient step's matrix (L = largest eigenvalue of G)
    inv_L: float


class PolytopeQP(MatrixSolver[_Const]):
    """Projection onto ``{x : A x <= b}`` for batches of points sharing A (see the module docstring)."""

    def __init__(self, A: np.ndarray, settings: PolytopeSettings | None = None) -> None:
        self._set_matrix(A)
        self.settings = settings or PolytopeSettings()
        self.info = PolytopeInfo()
        self._consts: dict[str, _Const] = {}

    def _build_const(self, device: torch.device) -> _Const:
        A = torch.as_tensor(self.A, dtype=F64, device=device)
        G = A @ A.T
        inv_L = 1.0 / float(np.linalg.eigvalsh(self.A @ self.A.T).max())
        return _Const(A=A, At=A.T.contiguous(), AA=(A[:, :, None] * A[:, None, :]).reshape(self.m, -1),
                      eye=torch.eye(self.n, dtype=F64, device=device).reshape(1, -1), G=G,
                      M=torch.eye(self.m, dtype=F64, device=device) - inv_L * G, inv_L=inv_L)

    # -- solve ----------------------------------------------------------------------------------
    def solve(self, y: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(N, n) float64 points and (N, m) bounds -> (projections (N, n), certified (N,) bool).

        On the CPU the compiled active-set method (:mod:`dmpc.constraints.polytope_kernel`) runs first
        and the torch programme takes the instances it did not certify; elsewhere the torch programme
        runs alone. Uncertified instances come back as ``y``."""
        if (self.settings.compiled and y.device.type == "cpu"
                and (kernel := jit.kernel("dmpc.constraints.polytope_kernel", "project_polytope"))):
            return self._solve_compiled(y, b, kernel)
        return self._solve_torch(y, b)

    def _solve_compiled(self, y: torch.Tensor, b: torch.Tensor,
                        kernel: Callable[..., int]) -> tuple[torch.Tensor, torch.Tensor]:
        yn, bn = self._numpy_inputs(y, b)
        x, ok = np.empty_like(yn), np.empty(yn.shape[0], dtype=np.bool_)
        inside = kernel(yn, bn, self.A, self.gram, self.settings.tol, self.step_budget, x, ok)
        out, okt = torch.from_numpy(x), torch.from_numpy(ok)
        n_ok = int(ok.sum())
        info = PolytopeInfo(inside=inside, certified=[n_ok - inside])
        if n_ok < ok.shape[0]:
            bad = torch.from_numpy(np.flatnonzero(~ok))
            xb, okb = self._solve_torch(y[bad], b[bad])
            out[bad], okt[bad] = xb, okb
            info.certified += self.info.certified
            info.uncertified = self.info.uncertified
        self.info = info
        return out, okt

    def solve_ball(self, y: torch.Tensor, b: torch.Tensor, center: torch.Tensor,
                   radius: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The projection onto ``{A x <= b, ||x - center|| <= radius}``: (N, n) points, (N, m) bounds, (N, n)
        centers, (N, 1) radii -> (projections (N, n), certified (N,) bool).

        Only the compiled CPU path solves it (:func:`~dmpc.constraints.polytope_kernel.project_polytope_ball`,
        the polytope's projection along the ball's multiplier); elsewhere every instance comes back
        uncertified (as ``y``) for the caller's ADMM."""
        kernel = (jit.kernel("dmpc.constraints.polytope_kernel", "project_polytope_ball")
                  if self.settings.compiled and y.device.type == "cpu" else None)
        if kernel is None:
            return y.clone(), torch.zeros(y.shape[0], dtype=torch.bool, device=y.device)
        yn, bn = self._numpy_inputs(y, b)
        cn = np.ascontiguousarray(center.detach().numpy(), dtype=np.float64)
        rn = np.ascontiguousarray(radius.detach().numpy(), dtype=np.float64).reshape(-1)
        x, ok = np.empty_like(yn), np.empty(yn.shape[0], dtype=np.bool_)
        kernel(yn, bn, self.A, self.gram, cn, rn, self.settings.tol, self.step_budget, x, ok)
        n_ok = int(ok.sum())
        self.info = PolytopeInfo(inside=0, certified=[n_ok], uncertified=ok.shape[0] - n_ok)
        return torch.from_numpy(x), torch.from_numpy(ok)

    def solve_entries(self, flat: np.ndarray, out: np.ndarray, entries: np.ndarray, b: np.ndarray,
                      center: np.ndarray | None = None, radius: np.ndarray | None = None) -> bool:
        """The compiled CPU path straight on trajectories: the points ``flat[j, entries[c]]`` ((B, L D) float32
        or float64, ``entries`` (C, n)) with bounds ``b[c]`` (C, m), and with ``center`` (C, n) and ``radius``
        (C,) the ball as :meth:`solve_ball`; each certified projection is written to the same entries of
        ``out`` in its dtype (the kernels of :mod:`~dmpc.constraints.polytope_kernel` gather, solve and
        scatter in one call). True when every point was certified (``info`` set); False when the compiled
        kernels are off or unavailable, or some point was not certified: the caller then solves these
        points by :meth:`solve` / :meth:`solve_ball` and its fallback (``out`` holds partial results)."""
        ball = center is not None
        name = "project_polytope_ball_entries" if ball else "project_polytope_entries"
        kernel = jit.kernel("dmpc.constraints.polytope_kernel", name) if self.settings.compiled else None
        if kernel is None:
            return False
        ok = np.empty(flat.shape[0] * entries.shape[0], dtype=np.bool_)
        tail = (self.settings.tol, self.step_budget, out, ok)
        inside = (kernel(flat, entries, b, self.A, self.gram, center, radius, *tail) if ball
                  else kernel(flat, entries, b, self.A, self.gram, *tail)) or 0
        if not ok.all():
            return False
        self.info = PolytopeInfo(inside=inside, certified=[ok.shape[0] - inside])
        return True

    @functools.cached_property
    def gram(self) -> np.ndarray:
        """(m, m) ``A A^T``, the compiled kernels' only use of the rows besides A itself."""
        return np.ascontiguousarray(self.A @ self.A.T)

    @property
    def step_budget(self) -> int:
        """The compiled active-set method's steps per point: ``settings.max_steps``, else 4 m + 10."""
        return self.settings.max_steps or 4 * self.m + 10

    @staticmethod
    def _numpy_inputs(y: torch.Tensor, b: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        """(points, bounds) as C-contiguous float64 arrays for a compiled kernel (views where they already are)."""
        return (np.ascontiguousarray(y.detach().numpy(), dtype=np.float64),
                np.ascontiguousarray(b.detach().numpy(), dtype=np.float64))

    def _solve_torch(self, y: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The batched torch programme (steps 1-4 of the module docstring), on any device."""
        s_ = self.settings
        C = self._const(y.device)
        info = PolytopeInfo()
        tol = s_.tol * (1.0 + y.abs().amax(-1, keepdim=True))  # (N, 1)
        r = torch.addmm(-b, y, C.At)  # A y - b
        out = y.clone()
        ok = r.amax(-1, keepdim=True) <= tol
        info.inside = int(ok.sum())
        ok = ok.squeeze(-1)
        pend = torch.nonzero(~ok).squeeze(-1)
        if pend.numel() < y.shape[0]:
            yp, rp_y, tp = y[pend], r[pend], tol[pend]
        else:
            yp, rp_y, tp = y, r, tol
        for attempt, steps in enumerate(s_.schedule):
            if pend.numel() == 0:
                break
            if attempt == 0:  # the whole batch: a recurring signature, replayed as a trace once hot
                v = rp_y.amax(-1, keepdim=True)  # > 0: these points are outside
                s, lam, res = replay(_first_stage(s_.dual_iters, steps), rp_y, rp_y * C.inv_L, v, C.M, C.G, C.A,
                                      C.At, C.AA, C.eye)
            else:
                s, lam, res = _ipm(s, lam, res, C.A, C.At, C.AA, C.eye, steps)
            done = self._attempt(yp, rp_y, lam > s_.threshold * s, tp, C, out, pend)
            info.certified.append(int(done.sum()))
            ok[pend[done]] = True
            keep = ~done
            pend, yp, rp_y, tp, s, lam, res = (t[keep] for t in (pend, yp, rp_y, tp, s, lam, res))
        info.uncertified = int(pend.numel())
        self.info = info
        return out, ok

    def _attempt(self, y: torch.Tensor, r: torch.Tensor, W: torch.Tensor, tol: torch.Tensor, C: _Const,
                 out: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        """Exact solves from the guess W, corrected ``rounds - 1`` times; certified ones written to ``out[rows]``.

        Returns (len(rows),) bool: certified."""
        x, lam, s, good = self._exact(y, r, W, tol, C)
        out[rows[good]] = x[good]
        done = good.clone()
        sub = torch.arange(y.shape[0], device=y.device)  # the instances of the last solve
        for _ in range(self.settings.rounds - 1):
            if bool(good.all()):
                break
            bad = ~good
            sub = sub[bad]
            t = tol[sub]
            W = (W[bad] & (lam[bad] >= -t)) | (s[bad] > t)  # violated rows join, negative multipliers leave
            x, lam, s, good = self._exact(y[sub], r[sub], W, t, C)
            hit = sub[good]
            out[rows[hit]] = x[good]
            done[hit] = True
        return done

    def _exact(self, y: torch.Tensor, r: torch.Tensor, W: torch.Tensor, tol: torch.Tensor,
               C: _Const) -> tuple[torch.Tensor, ...]:
        """Projection onto {A_W x = b_W} per instance: (x, lam (N, m), A x - b, KKT certified (N,))."""
        N = y.shape[0]
        q = int(W.sum(-1).max()) if N else 0
        if q == 0:
            lam = torch.zeros_like(r)
            x, s = y, r
        else:
            idx = W.to(F64).topk(q, dim=-1, sorted=False).indices  # the active rows first, then padding
            valid = W.gather(1, idx).to(F64)
            Aq = C.A[idx] * valid[..., None]  # (N, q, n), padding rows zero
            Gq = Aq @ Aq.mT
            Gq.diagonal(dim1=-2, dim2=-1).add_(1.0 + self.settings.ridge - valid)  # padding: identity
            L = torch.linalg.cholesky_ex(Gq)[0]
            lq = torch.cholesky_solve((r.gather(1, idx) * valid).unsqueeze(-1), L).squeeze(-1)
            lam = torch.zeros_like(r).scatter_(1, idx, lq)
            x = y - lam @ C.A
            s = torch.addmm(r, lam, C.G, alpha=-1.0)  # A x - b
        viol = torch.where(W, torch.maximum(s.abs(), -lam), s).amax(-1, keepdim=True)
        return x, lam, s, (viol <= tol).squeeze(-1)


def _ipm(s: torch.Tensor, lam: torch.Tensor, res: torch.Tensor, A: torch.Tensor, At: torch.Tensor,
         AA: torch.Tensor, eye: torch.Tensor, steps: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``steps`` Mehrotra predictor-corrector steps; (s, lam, primal residual A x + s - b), all (N, m).

    Newton's system with dx = -A^T dlam (dual feasibility kept): (I + A^T D A) dx = -A^T g, D = lam / s,
    g = D res + rc / s; then ds = -res - A dx and dlam = g + D A dx. After a step of length a the primal
    residual is (1 - a) res.
    """
    N, n = s.shape[0], A.shape[1]
    for _ in range(steps):
        D = lam / s
        L = torch.linalg.cholesky_ex(torch.addmm(eye, D, AA).view(N, n, n))[0]
        g = torch.addcmul(-lam, D, res)  # affine predictor: rc = -lam s
        Au = torch.cholesky_solve((g @ A).unsqueeze(-1), L).squeeze(-1) @ At  # -A dx
        ds = Au - res
        dl = torch.addcmul(g, D, Au, value=-1.0)
        a = _max_step(s, ds, lam, dl)
        mu = (lam * s).mean(-1, keepdim=True)
        mu_aff = (torch.addcmul(s, a, ds) * torch.addcmul(lam, a, dl)).mean(-1, keepdim=True)
        g = g + ((mu_aff / mu) ** 3 * mu - ds * dl) / s  # corrector: rc = -lam s + sigma mu - ds_aff dlam_aff
        Au = torch.cholesky_solve((g @ A).unsqueeze(-1), L).squeeze(-1) @ At
        ds = Au - res
        dl = torch.addcmul(g, D, Au, value=-1.0)
        a = 0.99 * _max_step(s, ds, lam, dl)
        s = torch.addcmul(s, a, ds)
        lam = torch.addcmul(lam, a, dl)
        res = res * (1.0 - a)
    return s, lam, res


def _dual_gradient(rL: torch.Tensor, M: torch.Tensor, iters: int) -> torch.Tensor:
    """(N, m): ``iters`` accelerated projected-gradient (FISTA) steps from 0 on the dual
    ``min_{lam >= 0} 1/2 lam^T G lam - lam^T r``; ``rL = r / L``, ``M = I - G / L``."""
    lam = torch.zeros_like(rL)
    mom, t = lam, 1.0
    for _ in range(iters):
        new = torch.addmm(rL, mom, M).clamp_min_(0.0)
        t_next = (1.0 + (1.0 + 4.0 * t * t) ** 0.5) / 2.0
        mom = torch.lerp(lam, new, 1.0 + (t - 1.0) / t_next)
        lam, t = new, t_next
    return lam


_FIRST_STAGES: dict[tuple[int, int], Callable[..., tuple[torch.Tensor, ...]]] = {}


def _first_stage(dual_iters: int, steps: int) -> Callable[..., tuple[torch.Tensor, ...]]:
    """The first attempt's guess as one function of tensors, named by its step counts (the trace cache
    of :func:`~dmpc.constraints.replay.replay` keys on the name): dual gradient steps, then the interior
    point started from them."""
    if (dual_iters, steps) not in _FIRST_STAGES:
        def run(r: torch.Tensor, rL: torch.Tensor, v: torch.Tensor, M: torch.Tensor, G: torch.Tensor,
                A: torch.Tensor, At: torch.Tensor, AA: torch.Tensor, eye: torch.Tensor) -> tuple[torch.Tensor, ...]:
            lam = _dual_gradient(rL, M, dual_iters) + LAM_FLOOR * v
            w = torch.addmm(r, lam, G, alpha=-1.0)  # A x - b at x = y - A^T lam
            s = torch.maximum(-w, S_FLOOR * v)
            return _ipm(s, lam, w + s, A, At, AA, eye, steps)

        run.__name__ = f"polytope_first_stage_{dual_iters}_{steps}"
        _FIRST_STAGES[(dual_iters, steps)] = run
    return _FIRST_STAGES[(dual_iters, steps)]


def _max_step(s: torch.Tensor, ds: torch.Tensor, lam: torch.Tensor, dl: torch.Tensor) -> torch.Tensor:
    """(N, 1): the largest a <= 1 with s + a ds >= 0 and lam + a dl >= 0."""
    return torch.minimum(ds / s, dl / lam).amin(-1, keepdim=True).clamp_max(-1.0).reciprocal().neg()
