"""Schedulers: a contract every scheduler's tests subclass, then DDPM- and DDIM-specific math."""

from __future__ import annotations

import math

import pytest
import torch

from dmpc.diffusion import DDIMScheduler, DDPMScheduler, Scheduler, make_betas, scheduler_from_config
from dmpc.errors import DmpcError


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


@pytest.mark.parametrize("schedule", ["cosine", "linear"])
@pytest.mark.parametrize("K", [1, 3, 10, 100])
def test_alphas_cumprod_is_monotone_from_one_to_noise(schedule: str, K: int) -> None:
    s = DDPMScheduler(K, schedule)
    abar = s.alphas_cumprod
    assert abar.shape == (K + 1,) and abar[0] == 1.0
    assert bool((abar[1:] < abar[:-1]).all()) and bool((abar > 0).all())
    assert bool((s.betas[1:] > 0).all()) and bool((s.betas < 1).all())
    torch.testing.assert_close(abar, torch.cumprod(1 - s.betas, 0))
    if K >= 10:
        assert float(abar[-1]) < 1e-3  # the chain ends (almost) at pure noise


class SchedulerContract:
    """What every scheduler must do; each scheduler's tests subclass this and set :meth:`make`."""

    def make(self) -> Scheduler:
        raise NotImplementedError

    def test_is_a_scheduler(self) -> None:
        assert isinstance(self.make(), Scheduler)

    def test_timesteps_descend_within_1_to_K_and_end_at_zero(self) -> None:
        s = self.make()
        ts = s.timesteps.tolist()
        assert ts == sorted(set(ts), reverse=True) and ts[0] == s.num_train_steps and ts[-1] >= 1
        assert len(ts) == s.num_inference_steps and s.prev_timestep(ts[-1]) == 0
        assert [s.prev_timestep(k) for k in ts[:-1]] == ts[1:]

    def test_timesteps_from_drops_the_first_m(self) -> None:
        s = self.make()
        ts = s.timesteps.tolist()
        for m in range(len(ts)):
            assert s.timesteps_from(m) == ts[m:]
        with pytest.raises(DmpcError, match="skip_steps"):
            s.timesteps_from(len(ts))

    def test_add_noise_matches_the_closed_form(self) -> None:
        s = self.make()
        x0, eps = torch.randn(5, 4, 3, generator=gen(0)), torch.randn(5, 4, 3, generator=gen(1))
        for k in (0, 1, s.num_train_steps):
            a = float(s.alphas_cumprod[k])
            torch.testing.assert_close(s.add_noise(x0, eps, k), math.sqrt(a) * x0 + math.sqrt(1 - a) * eps)

    def test_the_last_step_lands_on_the_x0_prediction(self) -> None:
        s = self.make()
        x0 = torch.randn(4, 6, 2, generator=gen(2))
        last = s.timesteps.tolist()[-1]
        x_k = s.add_noise(x0, torch.randn(4, 6, 2, generator=gen(3)), last)
        if s.posterior_variance(last) == 0.0 or getattr(s, "eta", 1.0) == 0.0:
            torch.testing.assert_close(s.step(x0, last, x_k, gen(4)), x0)

    def test_steps_are_deterministic_with_a_generator(self) -> None:
        s = self.make()
        k = s.timesteps.tolist()[0]
        x0, x_k = torch.randn(2, 3, 4, generator=gen(14)), torch.randn(2, 3, 4, generator=gen(15))
        assert torch.equal(s.step(x0, k, x_k, gen(16)), s.step(x0, k, x_k, gen(16)))

    def test_config_round_trip(self) -> None:
        s = self.make()
        t = scheduler_from_config(s.to_config())
        assert type(t) is type(s) and t.timesteps.tolist() == s.timesteps.tolist()
        torch.testing.assert_close(t.alphas_cumprod, s.alphas_cumprod)

    def test_set_timesteps_refuses_a_bad_list(self) -> None:
        s = self.make()
        for bad in ([], [1, 2], [s.num_train_steps + 1], [3, 3]):
            with pytest.raises(DmpcError, match="timesteps must be"):
                s.set_timesteps(bad)

    def test_an_unknown_step_is_a_user_error(self) -> None:
        s = self.make()
        missing = next(k for k in range(1, s.num_train_steps + 2) if k not in s.timesteps.tolist())
        with pytest.raises(DmpcError, match="not one of"):
            s.step(torch.zeros(1, 1, 1), missing, torch.zeros(1, 1, 1))


class TestDDPM(SchedulerContract):
    def make(self) -> Scheduler:
        return DDPMScheduler(10)

    def test_timesteps_are_every_step(self) -> None:
        s = self.make()
        assert s.timesteps.tolist() == list(range(10, 0, -1))
        assert s.timesteps_from(7) == [3, 2, 1]  # the paper: K = 10, m = 7 -> 3 steps

    def test_another_generator_draws_other_noise(self) -> None:
        s = self.make()
        x0, x_k = torch.randn(2, 3, 4, generator=gen(14)), torch.randn(2, 3, 4, generator=gen(15))
        assert not torch.equal(s.step(x0, 5, x_k, gen(16)), s.step(x0, 5, x_k, gen(17)))


class TestDDIM(SchedulerContract):
    def make(self) -> Scheduler:
        return DDIMScheduler(10, 3)

    def test_trailing_spacing(self) -> None:
        assert self.make().timesteps.tolist() == [10, 7, 3]
        for K, n in [(10, 1), (10, 10), (100, 7), (7, 6)]:
            ts = DDIMScheduler(K, n).timesteps.tolist()
            assert len(ts) == n and ts[0] == K and ts[-1] >= 1


class TestDDIMStochastic(SchedulerContract):
    def make(self) -> Scheduler:
        return DDIMScheduler(20, 4, eta=0.5)


def test_add_noise_matches_the_closed_form() -> None:
    s = DDPMScheduler(10)
    x0 = torch.randn(5, 4, 3, generator=gen(0))
    eps = torch.randn(5, 4, 3, generator=gen(1))
    for k in (0, 1, 5, 10):
        a = float(s.alphas_cumprod[k])
        torch.testing.assert_close(s.add_noise(x0, eps, k), math.sqrt(a) * x0 + math.sqrt(1 - a) * eps)
    ks = torch.tensor([0, 1, 4, 9, 10])
    per = s.add_noise(x0, eps, ks)
    for i, k in enumerate(ks.tolist()):
        torch.testing.assert_close(per[i], s.add_noise(x0[i:i + 1], eps[i:i + 1], k)[0])
    with pytest.raises(DmpcError):
        s.add_noise(x0, eps, 11)
    with pytest.raises(DmpcError):
        s.add_noise(x0, eps, torch.tensor([1, 2]))


def test_ddpm_step_at_k1_returns_the_x0_prediction() -> None:
    s = DDPMScheduler(10)
    x0 = torch.randn(4, 6, 2, generator=gen(2))
    x1 = s.add_noise(x0, torch.randn(4, 6, 2, generator=gen(3)), 1)
    assert s.posterior_variance(1) == 0.0
    torch.testing.assert_close(s.step(x0, 1, x1, gen(4)), x0)


@pytest.mark.parametrize("schedule", ["cosine", "linear"])
@pytest.mark.parametrize("k", [10, 6, 2])
def test_ddpm_step_from_true_x0_samples_the_forward_marginal(schedule: str, k: int) -> None:
    """x_k ~ q(x_k | x0), then x_{k-1} ~ q(x_{k-1} | x_k, x0): x_{k-1} must be ~ N(sqrt(abar) x0, 1 - abar)."""
    s = DDPMScheduler(10, schedule)
    n = 40_000
    x0 = torch.tensor([1.5, -0.5, 0.0]).expand(n, 1, 3)
    x_k = s.add_noise(x0, torch.randn(n, 1, 3, generator=gen(5)), k)
    x_prev = s.step(x0, k, x_k, gen(6))
    a = float(s.alphas_cumprod[k - 1])
    torch.testing.assert_close(x_prev.mean(0), math.sqrt(a) * x0[0], atol=0.03, rtol=0)
    torch.testing.assert_close(x_prev.var(0), torch.full((1, 3), 1 - a), atol=0.03, rtol=0)


def test_posterior_variance_formula() -> None:
    s = DDPMScheduler(10)
    for k in range(1, 11):
        a_k, a_p, beta = (float(s.alphas_cumprod[k]), float(s.alphas_cumprod[k - 1]), float(s.betas[k]))
        assert math.isclose(s.posterior_variance(k), beta * (1 - a_p) / (1 - a_k), rel_tol=1e-12)
    d = DDIMScheduler(10, 3)
    a_k, a_p = float(d.alphas_cumprod[10]), float(d.alphas_cumprod[7])
    assert math.isclose(d.posterior_variance(10), (1 - a_p) / (1 - a_k) * (1 - a_k / a_p), rel_tol=1e-12)
    assert d.posterior_variance(3) == 0.0


def test_ddim_eta0_is_deterministic_and_exact_on_true_x0() -> None:
    d = DDIMScheduler(10, 3, eta=0.0)
    x0 = torch.randn(3, 5, 2, generator=gen(7))
    eps = torch.randn(3, 5, 2, generator=gen(8))
    x_k = d.add_noise(x0, eps, 10)
    out = d.step(x0, 10, x_k, gen(9))
    assert torch.equal(out, d.step(x0, 10, x_k, gen(10)))  # no noise drawn
    torch.testing.assert_close(out, d.add_noise(x0, eps, 7))  # same eps, next level
    torch.testing.assert_close(d.step(x0, 3, d.add_noise(x0, eps, 3)), x0)


def test_ddim_eta1_full_steps_equals_ddpm() -> None:
    ddpm, ddim = DDPMScheduler(10), DDIMScheduler(10, 10, eta=1.0)
    x0 = torch.randn(4, 5, 3, generator=gen(11))
    x_k = torch.randn(4, 5, 3, generator=gen(12))
    for k in (10, 5, 2, 1):
        torch.testing.assert_close(ddim.step(x0, k, x_k, gen(13)), ddpm.step(x0, k, x_k, gen(13)))


def test_clip_sample_clamps_the_x0_prediction() -> None:
    s = DDPMScheduler(10, clip_sample=1.0)
    x0 = torch.full((1, 2, 2), 5.0)
    x_k = torch.zeros(1, 2, 2)
    torch.testing.assert_close(s.step(x0, 1, x_k), torch.ones(1, 2, 2))


def test_training_steps_cover_1_to_K() -> None:
    s = DDIMScheduler(10, 3)
    k = s.sample_training_steps(5000, "cpu", gen(18))
    assert k.dtype == torch.long and int(k.min()) == 1 and int(k.max()) == 10
    assert set(k.tolist()) == set(range(1, 11))


def test_bad_arguments_are_user_errors() -> None:
    with pytest.raises(DmpcError, match="unknown scheduler"):
        scheduler_from_config({"class": "DDPMSchedular"})
    with pytest.raises(DmpcError, match="did you mean 'cosine'"):
        DDPMScheduler(10, "cosin")
    with pytest.raises(DmpcError, match="positive integer"):
        DDPMScheduler(0)
    with pytest.raises(DmpcError, match="num_inference_steps"):
        DDIMScheduler(10, 11)
    with pytest.raises(DmpcError, match="eta"):
        DDIMScheduler(10, 3, eta=-1.0)
    with pytest.raises(DmpcError, match="not one of"):
        DDIMScheduler(10, 3).step(torch.zeros(1, 1, 1), 5, torch.zeros(1, 1, 1))
    with pytest.raises(DmpcError, match="beta_start"):
        make_betas(10, "linear", beta_start=0.5, beta_end=0.1)
