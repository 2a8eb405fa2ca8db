"""DiffusionSampler (Algorithm 1) on the 2-D point mass with a tiny denoiser trained in the module fixture."""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import pytest
import torch

from dmpc.constraints.base import ConstraintSet
from dmpc.diffusion import (
    DDIMScheduler,
    DDPMScheduler,
    Denoiser,
    DenoiserWrapper,
    MLPDenoiser,
    Normalizer,
    Scheduler,
    fit,
)
from dmpc.errors import DmpcError
from dmpc.layout import Layout, Trajectory
from dmpc.robots.point_mass import DT, PointMass, generate_dataset, point_mass_layout
from dmpc.sampler import DiffusionSampler, NonFinitePlanError, PlanResult

H = 10
K = 10
GOAL = (1.0, 1.0)


# -- local stand-ins for the composite reward and a constraint set ------------------------------
@dataclass
class _Result:
    total: torch.Tensor
    terms: dict[str, torch.Tensor]


class GoalReward:
    """Terms: goal = -|pos_{H-1} - goal|^2, effort = -0.01 * mean_t |force_t|^2; total = their sum."""

    def __init__(self, goal: tuple[float, float] = GOAL) -> None:
        self.goal = torch.tensor(goal)
        self.calls: list[torch.Tensor | None] = []

    def __call__(self, traj: Trajectory) -> _Result:
        self.calls.append(traj.k)
        pos = traj.get("pos")[:, -1]
        goal = -(pos - self.goal.to(pos)).pow(2).sum(-1)
        effort = -0.01 * traj.get("force").pow(2).sum(-1).mean(-1)
        return _Result(goal + effort, {"goal": goal, "effort": effort})


class ClampSet(ConstraintSet):
    """lo <= tau[..., cols] <= hi at every step: the projection is a clamp."""

    name = "clamp"

    def __init__(self, cols: list[int], lo: float, hi: float) -> None:
        self.cols, self.lo, self.hi = cols, lo, hi

    def project(self, tau: torch.Tensor) -> torch.Tensor:
        out = tau.clone()
        out[..., self.cols] = tau[..., self.cols].clamp(self.lo, self.hi)
        return out

    def violation(self, tau: torch.Tensor) -> torch.Tensor:
        x = tau[..., self.cols]
        return torch.maximum(x - self.hi, self.lo - x).clamp_min(0.0).flatten(1).amax(-1)


class CountCalls:
    """Counts forward calls of a module through a hook."""

    def __init__(self, module: torch.nn.Module) -> None:
        self.n = 0
        self.k: list[int] = []
        self._h = module.register_forward_hook(self._hook)

    def _hook(self, module: torch.nn.Module, args: tuple[torch.Tensor, ...], out: torch.Tensor) -> None:
        self.n += 1
        self.k.append(int(args[1][0]))

    def close(self) -> None:
        self._h.remove()


@dataclass
class Toy:
    layout: Layout
    data: torch.Tensor
    wrapper: DenoiserWrapper
    system: PointMass


@pytest.fixture(scope="module")
def toy() -> Iterator[Toy]:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny matrices: one thread is fastest and does not fight other processes
    torch.manual_seed(0)
    layout = point_mass_layout()
    data = generate_dataset(num_episodes=256, length=64, window=H, stride=2, seed=0)
    wrapper = DenoiserWrapper(MLPDenoiser(H, layout.dim, hidden=128, depth=2), Normalizer.fit(data))
    losses = fit(wrapper, DDPMScheduler(K), data, steps=800, batch_size=256, lr=3e-3,
                 cond_idx=layout.indices("state"), generator=torch.Generator().manual_seed(0))
    assert sum(losses[-50:]) / 50 < 0.5 * sum(losses[:50]) / 50
    yield Toy(layout, data, wrapper, PointMass())
    torch.set_num_threads(threads)


def make(toy: Toy, scheduler: Scheduler | None = None, reward: object = None,
         constraints: ConstraintSet | None = None, **kw: object) -> DiffusionSampler:
    return DiffusionSampler(toy.wrapper, scheduler or DDPMScheduler(K), reward or GoalReward(), constraints,
                            toy.layout, DT, **kw)  # type: ignore[arg-type]


def s0_batch(toy: Toy, e: int, offset: int = 0) -> torch.Tensor:
    return toy.data[offset:offset + 97 * e:97, 0, :4].clone()  # (E, 4), spread over episodes


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


# -- quality of the prior and DDIM ---------------------------------------------------------------
@pytest.mark.parametrize("scheduler", [DDPMScheduler(K), DDIMScheduler(K, 3)], ids=["ddpm10", "ddim3"])
def test_samples_follow_the_dynamics(toy: Toy, scheduler: Scheduler) -> None:
    res = make(toy, scheduler, n_candidates=32, guidance=False).plan(s0_batch(toy, 4), generator=gen(3))
    assert res.steps == scheduler.num_inference_steps
    sampled = toy.system.dynamics_residual(res.candidates.flatten(0, 1)).mean()
    noise = toy.system.dynamics_residual(toy.wrapper.unnormalize(torch.randn(128, H, 6, generator=gen(4)))).mean()
    assert torch.isfinite(res.candidates).all()
    assert sampled < 0.1 * noise, (sampled, noise)


# -- Algorithm 1, step by step -------------------------------------------------------------------
def test_guidance_scale_zero_is_guidance_off(toy: Toy) -> None:
    s0 = s0_batch(toy, 2)
    a = make(toy, n_candidates=8, guidance=False).plan(s0, generator=gen(5))
    b = make(toy, n_candidates=8, guidance_scale=0.0).plan(s0, generator=gen(5))
    assert torch.equal(a.candidates, b.candidates)


def test_guidance_step_is_sigma_times_scale_squared_times_gradient(toy: Toy) -> None:
    weights = torch.randn(H, 6, generator=gen(6))

    def linear(traj: Trajectory) -> _Result:  # R = <w, tau>, so grad R = w
        total = (traj.data * weights).sum((1, 2))
        return _Result(total, {"lin": total})

    sch = DDPMScheduler(K)
    smp = make(toy, sch, reward=linear, guidance_scale=2.5, guidance_mode="paper")
    tau = torch.randn(3, H, 6, generator=gen(7))
    for k in (K, 5, 2):
        out, finite = smp.apply_guidance(tau, k)
        expected = tau + 2.5 * sch.posterior_variance(k) * toy.wrapper.scale.square() * weights
        assert bool(finite)
        torch.testing.assert_close(out, expected)
    out, _ = smp.apply_guidance(tau, 1)  # Sigma_1 = 0: the last step is not guided
    assert torch.equal(out, tau)


def test_paper_guidance_reward_sees_the_noise_level_and_none_when_ranking(toy: Toy) -> None:
    reward = GoalReward()
    smp = make(toy, DDIMScheduler(K, 3), reward=reward, n_candidates=4, guidance_mode="paper")
    reward.calls.clear()  # the gradient check made when the sampler was built
    smp.plan(s0_batch(toy, 1), generator=gen(8))
    ks = [None if k is None else int(k[0]) for k in reward.calls]
    assert ks == [7, 3, None]  # after the steps from 10 and 7; the step from 3 lands on x_0 (Sigma = 0)


def test_projection_leaves_zero_violation(toy: Toy) -> None:
    force = toy.layout.index("force")
    box = ClampSet(force, -0.5, 0.5)
    s0 = s0_batch(toy, 4)
    free = make(toy, constraints=box, n_candidates=32, projection=False).plan(s0, generator=gen(2))
    assert float(free.candidate_violation.max()) > 0.1  # the data's forces are often outside the box
    res = make(toy, constraints=box, n_candidates=32, guidance_scale=3.0).plan(s0, generator=gen(2))
    assert float(res.candidate_violation.max()) == 0.0
    assert float(res.violation.max()) == 0.0
    assert float(res.candidates[..., force].abs().max()) <= 0.5


def test_registered_box_builder_projects_to_zero_violation(toy: Toy) -> None:
    from dmpc.registry import BuildContext, get, load_builtins

    load_builtins()
    ctx = BuildContext(layout=toy.layout, length=H, dt=DT)
    box = get("constraint", "box").bind(ctx, {"field": "force", "low": -0.4, "high": 0.4}, "constraints.box")
    res = make(toy, constraints=box, n_candidates=16).plan(s0_batch(toy, 3), generator=gen(9))
    assert float(res.candidate_violation.max()) == 0.0
    assert bool(res.candidates[..., toy.layout.index("force")].abs().max() <= torch.tensor(0.4))


def test_initial_state_stays_exactly_fixed(toy: Toy) -> None:
    s0 = s0_batch(toy, 3) + torch.tensor([2.0, -2.0, 0.0, 0.0])  # outside the position box below
    pos_box = ClampSet(toy.layout.index("pos"), -0.2, 0.2)
    for sch in (DDPMScheduler(K), DDIMScheduler(K, 3)):
        smp = make(toy, sch, constraints=pos_box, n_candidates=8, guidance_scale=3.0)
        res = smp.plan(s0, generator=gen(10))
        assert torch.equal(res.candidates[:, :, 0, :4], s0[:, None].expand(3, 8, 4))
        warm = smp.plan(s0, warm_start=res.trajectory, skip_steps=1, generator=gen(11))
        assert torch.equal(warm.candidates[:, :, 0, :4], s0[:, None].expand(3, 8, 4))
        assert torch.equal(warm.trajectory[:, 0, :4], s0)


def test_ranking_returns_the_best_candidate(toy: Toy) -> None:
    reward = GoalReward()
    res = make(toy, reward=reward, n_candidates=16, guidance_scale=1.0).plan(s0_batch(toy, 5), generator=gen(12))
    assert isinstance(res, PlanResult)
    assert res.candidates.shape == (5, 16, H, 6) and res.trajectory.shape == (5, H, 6)
    assert torch.equal(res.best_index, res.candidate_rewards.argmax(1))
    assert torch.equal(res.reward, res.candidate_rewards.max(1).values)
    rows = torch.arange(5)
    assert torch.equal(res.trajectory, res.candidates[rows, res.best_index])
    again = reward(Trajectory(res.trajectory, toy.layout, DT))
    torch.testing.assert_close(again.total, res.reward)
    for name in ("goal", "effort"):
        torch.testing.assert_close(res.reward_terms[name], again.terms[name])
        assert torch.equal(res.reward_terms[name], res.candidate_terms[name][rows, res.best_index])
    assert torch.equal(res.violation, torch.zeros(5))


# -- warm start ----------------------------------------------------------------------------------
@pytest.mark.parametrize(("scheduler", "m", "expected"), [
    (DDPMScheduler(K), 0, list(range(10, 0, -1))),
    (DDPMScheduler(K), 7, [3, 2, 1]),
    (DDIMScheduler(K, 3), 0, [10, 7, 3]),
    (DDIMScheduler(K, 3), 1, [7, 3]),
])
def test_warm_start_runs_the_remaining_steps(toy: Toy, scheduler: Scheduler, m: int,
                                             expected: list[int]) -> None:
    smp = make(toy, scheduler, n_candidates=4)
    s0 = s0_batch(toy, 2)
    warm = toy.data[:2].clone()
    warm[:, 0, :4] = s0
    counter = CountCalls(toy.wrapper.model)
    try:
        res = smp.plan(s0, warm_start=warm if m else None, skip_steps=m, generator=gen(13))
    finally:
        counter.close()
    assert counter.n == len(expected) == res.steps
    assert counter.k == expected and list(res.timesteps) == expected


def test_warm_start_is_used(toy: Toy) -> None:
    """Skipping all but the last step keeps the plan near the given one; a cold plan is far from it."""
    warm = toy.data[100:900:100].clone()  # (8, H, D), real trajectories
    s0 = warm[:, 0, :4].clone()
    smp = make(toy, n_candidates=8, guidance=False)
    near = smp.plan(s0, warm_start=warm, skip_steps=K - 1, generator=gen(14)).candidates
    cold = smp.plan(s0, generator=gen(14)).candidates
    d_near = (near - warm[:, None]).norm(dim=(2, 3)).mean()
    d_cold = (cold - warm[:, None]).norm(dim=(2, 3)).mean()
    assert d_near < 0.35 * d_cold, (d_near, d_cold)


def test_prior_tail_costs_one_model_call_at_the_first_step(toy: Toy) -> None:
    s0 = s0_batch(toy, 2)
    warm = toy.data[:2].clone()
    warm[:, 0, :4] = s0
    for tail, rows, expected in [("prior", 4, [10, 3, 2, 1]), ("prior", None, [3, 2, 1]), ("prior", H, [3, 2, 1]),
                                 ("repeat", 4, [3, 2, 1])]:
        counter = CountCalls(toy.wrapper.model)
        try:
            make(toy, n_candidates=4, warm_tail=tail).plan(s0, warm_start=warm, skip_steps=7, generator=gen(15),
                                                           warm_rows=rows)
        finally:
            counter.close()
        assert counter.k == expected, (tail, rows)


@pytest.mark.parametrize("mode", ["x0", "universal", "paper"])
def test_prior_tail_guided_once_per_env_equals_guiding_every_candidate(toy: Toy, mode: str) -> None:
    """The tail is guided on its E rows and then repeated: what guiding each of the N equal copies gives."""
    N, s0 = 4, s0_batch(toy, 3)
    smp = make(toy, n_candidates=N, guidance_mode=mode, guidance_scale=0.7)
    tail = smp.prior_tail(s0, gen(21))
    assert tail.shape == (3 * N, H, 6)
    # the same noise, the model on E rows, then the guidance of every copy (B rows), by hand
    w = toy.wrapper
    noise = torch.randn((3, H, 6), generator=gen(21))
    x = w.normalize(smp._impose_s0(w.unnormalize(noise), s0))
    k = smp.scheduler.timesteps_from(0)[0]
    s0_rep = s0.repeat_interleave(N, dim=0)
    if mode == "paper":
        x0 = w.model(x, torch.full((3,), k)).repeat_interleave(N, dim=0)
        expected = w.normalize(smp.apply_guidance(w.unnormalize(x0), k)[0])
    else:
        expected = smp.predict(x.repeat_interleave(N, dim=0), k, s0_rep)[0]
    torch.testing.assert_close(tail, expected, rtol=1e-6, atol=1e-6)
    assert not torch.allclose(tail, w.model(x, torch.full((3,), k)).repeat_interleave(N, dim=0))  # it was guided


def test_a_reward_that_needs_every_candidate_gets_the_tail_guided_per_candidate(
        toy: Toy, capsys: pytest.CaptureFixture[str]) -> None:
    """A reward that indexes by candidate (one goal per row of E x N) fails on the tail's E rows: one notice,
    then the tail is guided on the B rows, as every plan is."""
    N, s0 = 3, s0_batch(toy, 2)
    goals = torch.randn(2 * N, 2, generator=gen(22))

    def per_candidate(traj: Trajectory) -> _Result:
        total = -(traj.get("pos")[:, -1] - goals).pow(2).sum(-1)  # broadcasts only for B = E x N rows
        return _Result(total, {"goal": total})

    smp = make(toy, reward=per_candidate, n_candidates=N, guidance_scale=0.7)
    warm = toy.data[:2].clone()
    for _ in range(2):
        res = smp.plan(s0, warm_start=warm, skip_steps=7, generator=gen(23), warm_rows=4)
        assert torch.isfinite(res.candidates).all()
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["dmpc: the reward does not score 2 row(s) on their own (it expects 2 x 3); the prior tail is "
                   "guided on all 6 rows from now on"]
    noise = torch.randn((2, H, 6), generator=gen(24))
    x = toy.wrapper.normalize(smp._impose_s0(toy.wrapper.unnormalize(noise), s0))
    k = smp.scheduler.timesteps_from(0)[0]
    expected = smp.predict(x.repeat_interleave(N, dim=0), k, s0.repeat_interleave(N, dim=0))[0]
    torch.testing.assert_close(smp.prior_tail(s0, gen(24)), expected)


def test_prior_tail_regrows_the_padding_of_a_shifted_plan(toy: Toy) -> None:
    """The rows a shift padded (repeats of the last row) break the dynamics; the prior's tail does not.

    Three low-noise steps only partly repair a padded tail (residual ~1.5x a cold plan's on this toy);
    with the prior's tail the warm plan's residual is a cold plan's.
    """
    shift, rows = 6, H - 6
    real = toy.data[100:900:100].clone()  # (8, H, D)
    s0 = real[:, 0, :4].clone()
    padded = real.clone()
    padded[:, rows:] = real[:, rows - 1:rows]
    resid = {}
    for tail in ("repeat", "prior"):
        res = make(toy, n_candidates=8, guidance=False, warm_tail=tail).plan(
            s0, warm_start=padded, skip_steps=7, generator=gen(16), warm_rows=rows)
        resid[tail] = toy.system.dynamics_residual(res.candidates.flatten(0, 1))[:, rows - 1:].mean()
        assert torch.allclose(res.candidates[:, :, 0, :4], s0[:, None].expand(-1, 8, -1))
    cold = make(toy, n_candidates=8, guidance=False).plan(s0, generator=gen(16)).candidates
    resid["cold"] = toy.system.dynamics_residual(cold.flatten(0, 1)).mean()
    assert resid["prior"] < 0.8 * resid["repeat"], resid
    assert resid["prior"] < 1.3 * resid["cold"], resid
    assert shift + rows == H


def test_warm_tail_and_warm_rows_are_validated(toy: Toy) -> None:
    with pytest.raises(DmpcError, match="warm_tail must be one of prior, repeat"):
        make(toy, warm_tail="zeros")
    s0 = s0_batch(toy, 1)
    for rows in (0, H + 1, 2.5):
        with pytest.raises(DmpcError, match="warm_rows"):
            make(toy).plan(s0, warm_start=toy.data[:1].clone(), skip_steps=1, warm_rows=rows)  # type: ignore[arg-type]


def test_skip_steps_is_validated(toy: Toy) -> None:
    smp = make(toy, DDIMScheduler(K, 3), n_candidates=2)
    s0 = s0_batch(toy, 1)
    warm = toy.data[:1].clone()
    with pytest.raises(DmpcError, match="needs a warm_start"):
        smp.plan(s0, skip_steps=1)
    for m in (3, -1):
        with pytest.raises(DmpcError, match="skip_steps"):
            smp.plan(s0, warm_start=warm, skip_steps=m)
    with pytest.raises(DmpcError, match="warm_start must be"):
        smp.plan(s0, warm_start=toy.data[:2], skip_steps=1)


# -- determinism and failures --------------------------------------------------------------------
def test_seeded_plans_are_deterministic(toy: Toy) -> None:
    box = ClampSet(toy.layout.index("force"), -1.0, 1.0)
    smp = make(toy, constraints=box, n_candidates=8, guidance_scale=2.0)
    s0 = s0_batch(toy, 2)
    a, b, c = (smp.plan(s0, generator=gen(seed)) for seed in (21, 21, 22))
    assert torch.equal(a.candidates, b.candidates) and torch.equal(a.candidate_rewards, b.candidate_rewards)
    assert not torch.equal(a.candidates, c.candidates)
    w1, w2 = (smp.plan(s0, warm_start=a.trajectory, skip_steps=7, generator=gen(23)) for _ in range(2))
    assert torch.equal(w1.candidates, w2.candidates)


class _NaNDenoiser(Denoiser):
    def forward(self, x_k: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        return torch.full_like(x_k, float("nan"))


def test_non_finite_model_output_raises(toy: Toy) -> None:
    wrapper = DenoiserWrapper(_NaNDenoiser(H, 6), toy.wrapper.normalizer)
    smp = DiffusionSampler(wrapper, DDPMScheduler(K), GoalReward(), ClampSet([4, 5], -1.0, 1.0), toy.layout, DT,
                           n_candidates=4)
    with pytest.raises(NonFinitePlanError, match="model"):
        smp.plan(s0_batch(toy, 2), generator=gen(0))
    assert issubclass(NonFinitePlanError, DmpcError)


def test_non_finite_reward_raises(toy: Toy) -> None:
    def nan_reward(traj: Trajectory) -> _Result:
        total = traj.data.sum((1, 2)) * float("nan")
        return _Result(total, {})

    for guidance in (True, False):
        with pytest.raises(NonFinitePlanError, match="reward"):
            make(toy, reward=nan_reward, n_candidates=4, guidance=guidance).plan(s0_batch(toy, 1), generator=gen(0))


def test_bad_inputs_are_user_errors(toy: Toy) -> None:
    with pytest.raises(DmpcError, match="s0 must be"):
        make(toy, n_candidates=2).plan(torch.zeros(2, 6))
    with pytest.raises(DmpcError, match="n_candidates"):
        make(toy, n_candidates=0)
    with pytest.raises(DmpcError, match="guidance_scale"):
        make(toy, guidance_scale=-1.0)
    with pytest.raises(DmpcError, match="D = 3"):
        DiffusionSampler(toy.wrapper, DDPMScheduler(K), GoalReward(), None,
                         Layout.from_dict({"fields": [{"name": "p", "width": 3}]}), DT)

    def constant(traj: Trajectory) -> _Result:
        return _Result(torch.zeros(traj.batch), {})

    with pytest.raises(DmpcError, match="differentiabl"):
        make(toy, reward=constant, n_candidates=2).plan(s0_batch(toy, 1))
    with pytest.raises(DmpcError, match="differentiabl"):
        make(toy, reward=constant, n_candidates=2, guidance_mode="paper").plan(s0_batch(toy, 1))
    res = make(toy, reward=constant, n_candidates=2, guidance=False).plan(s0_batch(toy, 1))  # ranking only: fine
    assert res.reward.shape == (1,)


# -- guidance modes (x0 is the default) ------------------------------------------------------------
class TwoTerms:
    """Terms goal = -|pos_{H-1} - goal|^2 (weight w_goal) and push = <c, tau> (weight w_push), as a composite."""

    def __init__(self, w_goal: float = 3.0, w_push: float = 1.0) -> None:
        self.goal = torch.tensor(GOAL)
        self.c = torch.randn(H, 6, generator=gen(40))
        self.weights = {"goal": w_goal, "push": w_push}

    def __call__(self, traj: Trajectory) -> _WeightedResult:
        goal = -(traj.get("pos")[:, -1] - self.goal.to(traj.data)).pow(2).sum(-1)
        push = (traj.data * self.c).sum((1, 2))
        total = self.weights["goal"] * goal + self.weights["push"] * push
        return _WeightedResult(total, {"goal": goal, "push": push}, dict(self.weights))


@dataclass
class _WeightedResult:
    total: torch.Tensor
    terms: dict[str, torch.Tensor]
    weights: dict[str, float]


def _unit(g: torch.Tensor) -> torch.Tensor:
    return g / g.flatten(1).norm(dim=1).view(-1, 1, 1)


def _hand_direction(toy: Toy, reward: TwoTerms, x0: torch.Tensor, s0: torch.Tensor) -> torch.Tensor:
    """The default direction written out without autograd: per-term unit gradients in normalized space, shares 3:1."""
    scale = toy.wrapper.scale
    tau = toy.wrapper.unnormalize(x0)
    tau[:, 0, :4] = s0
    g_goal = torch.zeros_like(x0)
    g_goal[:, -1, :2] = -2.0 * (tau[:, -1, :2] - reward.goal)  # d/dtau of -|pos_{H-1} - goal|^2
    g_push = reward.c.expand_as(x0).clone()
    out = torch.zeros_like(x0)
    wsum = sum(reward.weights.values())
    for name, g in (("goal", g_goal), ("push", g_push)):
        g = reward.weights[name] * g * scale  # chain rule: tau = offset + scale * x
        g[:, 0, :4] = 0.0  # the imposed s0 never moves
        out += reward.weights[name] / wsum * _unit(g)
    return out


def test_x0_guidance_matches_a_hand_computed_plan(toy: Toy) -> None:
    """A whole DDIM plan (steps 10 -> 5 -> 0) with the default guidance, every step written out by hand."""
    reward = TwoTerms()
    sch = DDIMScheduler(K, 2, eta=0.0)
    lam = 0.7
    smp = make(toy, sch, reward=reward, n_candidates=3, guidance_scale=lam)  # default: x0, term, 2 substeps
    assert (smp.guidance_mode, smp.guidance_norm, smp.guidance_substeps, smp.guidance_last_step) == \
        ("x0", "term", 2, False)
    s0 = s0_batch(toy, 2)
    res = smp.plan(s0, generator=gen(41))

    w = toy.wrapper
    s0_rep = s0.repeat_interleave(3, dim=0)
    tau = w.unnormalize(torch.randn((6, H, 6), generator=gen(41)))
    tau[:, 0, :4] = s0_rep
    for k in (10, 5):
        x_k = w.normalize(tau)
        x0 = w.model(x_k, torch.full((6,), k, dtype=torch.long)).detach()
        if k == 10:  # the last step (5 -> 0) is left unguided
            for _ in range(2):
                x0 = x0 + lam * _hand_direction(toy, reward, x0, s0_rep)
        tau = w.unnormalize(sch.step(x0, k, x_k))
        tau[:, 0, :4] = s0_rep
    torch.testing.assert_close(res.candidates.flatten(0, 1), tau, rtol=1e-5, atol=1e-5)


def test_predict_is_the_guided_prediction(toy: Toy) -> None:
    reward = TwoTerms(w_goal=1.0, w_push=2.0)
    s0 = s0_batch(toy, 4)
    x_k = torch.randn(4, H, 6, generator=gen(42))
    x_k[:, 0, :4] = toy.wrapper.normalize(torch.cat([s0, torch.zeros(4, 2)], 1))[:, :4]
    base = toy.wrapper.model(x_k, torch.full((4,), 6, dtype=torch.long)).detach()
    for sched, factor in (("constant", 1.0), ("sigma", math.sqrt(1.0 - float(DDPMScheduler(K).alphas_cumprod[6])))):
        smp = make(toy, reward=reward, guidance_scale=0.4, guidance_substeps=1, guidance_schedule=sched)
        x0, finite = smp.predict(x_k, 6, s0)
        assert bool(finite)
        torch.testing.assert_close(x0, base + 0.4 * factor * _hand_direction(toy, reward, base, s0))
    # the last step is left alone unless guidance_last_step
    torch.testing.assert_close(make(toy, reward=reward).predict(x_k, 1, s0)[0], toy.wrapper.model(
        x_k, torch.ones(4, dtype=torch.long)))
    guided_last = make(toy, reward=reward, guidance_last_step=True).predict(x_k, 1, s0)[0]
    assert not torch.allclose(guided_last, toy.wrapper.model(x_k, torch.ones(4, dtype=torch.long)))


@pytest.mark.parametrize("norm", ["total", "none"])
def test_guidance_norms(toy: Toy, norm: str) -> None:
    reward = TwoTerms()
    s0 = s0_batch(toy, 2)
    x_k = torch.randn(2, H, 6, generator=gen(43))
    base = toy.wrapper.model(x_k, torch.full((2,), 4, dtype=torch.long)).detach()
    tau = toy.wrapper.unnormalize(base)
    tau[:, 0, :4] = s0
    g = torch.zeros_like(base)
    g[:, -1, :2] = -2.0 * 3.0 * (tau[:, -1, :2] - reward.goal)
    g = (g + reward.c) * toy.wrapper.scale  # gradient of the weighted sum, normalized space
    g[:, 0, :4] = 0.0
    smp = make(toy, reward=reward, guidance_scale=0.3, guidance_substeps=1, guidance_norm=norm)
    expected = base + 0.3 * (_unit(g) if norm == "total" else g)
    torch.testing.assert_close(smp.predict(x_k, 4, s0)[0], expected)


@pytest.mark.parametrize("mode", ["x0", "universal"])
def test_a_recorded_reward_gradient_plans_what_autograd_plans(toy: Toy, mode: str) -> None:
    """trace_reward_gradient=True replays a recorded graph of the guidance gradient: same plans (1e-5)."""
    s0 = s0_batch(toy, 2)
    plans = []
    for trace in (False, True):
        smp = make(toy, n_candidates=8, guidance_mode=mode, trace_reward_gradient=trace)
        smp.prepare_guidance(num_envs=2)
        assert smp.reward_gradient.trace == trace and smp.reward_gradient.failure is None
        plans.append(smp.plan(s0, generator=gen(5)))
    torch.testing.assert_close(plans[1].candidates, plans[0].candidates, rtol=1e-5, atol=1e-5)
    # recorded by prepare_guidance only: for the plan's B = 16 rows and the prior tail's E = 2
    assert sorted(key[1][0] for key in smp.reward_gradient._graphs) == [2, 16]


def test_universal_direction_is_the_reward_gradient_pulled_back_through_the_denoiser(toy: Toy) -> None:
    c = torch.randn(H, 6, generator=gen(44))

    def linear(traj: Trajectory) -> _Result:  # grad_tau R = c everywhere
        total = (traj.data * c).sum((1, 2))
        return _Result(total, {"lin": total})

    s0 = s0_batch(toy, 3)
    x_k = torch.randn(3, H, 6, generator=gen(45))
    k_vec = torch.full((3,), 7, dtype=torch.long)
    cot = (c * toy.wrapper.scale).expand(3, H, 6).clone()  # grad_x R at x0_hat, normalized space
    cot[:, 0, :4] = 0.0  # R reads s0 there, not x0_hat
    base, jt = torch.autograd.functional.vjp(lambda x: toy.wrapper.model(x, k_vec), x_k, cot)
    jt[:, 0, :4] = 0.0
    smp = make(toy, reward=linear, guidance_mode="universal", guidance_scale=0.5, guidance_substeps=1)
    torch.testing.assert_close(smp.predict(x_k, 7, s0)[0], base + 0.5 * _unit(jt), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize(("mode", "scale"), [("x0", 1.0), ("universal", 1.0), ("paper", 3.0)])
def test_every_mode_raises_the_reward(toy: Toy, mode: str, scale: float) -> None:
    s0 = s0_batch(toy, 8)
    plain = make(toy, n_candidates=32, guidance=False).plan(s0, generator=gen(1)).candidate_rewards.flatten()
    guided = make(toy, n_candidates=32, guidance_mode=mode, guidance_scale=scale).plan(
        s0, generator=gen(1)).candidate_rewards.flatten()
    diff = guided - plain  # paired: the same seed gives each candidate the same initial noise
    se = float(diff.std()) / math.sqrt(diff.numel())
    assert float(diff.mean()) > 5 * se, (mode, guided.mean(), plain.mean(), se)


def test_x0_guidance_reaches_the_executed_actions(toy: Toy) -> None:
    """The goal is a state term; the planned forces, rolled out from s0 in the true dynamics, must realize it.

    Effect = change vs guidance off (paired seeds). Default x0 guidance: executed effect >= 60 % of the
    planned one. Guiding the last step as well edits the final plan's positions that no force backs:
    the planned effect grows several-fold, the executed one does not.
    """
    reward = GoalReward()
    s0 = s0_batch(toy, 16)

    def planned_and_executed(**kw: object) -> tuple[float, float]:
        plan = make(toy, reward=reward, n_candidates=1, **kw).plan(s0, generator=gen(46)).trajectory
        executed = toy.system.simulate(s0, plan[:, :, 4:6])
        return (-(plan[:, -1, :2] - reward.goal).pow(2).sum(-1).mean().item(),
                -(executed[:, -1, :2] - reward.goal).pow(2).sum(-1).mean().item())

    p_ref, e_ref = planned_and_executed(guidance=False)
    p_x0, e_x0 = planned_and_executed(guidance_scale=1.0)  # the toy's scale: the goal is ~1 unit away
    assert e_x0 - e_ref >= 0.6 * (p_x0 - p_ref) > 0.1, (p_ref, e_ref, p_x0, e_x0)
    p_last, e_last = planned_and_executed(guidance_scale=1.0, guidance_last_step=True)
    assert p_last - p_ref > 3 * (p_x0 - p_ref)
    assert e_last - e_ref < 0.6 * (p_last - p_ref)


def test_guidance_evaluates_the_reward_substeps_times_per_guided_step(toy: Toy) -> None:
    reward = GoalReward()
    smp = make(toy, reward=reward, n_candidates=2, guidance_substeps=3)
    reward.calls.clear()
    s0 = s0_batch(toy, 1)
    smp.plan(s0, warm_start=toy.data[:1].clone(), skip_steps=7, generator=gen(47))  # steps 3, 2, 1
    assert len(reward.calls) == 2 * 3 + 1  # steps 3 and 2 guided (3 substeps each), step 1 not; the ranking
    assert all(k is None for k in reward.calls)  # x0_hat is a clean estimate
    smp = make(toy, reward=reward, n_candidates=2, guidance_substeps=3, guidance_last_step=True)
    reward.calls.clear()
    smp.plan(s0, warm_start=toy.data[:1].clone(), skip_steps=7, generator=gen(47))
    assert len(reward.calls) == 3 * 3 + 1


def test_unknown_guidance_knobs_list_the_choices(toy: Toy) -> None:
    with pytest.raises(DmpcError, match="unknown guidance_mode 'x1'; valid: x0, universal, paper"):
        make(toy, guidance_mode="x1")
    with pytest.raises(DmpcError, match="valid: term, total, none"):
        make(toy, guidance_norm="l2")
    with pytest.raises(DmpcError, match="valid: constant, sigma"):
        make(toy, guidance_schedule="cosine")
    with pytest.raises(DmpcError, match="guidance_substeps"):
        make(toy, guidance_substeps=0)
    from dmpc.spec import parse_task

    with pytest.raises(DmpcError, match="planner.guidance_mode: Input should be 'x0', 'universal' or 'paper'"):
        parse_task({"planner": {"guidance_mode": "bansal"}})


def test_default_scale_depends_on_the_mode(toy: Toy) -> None:
    from dmpc.sampler import DEFAULT_GUIDANCE_SCALE

    assert make(toy).guidance_scale == DEFAULT_GUIDANCE_SCALE["x0"]
    assert make(toy, guidance_mode="paper").guidance_scale == 1.0
    assert make(toy, guidance_mode="paper", guidance_scale=4.0).guidance_scale == 4.0


# -- reward terms without a gradient ---------------------------------------------------------------
def _composite(term: object) -> object:
    from dmpc.rewards import CompositeReward

    return CompositeReward([("fine", 1.0, lambda t: -t.get("pos").pow(2).sum((1, 2))), ("broken", 0.5, term)])


NO_GRADIENT = {
    "detached": lambda t: -t.get("pos").detach().pow(2).sum((1, 2)),
    "item": lambda t: torch.full((t.batch,), t.get("pos").mean().item()),
    "argmax": lambda t: t.get("vel").flatten(1).argmax(1),
    "integer": lambda t: (t.get("pos") * 10).long().sum((1, 2)),
}


@pytest.mark.parametrize("kind", list(NO_GRADIENT))
def test_a_term_without_gradient_is_refused_with_guidance_and_warned_without(
        toy: Toy, kind: str, capsys: pytest.CaptureFixture[str]) -> None:
    reward = _composite(NO_GRADIENT[kind])
    with pytest.raises(DmpcError, match=r"^rewards\.broken: .*guidance cannot follow it"):
        make(toy, reward=reward)
    make(toy, reward=reward, guidance=False)  # ranking only: built, with a warning
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("warning: rewards.broken: ")
    make(toy, reward=_composite(lambda t: -t.get("vel").pow(2).sum((1, 2))))  # a fine term passes silently
    assert capsys.readouterr().err == ""


def test_the_sampler_ab_benchmark_gives_equal_chains_for_equal_samplers(
        repo: object, capsys: pytest.CaptureFixture[str]) -> None:
    """bench_sampler_ab.py with this very module as the "old" one: the two chains of warm plans are equal."""
    import importlib.util
    from pathlib import Path

    root = Path(str(repo))
    spec = importlib.util.spec_from_file_location("bench_sampler_ab", root / "benchmarks" / "bench_sampler_ab.py")
    assert spec is not None and spec.loader is not None
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    threads = torch.get_num_threads()
    try:
        rc = bench.main(["--old", str(root / "dmpc" / "sampler.py"), "--checkpoint", str(root / "dmpc/assets/go2_walk"),
                         "--task", str(root / "tasks/walk.yaml"), "--blocks", "1", "--zero-model"])
    finally:
        torch.set_num_threads(threads)
    assert rc == 0
    out = capsys.readouterr().out.splitlines()
    new_row = next(line for line in out if line.startswith("| new"))
    assert new_row.split("|")[-2].strip() == "0.0e+00"  # the chains' plans are identical
    assert bench.main(["--old", str(root / "no_such_sampler.py")]) == 2
    assert "--old: no such file" in capsys.readouterr().err
