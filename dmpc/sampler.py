"""Diffusion-MPC sampling (the paper's Algorithm 1): where model, scheduler, reward and constraints meet.

Shapes:

    E  environments planned at once (one initial state each)
    N  candidates per environment
    B  = E * N, the one batch every step runs on; row b = e * N + n (environment-major)
    L, D  trajectory length (rows) and per-step width (``Layout.dim``), S = number of state columns
    H  = L - 1, the planner horizon: the steps planned after the current one (row 0)

Every tensor that leaves or enters this module is in physical units. The scheduler's math runs in
the model's normalized space, so each reverse step is wrapped in normalize / unnormalize.

Reward guidance (``guidance_mode``). Three ways to push the N candidates up the reward:

``x0`` (the default). At every reverse step but the last, the model's x0 prediction is moved up the
reward before the scheduler uses it: x0_hat <- x0_hat + lambda_k * d, with d the ascent direction of R
evaluated on x0_hat (s0 imposed), in normalized space; ``guidance_substeps`` such moves per step,
each with a fresh gradient. The scheduler then mixes the edited x0_hat into x_{k-1}, and the next
model call turns an edit of the states into actions that fit them: a state reward reaches the
actions through the learned joint model. The last step (landing on x_0) is left unguided unless
``guidance_last_step``, so the plan that is ranked and executed is the model's own prediction and
not an edit of its states that no action backs.
``universal`` (Bansal et al.'s universal guidance). The same, but d is the gradient of R(x0_hat(x_k))
with respect to the model's input x_k, pulled back through the denoiser (one model backward per term
and substep; about 3x the plan cost of ``x0``).
``paper`` (Algorithm 1). After the reverse step, tau <- tau + lambda * Sigma_k * grad R(tau). The
update is defined in normalized space, x = (tau - offset) / scale with a diagonal ``scale`` (D,);
there grad_x R = scale * grad_tau R, so in physical units

    tau <- tau + lambda * Sigma_k * scale**2 * grad_tau R(tau)

Sigma_k = ``scheduler.posterior_variance(k)`` is 0 on the step that lands on x_0, which is never guided.

Direction and size for ``x0`` / ``universal`` (``guidance_norm``): ``term`` (default) normalizes each
weighted term's gradient per candidate to unit length and combines them with shares
|w_i| / sum_j |w_j|, so lambda_k is the length of one move in normalized units (data standard
deviations) whatever the terms' scales; ``total`` normalizes the gradient of the weighted sum;
``none`` uses the raw gradient. lambda_k = ``guidance_scale`` x ``schedule(k)``: ``constant`` (1) or
``sigma`` (sqrt(1 - abar_k), smaller near the data). The entries of the imposed initial state never
move. docs/runtime.md ("Guidance") has the measured effect and cost of every knob.

Warm starts. A warm start is the previous plan shifted in time; only its first ``warm_rows`` rows
are real, the rest is padding the shift left behind (with H = 11 and replan margin 3, 8 of the L = 12 rows).
Noised to step K-m = 3 of 10 and denoised for 3 steps, a padded tail of repeated rows is never
regrown into a gait and the robot stops. With ``warm_tail="prior"`` (the default) the sampler
fills those rows with the model's own x0 prediction from pure noise at the first step of the
full schedule, the initial state imposed and the first step's guidance applied (one extra model
call and the first step's reward gradients, on the E rows, before the copies for the N candidates);
with ``"repeat"`` the padding is kept as given.
On the Go2 prior, m = 7 warm starts walk only with the prior's tail (docs/runtime.md).
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable, Hashable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import torch

from dmpc.constraints.base import ConstraintSet, all_finite
from dmpc.diffusion.compiled import recording
from dmpc.diffusion.denoiser import DenoiserWrapper
from dmpc.diffusion.schedulers import DDIMScheduler, DDPMScheduler
from dmpc.errors import DmpcError, NonFiniteError
from dmpc.layout import Layout, Trajectory
from dmpc.recorded_plan import MAX_ROWS, RECORD_AFTER, PlanRecorder
from dmpc.rewards.composite import RewardShapeError, gradient_problems
from dmpc.rewards.gradient import CHECKED_CALLS, RewardGradient  # also the recorded plan's checks


class NonFinitePlanError(NonFiniteError):
    """The model, the reward or its gradient produced NaN/inf while planning; callers fall back."""


class RewardValues(Protocol):
    """What the sampler needs from a reward's output: ``total`` (B,) and ``terms`` name -> (B,).

    :class:`dmpc.rewards.RewardResult` (what :class:`~dmpc.rewards.CompositeReward` returns) is one.
    """

    total: torch.Tensor
    terms: dict[str, torch.Tensor]


RewardFn = Callable[[Trajectory], Any]  # returns an object satisfying RewardValues
WarmTail = Literal["prior", "repeat"]
WARM_TAILS: tuple[str, ...] = ("prior", "repeat")
GuidanceMode = Literal["x0", "universal", "paper"]
GUIDANCE_MODES: tuple[str, ...] = ("x0", "universal", "paper")
GuidanceNorm = Literal["term", "total", "none"]
GUIDANCE_NORMS: tuple[str, ...] = ("term", "total", "none")
GuidanceSchedule = Literal["constant", "sigma"]
GUIDANCE_SCHEDULES: tuple[str, ...] = ("constant", "sigma")
DEFAULT_GUIDANCE_SCALE: dict[str, float] = {"x0": 5.0, "universal": 5.0, "paper": 1.0}


@dataclass
class PlanResult:
    """The outcome of one ``DiffusionSampler.plan`` call (physical units, E environments, N candidates)."""

    trajectory: torch.Tensor  # (E, L, D) best candidate per environment
    reward: torch.Tensor  # (E,) its total reward
    reward_terms: dict[str, torch.Tensor]  # name -> (E,) its per-term rewards
    violation: torch.Tensor  # (E,) its constraint violation (0 when no constraint set)
    candidates: torch.Tensor  # (E, N, L, D) all final candidates
    candidate_rewards: torch.Tensor  # (E, N) their total rewards
    candidate_terms: dict[str, torch.Tensor] = field(default_factory=dict)  # name -> (E, N)
    candidate_violation: torch.Tensor | None = None  # (E, N)
    best_index: torch.Tensor | None = None  # (E,) long, argmax of candidate_rewards
    steps: int = 0  # denoising steps actually run (= model calls)
    timesteps: tuple[int, ...] = ()  # the diffusion steps k visited, in order
    recording_ms: float = 0.0  # of this call's time, what it spent recording or checking its graph (not planning)


class DiffusionSampler:
    """Reward-guided, constraint-projected diffusion sampling of E x N candidate trajectories.

    Args:
        wrapper: the denoiser with its normalizer (physical-units model).
        scheduler: a DDPMScheduler or DDIMScheduler trained with the same K as the model.
        reward: ``reward(Trajectory) -> result`` with ``result.total`` (B,) and ``result.terms``.
        constraints: the set C projected onto after each step; None for no constraints.
        layout, dt: how trajectories are read (passed to the reward inside a Trajectory).
        n_candidates: N per environment.
        guidance: apply reward guidance. Off: rewards are used for ranking only.
        guidance_mode: ``x0``, ``universal`` or ``paper`` (see the module docstring).
        guidance_scale: lambda >= 0; None: the mode's default (``DEFAULT_GUIDANCE_SCALE``).
        guidance_norm, guidance_schedule, guidance_substeps, guidance_last_step: the ``x0`` /
            ``universal`` knobs (the paper's update ignores them).
        projection: project onto ``constraints`` (3); has no effect when ``constraints`` is None.
        trace_reward_gradient: record the guidance gradient (:mod:`dmpc.rewards.gradient`).
        record_plans: record each kind of plan as one graph and replay it (:mod:`dmpc.recorded_plan`;
            the same plans bit for bit); ``recorder`` is None without.

    When the sampler is built, every reward term is checked for a gradient with respect to the
    trajectory (:func:`dmpc.rewards.composite.gradient_problems`): with guidance on, a term without
    one is refused (DmpcError naming ``rewards.<term>``); with guidance off, a one-line warning.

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
        guidance_scale: float | None = None,
        guidance: bool = True,
        projection: bool = True,
        warm_tail: WarmTail = "prior",
        guidance_mode: GuidanceMode = "x0",
        guidance_norm: GuidanceNorm = "term",
        guidance_schedule: GuidanceSchedule = "constant",
        guidance_substeps: int = 2,
        guidance_last_step: bool = False,
        trace_reward_gradient: bool = False,
        record_plans: bool = False,
    ) -> None:
        if layout.dim != wrapper.dim:
            raise DmpcError(f"layout has D = {layout.dim} columns but the model was built for {wrapper.dim}")
        if not isinstance(n_candidates, int) or isinstance(n_candidates, bool) or n_candidates < 1:
            raise DmpcError(f"n_candidates must be a positive integer, got {n_candidates!r}")
        for what, value, choices in (("guidance_mode", guidance_mode, GUIDANCE_MODES),
                                     ("guidance_norm", guidance_norm, GUIDANCE_NORMS),
                                     ("guidance_schedule", guidance_schedule, GUIDANCE_SCHEDULES)):
            if value not in choices:
                raise DmpcError(f"unknown {what} {value!r}; valid: {', '.join(choices)}")
        if guidance_scale is None:
            guidance_scale = DEFAULT_GUIDANCE_SCALE[guidance_mode]
        if not (math.isfinite(guidance_scale) and guidance_scale >= 0.0):
            raise DmpcError(f"guidance_scale must be a finite number >= 0, got {guidance_scale}")
        if isinstance(guidance_substeps, bool) or not isinstance(guidance_substeps, int) or guidance_substeps < 1:
            raise DmpcError(f"guidance_substeps must be a positive integer, got {guidance_substeps!r}")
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
        self._tail_by_candidate = False  # True once the reward refused the prior tail's E rows (prior_tail)
        self.wrapper = wrapper
        self.scheduler = scheduler
        self.reward = reward
        self.constraints = constraints
        self.layout = layout
        self.dt = float(dt)
        self.n_candidates = n_candidates
        self.guidance_scale = float(guidance_scale)
        self.guidance = bool(guidance)
        self.guidance_mode = guidance_mode
        self.guidance_norm = guidance_norm
        self.guidance_schedule = guidance_schedule
        self.guidance_substeps = guidance_substeps
        self.guidance_last_step = bool(guidance_last_step)
        self.reward_gradient = RewardGradient(layout, dt, trace=trace_reward_gradient)
        self.recorder: PlanRecorder | None = PlanRecorder() if record_plans else None
        self._record_after = RECORD_AFTER
        self._record_refs: dict[Hashable, tuple[Any, ...]] = {}  # keeps the keyed objects alive (their ids)
        self._term_names: dict[Hashable, list[str]] = {}  # the reward's term names per recorded signature
        self.projection = bool(projection)
        self.state_dim = len(state_idx)
        contiguous = state_idx == list(range(state_idx[0], state_idx[0] + len(state_idx)))
        self._state_cols: slice | list[int] = (slice(state_idx[0], state_idx[-1] + 1) if contiguous
                                              else state_idx)
        self._check_gradients()

    # -- helpers --------------------------------------------------------------------------------
    @property
    def length(self) -> int:
        """L: the rows of every planned trajectory (the current step plus the planner horizon H)."""
        return self.wrapper.length

    def _impose_s0(self, tau: torch.Tensor, s0_rep: torch.Tensor) -> torch.Tensor:
        """(B, L, D) with tau[:, 0, state columns] := s0 (in place; returns tau)."""
        tau[:, 0, self._state_cols] = s0_rep
        return tau

    def _evaluate(self, tau: torch.Tensor, k: torch.Tensor | None) -> Any:
        out = self.reward(Trajectory(tau, self.layout, self.dt, k))
        total = getattr(out, "total", None)
        if not isinstance(total, torch.Tensor) or total.shape != (tau.shape[0],):
            got = tuple(total.shape) if isinstance(total, torch.Tensor) else type(total).__name__
            raise DmpcError(f"reward must return an object whose .total is shaped ({tau.shape[0]},), got {got}")
        return out

    def apply_guidance(self, tau: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The paper's step (2) after the reverse step from ``k``: tau + lambda * Sigma_k * scale**2 * grad_tau R(tau).

        ``tau`` (B, L, D) is physical, at noise level prev_timestep(k) (passed to the reward as
        ``Trajectory.k``). Returns the updated trajectory and a 0-dim bool tensor, True when the
        gradient is finite (no host sync). Where Sigma_k = 0 the reward is not evaluated.
        """
        sigma_k = self.scheduler.posterior_variance(k)
        finite = torch.ones((), dtype=torch.bool, device=tau.device)
        if sigma_k <= 0.0 or self.guidance_scale == 0.0:
            return tau, finite
        k_prev = torch.full((tau.shape[0],), self.scheduler.prev_timestep(k), dtype=torch.long, device=tau.device)
        parts = self.reward_gradient.autograd(self.reward, tau, per_term=False, k=k_prev)  # the total's, (B, L, D)
        grad = parts[0][1] if parts else torch.zeros_like(tau)
        step = (self.guidance_scale * sigma_k) * self.wrapper.scale.square()  # (D,) physical covariance * lambda
        return tau + step * grad, all_finite(grad)

    def prepare_guidance(self, num_envs: int = 1) -> None:
        """Record the reward gradient for B = N * ``num_envs`` rows (and for the prior tail's ``num_envs``
        rows) now (modes ``x0`` / ``universal`` with the recorded gradient on), on seeded trajectories of
        the prior's spread, so the first plans do not pay for it; a reward that cannot be recorded falls
        back to autograd here, with its notice."""
        if not (self.reward_gradient.trace and self.guidance and self.guidance_scale > 0.0
                and self.guidance_mode != "paper"):
            return
        gen = torch.Generator(device=self.wrapper.device).manual_seed(0)
        rows = [self.n_candidates * num_envs] + ([num_envs] if self.warm_tail == "prior" else [])
        for batch in dict.fromkeys(rows):
            for _ in range(CHECKED_CALLS + 1):
                x = torch.randn((batch, self.length, self.layout.dim), generator=gen, device=self.wrapper.device,
                                dtype=self.wrapper.dtype)
                try:
                    self.reward_gradient(self.reward, self.wrapper.unnormalize(x), self.guidance_norm == "term")
                except Exception:  # noqa: BLE001 - a reward that fails here fails its plans, where it is reported
                    return

    def _check_gradients(self) -> None:
        """Refuse (guidance on) or warn about (guidance off) reward terms that have no gradient."""
        gen = torch.Generator(device=self.wrapper.device).manual_seed(0)
        x = torch.randn((self.n_candidates, self.length, self.layout.dim), generator=gen, device=self.wrapper.device,
                        dtype=self.wrapper.dtype)
        try:
            problems = gradient_problems(self.reward, Trajectory(self.wrapper.unnormalize(x), self.layout, self.dt))
        except RewardShapeError:  # a reward built for one batch size (E x N): checked when it first guides
            return
        except Exception:  # noqa: BLE001 - a term that raises fails the plans it is in, not the build
            return
        if not problems:
            return
        name, why = next(iter(problems.items()))
        key = "reward" if name == "total" else f"rewards.{name}"
        more = f" (and {len(problems) - 1} more term(s))" if len(problems) > 1 else ""
        if self.guidance and self.guidance_scale > 0.0:
            raise DmpcError(f"{key}: gives guidance no gradient: it {why}, so guidance cannot follow it{more}; "
                            f"make it differentiable, or set planner.guidance=false (ranking only)")
        print(f"warning: {key}: {why}{more}; fine for ranking (guidance is off), but guidance could not "
              f"follow it", file=sys.stderr)

    def _step_size(self, k: int) -> float:
        """lambda_k of the x0 / universal modes at reverse step ``k`` (0 on the last step unless guided)."""
        if self.scheduler.prev_timestep(k) == 0 and not self.guidance_last_step:
            return 0.0
        if self.guidance_schedule == "sigma":
            return self.guidance_scale * math.sqrt(1.0 - self.scheduler.alphas_cumprod[k].item())
        return self.guidance_scale

    def _free(self, g: torch.Tensor) -> torch.Tensor:
        """``g`` with the entries of the imposed initial state zeroed (they never move)."""
        g[:, 0, self._state_cols] = 0.0
        return g

    def _direction(self, y: torch.Tensor, s0_rows: torch.Tensor,
                   pullback: Callable[[torch.Tensor], torch.Tensor] | None) -> torch.Tensor:
        """(B, L, D) normalized: the ascent direction of R at the normalized trajectory ``y``.

        R is evaluated on ``y`` with s0 imposed (k = None: a clean estimate); each part's gradient
        (:class:`~dmpc.rewards.gradient.RewardGradient`) is taken in physical units and carried to
        ``y`` by the chain rule through the normalizer (times ``scale``). ``pullback`` maps a
        gradient with respect to ``y`` to one with respect to the model's input (universal mode).
        """
        tau = self._impose_s0(self.wrapper.unnormalize(y.detach()), s0_rows)  # a new tensor: y is not written
        d: torch.Tensor | None = None
        for share, g in self.reward_gradient(self.reward, tau, self.guidance_norm == "term"):
            g = self._free(g * self.wrapper.scale)  # d tau / d y; the imposed entries do not depend on y
            if pullback is not None:
                g = self._free(pullback(g))
            if self.guidance_norm != "none":
                g = g / g.flatten(1).norm(dim=1).clamp_min(1e-12).view(-1, 1, 1)
            if share != 1.0:
                g = share * g
            d = g if d is None else d + g
        return torch.zeros_like(y) if d is None else d

    def predict(self, x_k: torch.Tensor, k: int, s0_rows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The (guided) x0 prediction at step ``k``: (x0_hat (M, L, D) normalized, 0-dim bool: finite direction).

        ``x_k`` (M, L, D) normalized, ``s0_rows`` (M, S) the initial states of its rows.
        Without guidance, or in the paper's mode, this is the model's prediction. In modes ``x0`` /
        ``universal`` it is moved ``guidance_substeps`` times by lambda_k * direction (not where lambda_k = 0).
        """
        finite = torch.ones((), dtype=torch.bool, device=x_k.device)
        k_vec = torch.full((x_k.shape[0],), k, dtype=torch.long, device=x_k.device)
        step = self._step_size(k) if self.guidance and self.guidance_mode != "paper" else 0.0
        if step == 0.0:
            return self.wrapper.model(x_k, k_vec), finite
        pullback = None
        if self.guidance_mode == "universal":
            with torch.enable_grad():
                inp = x_k.detach().requires_grad_(True)
                pred = self.wrapper.model(inp, k_vec)

            def pullback(g: torch.Tensor) -> torch.Tensor:  # J^T g through the denoiser
                with torch.enable_grad():
                    return torch.autograd.grad(pred, inp, grad_outputs=g, retain_graph=True)[0]

            x0 = pred.detach()
        else:
            x0 = self.wrapper.model(x_k, k_vec)
        for _ in range(self.guidance_substeps):
            d = self._direction(x0, s0_rows, pullback)
            finite &= all_finite(d)
            x0 = x0 + step * d
        return x0, finite

    def prior_tail(self, s0: torch.Tensor, generator: torch.Generator | None,
                   noise: torch.Tensor | None = None) -> torch.Tensor:
        """(E, S) -> (B, L, D) normalized: the model's x0 prediction from noise at the schedule's first step.

        One prediction per environment, the initial state imposed on row 0 of the noise so that it
        continues from it; with guidance on, guided as at the first step (modes ``x0`` / ``universal``)
        or given the first step's update (``paper``, Sigma_k of the noisiest step); then repeated for
        the N candidates. The model and the reward gradient run on the E rows, not B: the N copies of
        an environment are equal, and a reward scores each row on its own, so guiding the copies one
        by one would repeat the same work N times.
        Used to fill the rows of a warm start that the shifted plan does not cover. ``noise`` (E, L, D):
        the noise to start from (drawn from ``generator`` when None).
        """
        wrapper, N = self.wrapper, self.n_candidates
        E, L, D = s0.shape[0], self.length, self.layout.dim
        s0 = s0.to(wrapper.dtype)
        if noise is None:
            noise = torch.randn((E, L, D), generator=generator, device=s0.device, dtype=wrapper.dtype)
        x = wrapper.normalize(self._impose_s0(wrapper.unnormalize(noise), s0))
        k = self.scheduler.timesteps_from(0)[0]
        if not self._tail_by_candidate:
            try:
                return self._first_step_x0(x, k, s0).repeat_interleave(N, dim=0)
            except Exception:  # a reward that only takes E x N rows (it indexes by candidate): guide the B rows
                if not self.guidance or N == 1:
                    raise
        x0 = self._first_step_x0(x.repeat_interleave(N, dim=0), k, s0.repeat_interleave(N, dim=0))
        if not self._tail_by_candidate:  # it failed on E rows and works on B: keep to B rows from now on
            self._tail_by_candidate = True
            print(f"dmpc: the reward does not score {E} row(s) on their own (it expects {E} x {N}); the prior "
                  f"tail is guided on all {E * N} rows from now on", file=sys.stderr, flush=True)
        return x0

    def _first_step_x0(self, x: torch.Tensor, k: int, s0: torch.Tensor) -> torch.Tensor:
        """(M, L, D) noise at the first step k, (M, S) -> (M, L, D) the guided x0 prediction (normalized)."""
        x0 = self.predict(x, k, s0)[0]  # x0 / universal: guided
        if self.guidance and self.guidance_mode == "paper":  # the first step's guidance, so the tail sees the task
            x0 = self.wrapper.normalize(self.apply_guidance(self.wrapper.unnormalize(x0), k)[0])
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
        elif warm_start.shape != (s0.shape[0], self.length, self.layout.dim):
            raise DmpcError(f"warm_start must be (E, L, D) = ({s0.shape[0]}, {self.length}, {self.layout.dim}), "
                            f"got {tuple(warm_start.shape)}")
        if warm_rows is not None and (isinstance(warm_rows, bool) or not isinstance(warm_rows, int)
                                      or not 1 <= warm_rows <= self.length):
            raise DmpcError(f"warm_rows must be an integer in 1..{self.length}, got {warm_rows!r}")

    # -- Algorithm 1 ----------------------------------------------------------------------------
    @torch.no_grad()
    def plan(self, s0: torch.Tensor, warm_start: torch.Tensor | None = None, skip_steps: int = 0,
             generator: torch.Generator | None = None, warm_rows: int | None = None) -> PlanResult:
        """Plan from initial states ``s0`` (E, S); optionally warm-start from ``warm_start`` (E, L, D).

        ``skip_steps`` = m: the number of the scheduler's ``num_inference_steps`` reverse steps that
        the warm start replaces; the given trajectory is noised to ``scheduler.timesteps_from(m)[0]``
        and the remaining ``num_inference_steps - m`` steps run. (Shifting the previous plan in
        time is the caller's job.) ``warm_rows``: how many leading rows of the warm start are real
        (None: all); with ``warm_tail="prior"`` the others are replaced by :meth:`prior_tail`.
        A seeded ``generator`` (on s0's device) makes the plan repeatable. With a ``recorder`` the
        loop runs as one recorded graph (the same numbers; :mod:`dmpc.recorded_plan`).
        Raises NonFinitePlanError when the model, the reward or its gradient goes NaN/inf.
        """
        self._check_inputs(s0, warm_start, skip_steps, generator, warm_rows)
        dtype, L = self.wrapper.dtype, self.length
        timesteps = self.scheduler.timesteps_from(skip_steps)
        warm = warm_start is not None
        tail = warm and warm_rows is not None and warm_rows < L and self.warm_tail == "prior"
        inputs = [s0.to(dtype)]
        if warm_start is not None:
            inputs += [warm_start.to(dtype), torch.tensor(L if warm_rows is None else warm_rows, device=s0.device)]
        inputs += self._draws(s0.shape[0], tail, timesteps, generator, s0.device)

        if self.recorder is None or not self._recordable(s0.shape[0]):
            tau, out, ok_model, ok_grad = self._denoise(timesteps, warm, tail, tuple(inputs))
            return self._rank(tau, out.total, self._term_tensors(out, tau.shape[0]), ok_model, ok_grad, timesteps,
                              s0.shape[0])
        key = self._record_key(s0.shape[0], warm, tail, timesteps, dtype, s0.device)

        def run(*args: torch.Tensor, recording: bool = False) -> tuple[torch.Tensor, ...]:
            """The plan as a tuple of tensors (what a graph returns); the term names kept for the replays."""
            tau, out, ok_model, ok_grad = self._denoise(timesteps, warm, tail, args, recording=recording)
            terms = self._term_tensors(out, tau.shape[0])
            self._term_names[key] = list(terms)
            return (tau, out.total, ok_model, ok_grad, *terms.values())

        def traced(*args: torch.Tensor) -> tuple[torch.Tensor, ...]:
            with self._recording():
                return run(*args, recording=True)

        outputs = self.recorder.run(key, traced, run, tuple(inputs), record_after=self._record_after)
        overhead_ms = self.recorder.last_overhead_s * 1e3
        if not bool(torch.stack(outputs[2:4]).all()):  # a failed replay: the eager plan raises its own error
            outputs = run(*inputs)
        tau, total, ok_model, ok_grad, *values = outputs
        result = self._rank(tau, total, dict(zip(self._term_names[key], values, strict=True)), ok_model, ok_grad,
                            timesteps, s0.shape[0])
        result.recording_ms = overhead_ms
        return result

    def _draws(self, E: int, tail: bool, timesteps: list[int], generator: torch.Generator | None,
               device: torch.device) -> list[torch.Tensor]:
        """The plan's random numbers, in the order its steps use them: the initial noise (B, L, D), the prior
        tail's (E, L, D) when ``tail``, then one (B, L, D) per reverse step that adds noise."""
        B, L, D = E * self.n_candidates, self.length, self.layout.dim
        shapes = [(B, L, D)] + ([(E, L, D)] if tail else [])
        shapes += [(B, L, D) for k in timesteps if self.scheduler.adds_noise(k)]
        return [torch.randn(shape, generator=generator, device=device, dtype=self.wrapper.dtype) for shape in shapes]

    def _denoise(self, timesteps: list[int], warm: bool, tail: bool, inputs: tuple[torch.Tensor, ...], *,
                 recording: bool = False) -> tuple[torch.Tensor, Any, torch.Tensor, torch.Tensor]:
        """Steps 0-5 of a plan: (tau (B, L, D) physical, the reward of tau, model finite, gradient finite).

        ``inputs``: s0 (E, S); with ``warm`` the warm start (E, L, D) and its real rows (0-dim); then
        :meth:`_draws`. ``recording``: the projection without host-side checks (see recorded_plan)."""
        wrapper, sch, N = self.wrapper, self.scheduler, self.n_candidates
        it = iter(inputs)
        s0 = next(it)
        warm_start, warm_rows = (next(it), next(it)) if warm else (None, None)
        noise = next(it)
        tail_noise = next(it) if tail else None
        step_noise = list(it)
        L = self.length
        s0_rep = s0.repeat_interleave(N, dim=0)  # (B, S)
        guide = self.guidance and self.guidance_scale > 0.0
        project = self.projection and self.constraints is not None
        ok_model = torch.ones((), dtype=torch.bool, device=s0.device)
        ok_grad = torch.ones((), dtype=torch.bool, device=s0.device)

        # 0. initialise tau^K: N(0, I) in normalized space, or the warm start noised to timesteps[0]
        if warm_start is None:
            x = noise
        else:
            x0_warm = wrapper.normalize(warm_start).repeat_interleave(N, dim=0)  # (B, L, D)
            if tail:  # 0a. regrow the tail: rows warm_rows.. from the prior
                row = torch.arange(L, device=s0.device).view(1, L, 1)
                x0_warm = torch.where(row < warm_rows, x0_warm, self.prior_tail(s0, None, noise=tail_noise))
            x = sch.add_noise(x0_warm, noise, timesteps[0])
        tau = self._impose_s0(wrapper.unnormalize(x), s0_rep)  # (B, L, D) physical

        paper = guide and self.guidance_mode == "paper"
        for k in timesteps:
            # 1. reverse step: the model's x0 prediction (modes x0 / universal: moved up R), then k -> k_prev
            x_k = wrapper.normalize(tau)  # (B, L, D) normalized
            x0_pred, finite = self.predict(x_k, k, s0_rep)  # (B, L, D) normalized
            ok_model &= all_finite(x0_pred)
            ok_grad &= finite
            z = step_noise.pop(0) if sch.adds_noise(k) else None
            tau = wrapper.unnormalize(sch.step(x0_pred, k, x_k, noise=z))  # (B, L, D) physical, step k_prev

            # 2. the paper's guidance: tau += lambda * Sigma_k * scale^2 * grad R(tau)   (skipped where Sigma_k = 0)
            if paper:
                tau, finite = self.apply_guidance(tau, k)
                ok_grad &= finite

            # 3. projection onto C
            if project and recording:
                tau = self.constraints.project_recordable(tau)  # type: ignore[union-attr]
            elif project:
                try:
                    tau = self.constraints.project(tau)  # type: ignore[union-attr]
                except Exception as exc:  # a solver choking on NaN input is a non-finite plan, not a bug
                    if not bool((ok_model & ok_grad & torch.isfinite(tau).all()).item()):
                        raise NonFinitePlanError(f"plan went NaN/inf before the projection at step {k}") from exc
                    raise

            # 4. re-impose the initial state on the state columns of step 0
            tau = self._impose_s0(tau.clone() if project else tau, s0_rep)

        # 5. the reward of every candidate, for the ranking
        return tau, self._evaluate(tau, None), ok_model, ok_grad

    @staticmethod
    def _term_tensors(out: Any, B: int) -> dict[str, torch.Tensor]:
        """The reward's per-term values, each a (B,) tensor (DmpcError naming a term that is not)."""
        terms: dict[str, torch.Tensor] = {}
        for name, v in dict(getattr(out, "terms", None) or {}).items():
            if not isinstance(v, torch.Tensor) or v.shape != (B,):
                raise DmpcError(f"reward term '{name}' must be a ({B},) tensor, got "
                                f"{tuple(v.shape) if isinstance(v, torch.Tensor) else type(v).__name__}")
            terms[name] = v
        return terms

    def _rank(self, tau: torch.Tensor, total: torch.Tensor, terms: dict[str, torch.Tensor], ok_model: torch.Tensor,
              ok_grad: torch.Tensor, timesteps: list[int], E: int) -> PlanResult:
        """The N candidates of each environment ranked by their reward; NonFinitePlanError on a NaN/inf flag."""
        N, L, D = self.n_candidates, self.length, self.layout.dim
        total = total.detach()
        flags = torch.stack([ok_model, ok_grad, all_finite(tau), all_finite(total)]).tolist()
        if not all(flags):
            where = ["the model's x0 prediction", "the reward gradient", "the trajectory", "the reward"]
            bad = ", ".join(w for w, f in zip(where, flags, strict=True) if not f)
            raise NonFinitePlanError(f"plan produced NaN/inf in {bad} (steps {timesteps})")
        cand = tau.view(E, N, L, D)
        cand_r = total.view(E, N)
        best = cand_r.argmax(dim=1)  # (E,)
        rows = torch.arange(E, device=tau.device)
        cand_terms = {name: v.detach().view(E, N) for name, v in terms.items()}
        if self.constraints is not None:
            cand_v = self.constraints.violation(tau).view(E, N)
        else:
            cand_v = torch.zeros((E, N), dtype=tau.dtype, device=tau.device)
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

    # -- the recorded plan ----------------------------------------------------------------------
    def _recordable(self, num_envs: int) -> bool:
        """recorded_plan's conditions: at most MAX_ROWS rows, a model in eval mode (dropout draws from no
        generator), a projection (if any) that is recordable (every built-in set), and a reward gradient that
        did not already fail to record (the same operators would)."""
        model = getattr(self.wrapper.model, "eager", self.wrapper.model)  # a CompiledDenoiser runs its module
        return (num_envs * self.n_candidates <= MAX_ROWS and not model.training
                and self.reward_gradient.failure is None
                and not (self.projection and self.constraints is not None
                         and not getattr(self.constraints, "recordable", False)))

    def _record_key(self, E: int, warm: bool, tail: bool, timesteps: list[int], dtype: torch.dtype,
                    device: torch.device) -> Hashable:
        """Everything a recorded plan bakes in: shapes, steps and every setting and object the loop reads."""
        objects = (self.reward, self.constraints, self.scheduler, self.wrapper)
        weights = getattr(self.reward, "weights", None)
        key = (E, warm, tail, tuple(timesteps), dtype, str(device), tuple(id(o) for o in objects),
               tuple(sorted(weights.items())) if isinstance(weights, dict) else None,
               self.n_candidates, self.guidance, self.guidance_scale, self.guidance_mode, self.guidance_norm,
               self.guidance_schedule, self.guidance_substeps, self.guidance_last_step, self.projection,
               self.warm_tail, self._tail_by_candidate)
        self._record_refs.setdefault(key, objects)  # alive while keyed, so their ids are not reused
        return key

    @contextmanager
    def _recording(self) -> Iterator[None]:
        """What recording needs: the model's eager operators, the reward gradient by autograd, no NaN syncs."""
        grad, reward = self.reward_gradient, self.reward
        trace, check = grad.trace, getattr(reward, "check_finite", None)
        grad.trace = False
        if check is not None:
            reward.check_finite = False  # type: ignore[attr-defined]  # a host sync; the plan's flags check it
        try:
            with recording():
                yield
        finally:
            grad.trace = trace
            if check is not None:
                reward.check_finite = check  # type: ignore[attr-defined]

    def prepare_plans(self, num_envs: int = 1, skip_steps: int = 0) -> None:
        """Record and check the cold plan and (``skip_steps`` > 0) the warm-started one for ``num_envs`` envs
        now, from the prior's mean state, so that the first plans of a run do not pay for it."""
        if self.recorder is None or not self._recordable(num_envs):
            return
        state = self.layout.indices("state")
        s0 = self.wrapper.normalizer.offset.detach()[state].to(self.wrapper.dtype).expand(num_envs, -1).clone()
        gen = torch.Generator(device=self.wrapper.device).manual_seed(0)
        self._record_after = 1
        try:
            for _ in range(CHECKED_CALLS + 1):
                cold = self.plan(s0, generator=gen)
            for _ in range(CHECKED_CALLS + 1 if skip_steps > 0 else 0):
                self.plan(s0, warm_start=cold.trajectory, skip_steps=skip_steps, generator=gen,
                          warm_rows=max(1, self.length // 2))
        except Exception:  # noqa: BLE001 - a plan that fails here fails in the run, where it is reported
            return
        finally:
            self._record_after = RECORD_AFTER
