"""RewardGradient: the recorded (traced) reward gradient against autograd, its fallbacks and its cache."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import yaml

import dmpc
from dmpc.layout import Trajectory
from dmpc.registry import BuildContext
from dmpc.rewards.composite import CompositeReward
from dmpc.rewards.gradient import CHECKED_CALLS, RewardGradient
from dmpc.robots.go2.constants import layout as go2_layout

L = 12
SNIPPETS = Path(dmpc.__file__).parent / "conf" / "rewards"
# shipped analytic terms, bound as the task loader binds their snippets, with weights that differ
SPECS = {"tracking": ("velocity_tracking", 1.0), "energy": ("energy", 0.5), "posture": ("rear_calf_posture_neg", -2.0),
         "balance": ("balance", 1.0)}


def composite(names: list[str]) -> CompositeReward:
    specs = {}
    for n in names:
        snippet, weight = SPECS[n]
        specs[n] = {**yaml.safe_load((SNIPPETS / f"{snippet}.yaml").read_text()), "weight": weight}
    return CompositeReward.from_specs(BuildContext(layout=go2_layout(), length=L, dt=0.02), specs)


def tau(batch: int = 16, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randn((batch, L, go2_layout().dim), generator=g)


def assert_parts_close(a: list[tuple[float, torch.Tensor]], b: list[tuple[float, torch.Tensor]]) -> None:
    assert [s for s, _ in a] == pytest.approx([s for s, _ in b])
    for (_, ga), (_, gb) in zip(a, b, strict=True):
        assert ga.shape == gb.shape
        assert float((ga - gb).abs().max()) <= 1e-5 * (1.0 + float(gb.abs().max()))


@pytest.mark.parametrize("names", [["tracking"], ["tracking", "energy"], ["tracking", "energy", "posture", "balance"]])
@pytest.mark.parametrize("per_term", [True, False])
def test_recorded_gradient_equals_autograd(names: list[str], per_term: bool) -> None:
    reward = composite(names)
    rec, ref = RewardGradient(go2_layout(), 0.02, trace=True), RewardGradient(go2_layout(), 0.02)
    for i in range(CHECKED_CALLS + 3):  # the checked calls, then the graph alone, on new inputs each time
        x = tau(seed=i)
        assert_parts_close(rec(reward, x, per_term), ref(reward, x, per_term))
    assert rec.trace and rec.failure is None and len(rec._graphs) == 1
    expected = len(names) if per_term else 1
    assert len(ref(reward, tau(), per_term)) == expected


def test_shares_follow_the_weights_and_a_new_weight_records_a_new_graph() -> None:
    reward = composite(["tracking", "energy"])
    rec = RewardGradient(go2_layout(), 0.02, trace=True)
    x = tau()
    for _ in range(CHECKED_CALLS + 1):
        parts = rec(reward, x)
    assert [s for s, _ in parts] == pytest.approx([1.0 / 1.5, 0.5 / 1.5])
    reward.set_weights({"energy": 3.0})
    for _ in range(CHECKED_CALLS + 1):
        parts = rec(reward, x)
    assert [s for s, _ in parts] == pytest.approx([0.25, 0.75])
    assert_parts_close(parts, RewardGradient(go2_layout(), 0.02).autograd(reward, x))
    assert len(rec._graphs) == 2
    reward.set_weights({"energy": 0.0})  # a zero weight drops the part
    assert len(rec(reward, x)) == 1


class BranchOnValue:
    """A reward whose Python control flow reads a tensor's value: not recordable."""

    def __call__(self, traj: Trajectory) -> object:
        v = traj.data[..., 0].mean(-1)
        total = v if float(v.detach().mean()) > 0 else -v

        class Out:
            pass

        out = Out()
        out.total = total  # type: ignore[attr-defined]
        return out


def test_a_value_branch_falls_back_to_autograd_with_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    rec = RewardGradient(go2_layout(), 0.02, trace=True)
    x = tau()
    parts = rec(BranchOnValue(), x)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("dmpc: could not record the reward gradient, using autograd")
    assert not rec.trace and rec.failure
    assert_parts_close(parts, RewardGradient(go2_layout(), 0.02).autograd(BranchOnValue(), x))
    x2 = -x  # the branch flips: autograd follows it
    assert_parts_close(rec(BranchOnValue(), x2), RewardGradient(go2_layout(), 0.02).autograd(BranchOnValue(), x2))


def test_a_graph_that_disagrees_is_dropped(capsys: pytest.CaptureFixture[str]) -> None:
    reward = composite(["tracking"])
    rec = RewardGradient(go2_layout(), 0.02, trace=True)
    x = tau()
    rec(reward, x)  # recorded and checked once
    key = next(iter(rec._graphs))
    names, shares, graph = rec._graphs[key]
    rec._graphs[key] = (names, shares, lambda t: graph(t) + 1.0)  # a graph that went wrong
    parts = rec(reward, x)
    assert "differs from autograd" in capsys.readouterr().err
    assert not rec.trace
    assert_parts_close(parts, RewardGradient(go2_layout(), 0.02).autograd(reward, x))


def test_nan_in_the_reward_reaches_the_gradient() -> None:
    reward = composite(["tracking"])
    rec = RewardGradient(go2_layout(), 0.02, trace=True)
    for i in range(CHECKED_CALLS):
        rec(reward, tau(seed=i))
    x = tau()
    x[3, 4, :] = float("nan")
    (_, g), = rec(reward, x)  # the recorded graph has no NaN check: the sampler's direction check sees it
    assert not bool(torch.isfinite(g[3]).all()) and bool(torch.isfinite(g[0]).all())


def test_a_recorded_graph_keeps_the_recorded_operators_and_their_rounding() -> None:
    """TorchScript's graph optimizations split addmm into mm + add, which rounds differently (here 9.5e-7
    at (16, 8) x (8, 8); a whole Go2 energy plan 2.6e-5-1.2e-4, enough to fail the recorded plan's check):
    a replay runs without them and matches the eager numbers bit for bit, call after call."""
    from dmpc.rewards.gradient import record_graph

    gen = torch.Generator().manual_seed(0)
    x, w, b = torch.randn(16, 8, generator=gen), torch.randn(8, 8, generator=gen), torch.randn(8, generator=gen)

    def fn(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor]:
        return (torch.addmm(b, x, w).tanh(),)

    graph = record_graph(fn, (x, w, b))
    for _ in range(4):  # the profiling executor rewrites a graph after its first runs
        assert torch.equal(graph(x, w, b)[0], fn(x, w, b)[0])


@pytest.mark.parametrize("trace", [False, True])
@pytest.mark.parametrize("per_term", [True, False])
def test_a_weight_zero_term_is_not_evaluated_by_guidance_but_still_reported(trace: bool, per_term: bool) -> None:
    """Guidance differentiates the nonzero-weight terms only (a scheduled neural term at weight 0 would cost a
    model forward per call); the gradients equal those without the term, and evaluating the reward still
    reports it."""
    calls = {"n": 0}

    def counted(traj: Trajectory) -> torch.Tensor:
        calls["n"] += 1
        return traj.data[..., 0].mean(-1)

    base = composite(["tracking", "energy"])
    with_zero = CompositeReward([*base._entries, ("later", 0.0, counted)])
    grad, ref = RewardGradient(go2_layout(), 0.02, trace=trace), RewardGradient(go2_layout(), 0.02)
    for i in range(CHECKED_CALLS + 2):
        x = tau(seed=i)
        parts = grad(with_zero, x, per_term)
        assert [s for s, _ in parts] == [s for s, _ in ref(base, x, per_term)]
        for (_, a), (_, b) in zip(parts, ref(base, x, per_term), strict=True):
            assert torch.equal(a, b) if not trace else float((a - b).abs().max()) <= 1e-5 * (1 + float(b.abs().max()))
    assert calls["n"] == 0
    out = with_zero(Trajectory(tau(), go2_layout(), 0.02))
    assert calls["n"] == 1 and "later" in out.terms
    with_zero.set_weights({"later": 1.0})  # switched on: now it is guided
    grad(with_zero, tau(), per_term)
    assert calls["n"] >= 2
    assert with_zero.active() is with_zero and CompositeReward([("z", 0.0, counted)]).active().names == ["z"]
