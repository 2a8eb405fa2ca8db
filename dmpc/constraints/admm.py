"""Batched ADMM (OSQP-style) for Euclidean projections onto {x : A x in K}, with active-set polishing.

For N instances that share one matrix A (m x n) it solves, in float64 on the input's device,

    minimize 1/2 ||x - y||^2   subject to   A x = z,  z in K,

where every row of K is an interval ``lo <= z_i <= hi`` (``lo == hi`` is an equality row; the
bounds may differ per instance and may be infinite) or belongs to a group of rows whose values must
lie in a p-norm ball (p in {1, 2, inf}; center and radius per instance).

The iteration is OSQP's with P = I and sigma = 0 (so x drops out of the recursion):

    x~ = (I + A^T R A)^-1 (y + A^T R (z - u))        R = diag(rho, rho * eq_scale on equality rows)
    zr = alpha A x~ + (1 - alpha) z
    z  = Proj_K(zr + u);  u = u + zr - z              (u is the scaled dual; lambda = R u)

``(I + A^T R A)`` is factored by Cholesky once per value of rho and kept (across calls and across the
sampler's denoising steps), so an iteration costs one or two small matrix products and a clamp.
Every ``check_every`` (25) iterations the primal and dual residuals are measured per instance (OSQP's
relative criteria, ``eps_abs = eps_rel = 1e-9`` in float64) and rho is adapted (OSQP's rule, on a grid of
quarter decades so that factorizations are reused). When K has no ball rows, an instance whose relative
residuals are below ``polish_start`` (1e-2) is *polished*: the active rows are guessed from (z, lambda),
the equality-constrained projection on them is solved (augmented Lagrangian with a per-instance Cholesky
factor of I + rho A_act^T A_act), and the guess is corrected up to ``polish_rounds`` times (two
primal-dual active-set steps, in which violated rows join and rows with a multiplier of the wrong sign
leave, then one row at a time, which does not fall into their cycles). An instance whose KKT conditions then hold to
``polish_tol`` (1e-9 relative) is exact to round-off and leaves the batch; a failed polish is retried
once that instance's residuals have dropped tenfold. An instance also leaves when its residuals meet
the tolerance, and one whose point already lies in the set is returned unchanged without iterating.
After ``max_iter`` (4000) iterations the rest return their last ADMM iterate (``SolveInfo.unfinished``
counts them). One-variable problems (bounds on a single entry) are solved in closed form by a clamp.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from dmpc.constraints.cones import ball_norm, project_ball
from dmpc.constraints.matrix_solver import MatrixSolver


@dataclass(frozen=True)
class BallRows:
    """Groups of rows whose values must lie in a p-norm ball: ``rows[g]`` are the k rows of group g."""

    rows: np.ndarray  # (g, k) int, row indices into A
    p: float


@dataclass(frozen=True)
class AdmmSettings:
    """Iteration limits and tolerances of :class:`BatchedADMM` (defaults suit well-scaled projections)."""

    rho: float = 1.0  # initial step size (rows of A are expected to have unit norm)
    alpha: float = 1.6  # over-relaxation
    eq_scale: float = 1e3  # rho multiplier on equality rows, as in OSQP
    max_iter: int = 4000
    check_every: int = 25
    eps_abs: float = 1e-9  # residual tolerance (float64), per instance
    eps_rel: float = 1e-9
    adaptive_rho: bool = True
    polish: bool = True
    polish_rho: float = 1e6  # augmented-Lagrangian penalty of the polish solve
    polish_iters: int = 8  # augmented-Lagrangian steps per active-set guess (stops early)
    polish_rounds: int = 10  # active-set corrections per polish (two full steps, then one row at a time)
    polish_tol: float = 1e-9  # KKT tolerance of a polished solution, relative to 1 + max|y|
    polish_start: float = 1e-2  # polish an instance once its relative residuals are below this
    warm_start: bool = True  # start from the last call's (z, u) when the batch size matches


@dataclass
class SolveInfo:
    """What the last :meth:`BatchedADMM.solve` did (for tests and benchmarks)."""

    iterations: int = 0
    inside: int = 0  # instances already in the set (returned unchanged)
    polished: int = 0  # instances finished by polishing (exact)
    converged: int = 0  # instances finished by the residual test
    unfinished: int = 0  # instances that hit max_iter
    rho: float = 0.0


@dataclass
class _Factor:
    R: torch.Tensor  # (m,)
    Kinv: torch.Tensor  # (n, n)  (I + A^T R A)^-1
    KAt: torch.Tensor  # (n, m)  Kinv A^T
    step: torch.Tensor  # (m, m) diag(R) A Kinv A^T  (z-form)  or  (m, n) diag(R) A Kinv  (x-form)


@dataclass
class _Const:
    A: torch.Tensor  # (m, n)
    eq: torch.Tensor  # (m,) bool
    ball_idx: list[torch.Tensor]  # (g, k) per ball kind
    pair_row: torch.Tensor  # for K = A^T W A: nonzero products a_ri a_rj, their row r,
    pair_pos: torch.Tensor  # their flat position i * n + j,
    pair_val: torch.Tensor  # and their value


@dataclass
class _Cone:
    """Per-instance data of K: bounds (N, m) and, per ball kind, centers (N, g, k) and radii (N, g)."""

    lo: torch.Tensor
    hi: torch.Tensor
    ps: list[float]
    idx: list[torch.Tensor]
    centers: list[torch.Tensor]
    radii: list[torch.Tensor]

    def subset(self, keep: torch.Tensor) -> _Cone:
        return _Cone(self.lo[keep], self.hi[keep], self.ps, self.idx, [c[keep] for c in self.centers],
                     [r[keep] for r in self.radii])


@dataclass
class _Warm:
    z: torch.Tensor
    u: torch.Tensor
    level: int


@dataclass
class BatchedADMM(MatrixSolver[_Const]):
    """Projection onto {x : A x in K} for batches of points sharing A and the cone structure."""

    A: np.ndarray  # (m, n) float64
    eq: np.ndarray  # (m,) bool: equality rows
    balls: Sequence[BallRows] = ()
    settings: AdmmSettings = field(default_factory=AdmmSettings)
    info: SolveInfo = field(default_factory=SolveInfo)
    _factors: dict[tuple[str, int], _Factor] = field(default_factory=dict, repr=False)
    _consts: dict[str, _Const] = field(default_factory=dict, repr=False)
    _warm: dict[tuple[str, int], _Warm] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        self._set_matrix(self.A)
        self.eq = np.asarray(self.eq, dtype=bool)
        if self.eq.shape != (self.m,):
            raise ValueError(f"eq must be (m,) = ({self.m},); got shape {self.eq.shape}")
        self.balls = tuple(self.balls)
        self.x_form = self.m > 2 * self.n  # tall A: iterate through x (2mn) rather than z (m^2)
        self.dense = np.count_nonzero(self.A) > 0.2 * self.A.size  # how the polish forms A^T W A

    # -- cached device constants ----------------------------------------------------------------
    def _build_const(self, device: torch.device) -> _Const:
        def t(a: np.ndarray, dtype: torch.dtype = torch.float64) -> torch.Tensor:
            return torch.as_tensor(a, dtype=dtype, device=device)
        r, j = np.nonzero(self.A)
        # every ordered pair (j1, j2) of nonzeros in the same row
        starts = np.searchsorted(r, np.arange(self.m))
        counts = np.bincount(r, minlength=self.m)
        pr, pi, pj = [], [], []
        for row in range(self.m):
            cols = j[starts[row]:starts[row] + counts[row]]
            pr.append(np.full(cols.size ** 2, row))
            pi.append(np.repeat(cols, cols.size))
            pj.append(np.tile(cols, cols.size))
        pr_a, pi_a, pj_a = (np.concatenate(v) if v else np.zeros(0, int) for v in (pr, pi, pj))
        return _Const(A=t(self.A), eq=t(self.eq, torch.bool),
                      ball_idx=[t(ball.rows, torch.long) for ball in self.balls],
                      pair_row=t(pr_a, torch.long), pair_pos=t(pi_a * self.n + pj_a, torch.long),
                      pair_val=t(self.A[pr_a, pi_a] * self.A[pr_a, pj_a]))

    def _factor(self, device: torch.device, level: int) -> _Factor:
        key = (str(device), level)
        if key not in self._factors:
            A, eq = self._const(device).A, self._const(device).eq
            rho = 10.0 ** (level / 4.0)
            R = torch.where(eq, rho * self.settings.eq_scale, rho).to(torch.float64)
            K = torch.eye(self.n, dtype=torch.float64, device=device) + A.T @ (R[:, None] * A)
            Kinv = torch.cholesky_inverse(torch.linalg.cholesky(K))
            KAt = Kinv @ A.T
            step = R[:, None] * KAt.T if self.x_form else R[:, None] * (A @ KAt)
            self._factors[key] = _Factor(R=R, Kinv=Kinv, KAt=KAt, step=step)
        return self._factors[key]

    # -- the cone -------------------------------------------------------------------------------
    def _project_cone(self, v: torch.Tensor, cone: _Cone) -> torch.Tensor:
        z = torch.clamp(v, cone.lo, cone.hi)
        for p, idx, c, r in zip(cone.ps, cone.idx, cone.centers, cone.radii, strict=True):
            w = project_ball(v[:, idx] - c, r, p) + c
            z[:, idx.reshape(-1)] = w.reshape(v.shape[0], -1)
        return z

    def _cone(self, lo: torch.Tensor, hi: torch.Tensor, center: torch.Tensor | None,
              radius: torch.Tensor | None) -> _Cone:
        ball_idx = self._const(lo.device).ball_idx
        if ball_idx and (center is None or radius is None):
            raise ValueError("center and radius are needed when K has ball rows")
        centers = [center[:, idx] for idx in ball_idx] if center is not None else []
        radii = [radius[:, idx[:, 0]] for idx in ball_idx] if radius is not None else []
        return _Cone(lo=lo, hi=hi, ps=[b.p for b in self.balls], idx=ball_idx, centers=centers, radii=radii)

    # -- solve ----------------------------------------------------------------------------------
    def solve(self, y: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor,
              center: torch.Tensor | None = None, radius: torch.Tensor | None = None) -> torch.Tensor:
        """(N, n) float64 points -> (N, n) projections. ``lo``/``hi``/``center``/``radius`` are (N, m)."""
        if self.n == 1 and not self.balls:
            return self._solve_scalar(y, lo, hi)
        s = self.settings
        device = y.device
        N = y.shape[0]
        C = self._const(device)
        A = C.A
        cone = self._cone(lo, hi, center, radius)
        info = SolveInfo()
        level = round(4 * math.log10(s.rho))
        warm = self._warm.get((str(device), N)) if s.warm_start else None
        if warm is not None:
            z, u, level = warm.z.clone(), warm.u.clone(), warm.level
        else:
            z = self._project_cone(y @ A.T, cone)
            u = torch.zeros_like(z)
        z_all, u_all = z.clone(), u.clone()
        x_out = y.clone()
        live = torch.arange(N, device=device)  # instances still iterating
        p_thr = torch.full((N,), s.polish_start, dtype=torch.float64, device=device)  # per-instance polish gate
        # points that already lie in the set are their own projection
        inside = self._inside(y @ A.T, cone, s.polish_tol * (1.0 + y.abs().amax(-1)))
        if bool(inside.any()):
            info.inside = int(inside.sum())
            keep = ~inside
            live, z, u, yl, cone = live[keep], z[keep], u[keep], y[keep], cone.subset(keep)
            p_thr = p_thr[keep]
        else:
            yl = y
        can_polish = s.polish and not self.balls
        F = self._factor(device, level)
        c = yl @ F.Kinv
        cA = yl @ F.KAt
        At = A.T
        it = 0
        while it < s.max_iter and live.numel() > 0:
            steps = min(s.check_every, s.max_iter - it)
            w = z - u
            for _ in range(steps):
                w = z - u
                zt = torch.addmm(c, w, F.step) @ At if self.x_form else torch.addmm(cA, w, F.step)
                zr = torch.lerp(z, zt, s.alpha)
                v = zr + u
                z = self._project_cone(v, cone)
                u = v - z
            it += steps
            # residuals of the last iteration, per live instance
            x = c + (w * F.R) @ F.KAt.T
            Ax = x @ At
            Atl = (u * F.R) @ A
            r_p = (Ax - z).abs().amax(-1)
            r_d = (x - yl + Atl).abs().amax(-1)
            n_p = torch.maximum(Ax.abs().amax(-1), z.abs().amax(-1))
            n_d = torch.maximum(torch.maximum(x.abs().amax(-1), yl.abs().amax(-1)), Atl.abs().amax(-1))
            finished = (r_p <= s.eps_abs + s.eps_rel * n_p) & (r_d <= s.eps_abs + s.eps_rel * n_d)
            if can_polish:
                rel = torch.maximum(r_p / (1.0 + n_p), r_d / (1.0 + n_d))
                near = (rel <= p_thr) | (it >= s.max_iter)
                near_idx = torch.nonzero(near & ~finished).squeeze(-1)
                if near_idx.numel() > 0:
                    xp, ok = self._polish(yl[near_idx], z[near_idx], u[near_idx] * F.R, cone.lo[near_idx],
                                          cone.hi[near_idx])
                    info.polished += int(ok.sum())
                    x[near_idx[ok]] = xp[ok]
                    finished[near_idx[ok]] = True
                    # a failed polish is retried once the residuals have dropped tenfold
                    p_thr[near_idx] = torch.minimum(p_thr[near_idx], 0.1 * rel[near_idx])
            if it >= s.max_iter:
                info.unfinished = int((~finished).sum())
                finished = torch.ones_like(finished)
            if bool(finished.any()):
                done = live[finished]
                x_out[done] = x[finished]
                z_all[done] = z[finished]
                u_all[done] = u[finished]
                keep = ~finished
                live = live[keep]
                if live.numel() == 0:
                    break
                z, u, c, cA, yl, p_thr = z[keep], u[keep], c[keep], cA[keep], yl[keep], p_thr[keep]
                cone = cone.subset(keep)
                r_p, r_d, n_p, n_d = r_p[keep], r_d[keep], n_p[keep], n_d[keep]
            if s.adaptive_rho:
                rp = float((r_p / n_p.clamp_min(1e-30)).amax())
                rd = float((r_d / n_d.clamp_min(1e-30)).amax())
                if rp > 0 and rd > 0:
                    new_level = max(-24, min(24, level + round(2 * math.log10(rp / rd))))
                    if abs(new_level - level) >= 2:
                        u = u * 10.0 ** ((level - new_level) / 4.0)
                        level = new_level
                        F = self._factor(device, level)
                        c = yl @ F.Kinv
                        cA = yl @ F.KAt
        info.iterations = it
        info.converged = N - info.inside - info.polished - info.unfinished
        info.rho = 10.0 ** (level / 4.0)
        self.info = info
        if s.warm_start:
            self._warm[(str(device), N)] = _Warm(z=z_all, u=u_all, level=level)
        return x_out

    def _inside(self, v: torch.Tensor, cone: _Cone, tol: torch.Tensor) -> torch.Tensor:
        """(N,) bool: the row values ``v`` lie in K up to ``tol``."""
        ok = ((v >= cone.lo - tol[:, None]) & (v <= cone.hi + tol[:, None])).all(-1)
        for p, idx, c, r in zip(cone.ps, cone.idx, cone.centers, cone.radii, strict=True):
            ok &= (ball_norm(v[:, idx] - c, p) <= r + tol[:, None]).all(-1)
        return ok

    def _solve_scalar(self, y: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
        """n == 1: every row bounds a * x; the projection clamps x to the intersection of the intervals."""
        a = self._const(y.device).A[:, 0]
        pos = a > 0
        lower = torch.where(pos, lo / a, hi / a).amax(-1)
        upper = torch.where(pos, hi / a, lo / a).amin(-1)
        self.info = SolveInfo(converged=y.shape[0])
        return torch.minimum(torch.maximum(y[:, 0], lower), upper)[:, None]

    # -- polishing ------------------------------------------------------------------------------
    def _polish(self, y: torch.Tensor, z: torch.Tensor, lam: torch.Tensor, lo: torch.Tensor,
                hi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Exact projection from an active-set guess, corrected a few times; (x, KKT holds) per instance.

        First guess (OSQP's rule): lower-active if ``z - lo < -lambda``, upper-active if
        ``hi - z < lambda``, and every equality row. After each solve, violated rows join and rows whose
        multiplier has the wrong sign leave; an instance is accepted when neither happens.
        """
        s = self.settings
        C = self._const(y.device)
        eq = C.eq
        lower = (z - lo < -lam) & ~eq
        upper = (hi - z < lam) & ~eq
        tol = s.polish_tol * (1.0 + y.abs().amax(-1))
        x_out = y.clone()
        ok_out = torch.zeros(y.shape[0], dtype=torch.bool, device=y.device)
        pend = torch.arange(y.shape[0], device=y.device)
        for round_ in range(s.polish_rounds):
            yp, lp, up, lop, hip, tp = y[pend], lower[pend], upper[pend], lo[pend], hi[pend], tol[pend, None]
            x, mu, solved = self._solve_active(yp, lp, up, lop, hip, tp)
            ax = x @ C.A.T
            over = (ax - hip > tp) & ~up
            under = (lop - ax > tp) & ~lp
            wrong_up = up & (mu < -tp)
            wrong_lo = lp & (mu > tp)
            ok = solved & ~(over | under | wrong_up | wrong_lo).any(-1)
            x_out[pend[ok]] = x[ok]
            ok_out[pend[ok]] = True
            if round_ < 2:  # primal-dual active-set step: every violated row joins, every wrong sign leaves
                upper[pend] = (up & ~wrong_up) | over
                lower[pend] = (lp & ~wrong_lo) | under
            else:  # that step can cycle; from here change one row: add the most violated, else drop the worst
                viol = torch.where(over, ax - hip, torch.where(under, lop - ax, torch.zeros_like(ax)))
                wrong = torch.where(wrong_up, -mu, torch.where(wrong_lo, mu, torch.zeros_like(mu)))
                add = viol.amax(-1, keepdim=True) > 0
                pick = torch.where(add, viol, wrong).argmax(-1, keepdim=True)
                one = torch.zeros_like(up).scatter_(-1, pick, True)
                upper[pend] = torch.where(add, up | (one & over), up & ~(one & wrong_up))
                lower[pend] = torch.where(add, lp | (one & under), lp & ~(one & wrong_lo))
            pend = pend[~ok]
            if pend.numel() == 0:
                break
        return x_out, ok_out

    def _solve_active(self, y: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor, lo: torch.Tensor,
                      hi: torch.Tensor, tol: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """min 1/2||x - y||^2 s.t. active rows at their bound; (x, multipliers, factor and solve ok)."""
        s = self.settings
        C = self._const(y.device)
        N, n = y.shape
        act = lower | upper | C.eq
        b = torch.where(act, torch.where(lower, lo, hi), torch.zeros_like(lo))
        W = act.to(torch.float64)
        rp = s.polish_rho
        if self.dense:  # A^T W A as a batched product
            AtWA = (C.A.T[None] * W[:, None, :]) @ C.A
        else:  # sparse A (joint problems over many steps): sum the nonzero products row by row
            AtWA = torch.zeros(N, n * n, dtype=torch.float64, device=y.device)
            AtWA.index_add_(1, C.pair_pos, W[:, C.pair_row] * C.pair_val)
            AtWA = AtWA.view(N, n, n)
        K = torch.eye(n, dtype=torch.float64, device=y.device) + rp * AtWA
        L, bad = torch.linalg.cholesky_ex(K)
        if n <= 32:  # small: one explicit inverse, then cheap batched products
            Kinv = torch.cholesky_inverse(L)
            solve = lambda r: (Kinv @ r.unsqueeze(-1)).squeeze(-1)  # noqa: E731
        else:
            solve = lambda r: torch.cholesky_solve(r.unsqueeze(-1), L).squeeze(-1)  # noqa: E731
        mu = torch.zeros_like(lo)
        x = y
        for _ in range(s.polish_iters):
            x = solve(y + ((rp * b - mu) * W) @ C.A)
            res = W * (x @ C.A.T - b)
            mu = mu + rp * res
            if bool((res.abs() <= 1e-3 * tol).all()):
                break
        solved = (bad == 0) & torch.isfinite(x).all(-1) & (res.abs() <= tol).all(-1)
        return x, mu, solved
