"""Diffusion-MPC sampling (the paper's Algorithm 1): where model, scheduler, reward and constraints meet.

Shapes:

    E  environments planned at once (one initial state each)
    N  candidates per environment
    B  = E * N, the one batch every step runs on; row b = e * N + n (environment-major)
    H, D  trajectory length and per-step width (``Layout.dim``), S = number of state columns

Every tensor that leaves or enters this module is in physical units. The scheduler's math runs in
the model's normalized space, so each reverse step is wrapped in normalize / unnormalize.

Reward guidance. The paper's update tau <- tau + lambda * Sigma_k * grad R(tau) is defined in the
diffusion (normalized) space, x = (tau - offset) / scale with a diagonal ``scale`` (D,). There
grad_x R = scale * grad_tau R, and the step dx = lambda Sigma_k scale grad_tau R is, in physical
units, d tau = scale * dx:

    tau <- tau + lambda * Sigma_k * scale**2 * grad_tau R(tau)

i.e. the physical covariance of the reverse transition is diag(scale**2) * Sigma_k.
Sigma_k = ``scheduler.posterior_variance(k)`` is the variance of q(x_prev | x_k, x_0); it is 0 on
the step that lands on x_0, so the last step is never guided (its reward gradient is not computed).

Warm starts. A warm start is the previous plan shifted in time; only its first ``warm_rows`` rows
are real, the rest is padding the shift left behind (with H = 11 and D = 3, 8 of the 12 rows).
Noised to step K-m = 3 of 10 and denoised for 3 steps, a padded tail of repeated rows is never
regrown into a gait and the robot stops. With ``warm_tail="prior"`` (the default) the sampler
fills those rows with the model's own x0 prediction from pure noise at the first step of the
full schedule, the initial state imposed and the first step's guidance applied (one extra model
call on E rows and one reward gradient); with ``"repeat"`` the padding is kept as given.
On the Go2 prior, m = 7 warm starts walk only with the prior's tail (docs/runtime.md).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import torch

from dmpc.constraints.base import ConstraintSet, all_finite
from dmpc.diffusion.denoiser import DenoiserWrapper
from dmpc.diffusion.schedulers import DDIMScheduler, DDPMScheduler
from dmpc.errors import DmpcError, NonFiniteError
from dmpc.layout import Layout, Trajectory


class NonFinitePlanError(NonFiniteError):
    """The model, the reward or its gradient produced NaN/inf while planning; callers fall back."""


class RewardResult(Protocol):
    """What a reward callable returns: ``total`` (B,) and ``terms`` name -> (B,)."""

    total: torch.Tensor
    terms: dict[str, torch.Tensor]


RewardFn = Callable[[Trajectory], Any]  # returns an object satisfying RewardResult
WarmTail = Literal["prior", "repeat"]
WARM_TAILS: tuple[str, ...] = ("prior", "repeat")


@dataclass
class PlanResult:
    """The outcome of one ``DiffusionSampler.plan`` call (physical units, E environments, N candidates)."""

    trajectory: torch.Tensor  # (E, H, D) best candidate per environment
    reward: torch.Tensor  # (E,) its total reward
    reward_terms: dict[str, torch.Tensor]  # name -> (E,) its per-term rewards
    violation: torch.Tensor  # (E,) its constraint violation (0 when no constraint set)
    candidates: torch.Tensor  # (E, N, H, D) all final candidates
    candidate_rewards: torch.Tensor  # (E, N) their total rewards
    candidate_terms: dict[str, torch.Tensor] = field(default_factory=dict)  # name -> (E, N)
    candidate_violation: torch.Tensor | None = None  # (E, N)
    best_index: torch.Tensor | None = None  # (E,) long, argmax of candidate_rewards
    steps: int = 0  # denoising steps actually run (= model calls)
    timesteps: tuple[int, ...] = ()  # the diffusion steps k visited, in order


class DiffusionSampler:
    """Reward-guided, constraint-projected diffusion sampling of E x N candidate trajectories.

    Args:
        wrapper: the denoiser with its normalizer (physical-units model).
        scheduler: a DDPMScheduler or DDIMScheduler trained with the same K as the model.
        reward: ``reward(Trajectory) -> result`` with ``result.total`` (B,) and ``result.terms``.
        constraints: the set C projected onto after each step; None for no constraints.
        layout, dt: how trajectories are read (passed to the reward inside a Trajectory).
        n_candidates: N per environment.
        guidance_scale: lambda >= 0.
        guidance: apply the reward-gradient step (2). Off: rewards are used for ranking only.
        projection: project onto ``constraints`` (3); has no effect when ``constraints`` is None.

    The model is used as it is (call ``.eval()`` on it first when it has dropout or batch norm).
    """

    def __init__(
        self,
        wrapper: DenoiserWrapper,
        scheduler: DDPMScheduler | DDIMScheduler,
        reward: RewardFn,
        constraints: ConstraintSet | None,
        layout: Layout,
        dt: float,
        *,
        n_candidates: int = 16,
        guidance_scale: float = 1.0,
        guidance: bool = True,
        projection: bool = True,
        warm_tail: WarmTail = "prior",
    ) -> None:
        if layout.dim != wrapper.dim:
            raise DmpcError(f"layout has D = {layout.dim} columns but the model was built for {wrapper.dim}")
        if not isinstance(n_candidates, int) or isinstance(n_candidates, bool) or n_candidates < 1:
            raise DmpcError(f"n_candidates must be a positive integer, got {n_candidates!r}")
        if not (math.isfinite(guidance_scale) and guidance_scale >= 0.0):
            raise DmpcError(f"guidance_scale must be a finite number >= 0, got {guidance_scale}")
        if not callable(reward):
            raise DmpcError("reward must be callable: reward(Trajectory) -> result with .total and .terms")
        if constraints is not None and not (callable(getattr(constraints, "project", None))
                                            and callable(getattr(constraints, "violation", None))):
            raise DmpcError(f"constraints must be a ConstraintSet (project, violation) or None, "
                            f"got {type(constraints).__name__}")
        if warm_tail not in WARM_TAILS:
            raise DmpcError(f"warm_tail must be one of {', '.join(WARM_TAILS)}, got {warm_tail!r}")
        state_idx = layout.indices("state")
        if not state_idx:
            raise DmpcError("layout has no state fields; the initial state cannot be imposed")
        self.warm_tail = warm_tail
        self.wrapper = wrapper
        self.scheduler = scheduler
        self.reward = reward
        self.constraints = constraints
        self.layout = layout
        self.dt = float(dt)
        self.n_candidates = n_candidates
        self.guidance_scale = float(guidance_scale)
        self.guidance = bool(guidance)
        self.projection = bool(projection)
        self.state_dim = len(state_idx)
        contiguous = state_idx == list(range(state_idx[0], state_idx[0] + len(state_idx)))
        self._state_cols: slice | list[int] = (slice(state_idx[0], state_idx[-1] + 1) if contiguous
                                              else state_idx)

    # -- helpers --------------------------------------------------------------------------------
    @property
    def horizon(self) -> int:
        return self.wrapper.horizon

    def _impose_s0(self, tau: torch.Tensor, s0_rep: torch.Tensor) -> torch.Tensor:
        """(B, H, D) with tau[:, 0, state columns] := s0 (in place; returns tau)."""
        tau[:, 0, self._state_cols] = s0_rep
        return tau

    def _evaluate(self, tau: torch.Tensor, k: torch.Tensor | None) -> Any:
        out = self.reward(Trajectory(tau, self.layout, self.dt, k))
        total = getattr(out, "total", None)
        if not isinstance(total, torch.Tensor) or total.shape != (tau.shape[0],):
            got = tuple(total.shape) if isinstance(total, torch.Tensor) else type(total).__name__
            raise DmpcError(f"reward must return an object whose .total is shaped ({tau.shape[0]},), got {got}")
        return out

    def _reward_grad(self, tau: torch.Tensor, k_prev: torch.Tensor) -> torch.Tensor:
        """(B, H, D) -> (B, H, D) grad_tau R(tau), physical units, on a detached leaf."""
        with torch.enable_grad():
            leaf = tau.detach().requires_grad_(True)
            total = self._evaluate(leaf, k_prev).total
            if not total.requires_grad:
                raise DmpcError("guidance is on but the reward does not depend differentiably on the trajectory")
            (grad,) = torch.autograd.grad(total.sum(), leaf, allow_unused=True)
        return torch.zeros_like(tau) if grad is None else grad

    def apply_guidance(self, tau: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Step (2) after the reverse step from ``k``: tau + lambda * Sigma_k * scale**2 * grad_tau R(tau).

        ``tau`` (B, H, D) is physical, at noise level prev_timestep(k) (passed to the reward as
        ``Trajectory.k``). Returns the updated trajectory and a 0-dim bool tensor, True when the
        gradient is finite (no host sync). Where Sigma_k = 0 the reward is not evaluated.
        """
        sigma_k = self.scheduler.posterior_variance(k)
        finite = torch.ones((), dtype=torch.bool, device=tau.device)
        if sigma_k <= 0.0 or self.guidance_scale == 0.0:
            return tau, finite
        k_prev = torch.full((tau.shape[0],), self.scheduler.prev_timestep(k), dtype=torch.long, device=tau.device)
        grad = self._reward_grad(tau, k_prev)  # (B, H, D)
        step = (self.guidance_scale * sigma_k) * self.wrapper.scale.square()  # (D,) physical covariance * lambda
        return tau + step * grad, torch.isfinite(grad).all()

    def prior_tail(self, s0: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
        """(E, S) -> (B, H, D) normalized: the model's x0 prediction from noise at the schedule's first step.

        One prediction per environment (the model runs on E rows, not B), the initial state imposed on
        row 0 of the noise so that it continues from it, repeated for the N candidates; with guidance
        on, each candidate then takes that first step's guidance update (Sigma_k of the noisiest step).
        Used to fill the rows of a warm start that the shifted plan does not cover.
        """
        wrapper, N = self.wrapper, self.n_candidates
        E, H, D = s0.shape[0], self.horizon, self.layout.dim
        noise = torch.randn((E, H, D), generator=generator, device=s0.device, dtype=wrapper.dtype)
        x = wrapper.normalize(self._impose_s0(wrapper.unnormalize(noise), s0.to(wrapper.dtype)))
        k = self.scheduler.timesteps_from(0)[0]
        x0 = wrapper.model(x, torch.full((E,), k, dtype=torch.long, device=s0.device)).repeat_interleave(N, dim=0)
        if self.guidance:  # the first step's guidance, so the tail is not blind to the task
            x0 = wrapper.normalize(self.apply_guidance(wrapper.unnormalize(x0), k)[0])
        return x0

    def _check_inputs(self, s0: torch.Tensor, warm_start: torch.Tensor | None, skip_steps: int,
                      generator: torch.Generator | None, warm_rows: int | None = None) -> None:
        if s0.ndim != 2 or s0.shape[1] != self.state_dim or s0.shape[0] < 1:
            raise DmpcError(f"s0 must be (E, {self.state_dim}) (the layout's state columns), got {tuple(s0.shape)}")
        if s0.device != self.wrapper.device:
            raise DmpcError(f"s0 is on {s0.device} but the model is on {self.wrapper.device}")
        if generator is not None and generator.device.type != s0.device.type:
            raise DmpcError(f"generator is on {generator.device} but s0 is on {s0.device}")
        if warm_start is None:
            if skip_steps != 0:
                raise DmpcError(f"skip_steps = {skip_steps} needs a warm_start trajectory")
        elif warm_start.shape != (s0.shape[0], self.horizon, self.layout.dim):
            raise DmpcError(f"warm_start must be (E, H, D) = ({s0.shape[0]}, {self.horizon}, {self.layout.dim}), "
                            f"got {tuple(warm_start.shape)}")
        if warm_rows is not None and (isinstance(warm_rows, bool) or not isinstance(warm_rows, int)
                                      or not 1 <= warm_rows <= self.horizon):
            raise DmpcError(f"warm_rows must be an integer in 1..{self.horizon}, got {warm_rows!r}")

    # -- Algorithm 1 ----------------------------------------------------------------------------
    @torch.no_grad()
    def plan(self, s0: torch.Tensor, warm_start: torch.Tensor | None = None, skip_steps: int = 0,
             generator: torch.Generator | None = None, warm_rows: int | None = None) -> PlanResult:
        """Plan from initial states ``s0`` (E, S); optionally warm-start from ``warm_start`` (E, H, D).

        ``skip_steps`` = m: the number of the scheduler's ``num_inference_steps`` reverse steps that
        the warm start replaces; the given trajectory is noised to ``scheduler.timesteps_from(m)[0]``
        and the remaining ``num_inference_steps - m`` steps run. (Shifting the previous plan in
        time is the caller's job.) ``warm_rows``: how many leading rows of the warm start are real
        (None: all); with ``warm_tail="prior"`` the others are replaced by :meth:`prior_tail`.
        A seeded ``generator`` (on s0's device) makes the plan repeatable.
        Raises NonFinitePlanError when the model, the reward or its gradient goes NaN/inf.
        """
        self._check_inputs(s0, warm_start, skip_steps, generator, warm_rows)
        wrapper, sch, N = self.wrapper, self.scheduler, self.n_candidates
        E, H, D = s0.shape[0], self.horizon, self.layout.dim
        B = E * N
        device, dtype = s0.device, wrapper.dtype
        timesteps = sch.timesteps_from(skip_steps)
        s0_rep = s0.to(dtype).repeat_interleave(N, dim=0)  # (B, S)
        guide = self.guidance and self.guidance_scale > 0.0
        project = self.projection and self.constraints is not None
        ok_model = torch.ones((), dtype=torch.bool, device=device)
        ok_grad = torch.ones((), dtype=torch.bool, device=device)

        # 0. initialise tau^K: N(0, I) in normalized space, or the warm start noised to timesteps[0]
        noise = torch.randn((B, H, D), generator=generator, device=device, dtype=dtype)
        if warm_start is None:
            x = noise
        else:
            x0_warm = wrapper.normalize(warm_start.to(dtype)).repeat_interleave(N, dim=0)  # (B, H, D)
            if warm_rows is not None and warm_rows < H and self.warm_tail == "prior":  # 0a. regrow the tail
                x0_warm = torch.cat([x0_warm[:, :warm_rows], self.prior_tail(s0, generator)[:, warm_rows:]], 1)
            x = sch.add_noise(x0_warm, noise, timesteps[0])
        tau = self._impose_s0(wrapper.unnormalize(x), s0_rep)  # (B, H, D) physical

        for k in timesteps:
            k_vec = torch.full((B,), k, dtype=torch.long, device=device)
            # 1. reverse step: x0 prediction by the model, then the scheduler's k -> k_prev update
            x_k = wrapper.normalize(tau)  # (B, H, D) normalized
            x0_pred = wrapper.model(x_k, k_vec)  # (B, H, D) normalized
            ok_model &= all_finite(x0_pred)
            tau = wrapper.unnormalize(sch.step(x0_pred, k, x_k, generator))  # (B, H, D) physical, step k_prev

            # 2. reward guidance: tau += lambda * Sigma_k * scale^2 * grad R(tau)   (skipped where Sigma_k = 0)
            if guide:
                tau, finite = self.apply_guidance(tau, k)
                ok_grad &= finite

            # 3. projection onto C
            if project:
                try:
                    tau = self.constraints.project(tau)  # type: ignore[union-attr]
                except Exception as exc:  # a solver choking on NaN input is a non-finite plan, not a bug
                    if not bool((ok_model & ok_grad & torch.isfinite(tau).all()).item()):
                        raise NonFinitePlanError(f"plan went NaN/inf before the projection at step {k}") from exc
                    raise

            # 4. re-impose the initial state on the state columns of step 0
            tau = self._impose_s0(tau.clone() if project else tau, s0_rep)

        # 5. rank the N candidates of each environment by R(tau^0)
        out = self._evaluate(tau, None)
        total = out.total.detach()
        flags = torch.stack([ok_model, ok_grad, all_finite(tau), all_finite(total)]).tolist()
        if not all(flags):
            where = ["the model's x0 prediction", "the reward gradient", "the trajectory", "the reward"]
            bad = ", ".join(w for w, f in zip(where, flags, strict=True) if not f)
            raise NonFinitePlanError(f"plan produced NaN/inf in {bad} (steps {timesteps})")
        cand = tau.view(E, N, H, D)
        cand_r = total.view(E, N)
        best = cand_r.argmax(dim=1)  # (E,)
        rows = torch.arange(E, device=device)
        cand_terms: dict[str, torch.Tensor] = {}
        for name, v in dict(getattr(out, "terms", None) or {}).items():
            if not isinstance(v, torch.Tensor) or v.shape != (B,):
                raise DmpcError(f"reward term '{name}' must be a ({B},) tensor, got "
                                f"{tuple(v.shape) if isinstance(v, torch.Tensor) else type(v).__name__}")
            cand_terms[name] = v.detach().view(E, N)
        if self.constraints is not None:
            cand_v = self.constraints.violation(tau).view(E, N)
        else:
            cand_v = torch.zeros((E, N), dtype=dtype, device=device)
        return PlanResult(
            trajectory=cand[rows, best],
            reward=cand_r[rows, best],
            reward_terms={name: v[rows, best] for name, v in cand_terms.items()},
            violation=cand_v[rows, best],
            candidates=cand,
            candidate_rewards=cand_r,
            candidate_terms=cand_terms,
            candidate_violation=cand_v,
            best_index=best,
            steps=len(timesteps),
            timesteps=tuple(timesteps),
        )
