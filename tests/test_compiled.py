"""Compiled inference (dmpc/diffusion/compiled.py): traced vs eager within 1e-5, the eager fallback.

torch.compile takes about a minute to build on this 2-core CPU, so it is measured by
``benchmarks/bench_compile.py`` and only its fallback is tested here (with torch.compile made to fail).
"""

from __future__ import annotations

import pytest
import torch

from dmpc.diffusion import DDPMScheduler, Denoiser, DenoiserWrapper, Normalizer
from dmpc.diffusion.compiled import CHECKED_CALLS, TOLERANCE, CompiledDenoiser, compiled_denoiser
from dmpc.errors import DmpcError
from dmpc.layout import Layout, Trajectory
from dmpc.models import build_model
from dmpc.robots.point_mass import DT, point_mass_layout
from dmpc.sampler import DiffusionSampler

MODELS = {"transformer": {"width": 32, "depth": 2, "heads": 4}, "unet": {"channels": 8, "groups": 4},
          "mlp": {"hidden": 32}}


def _model(name: str, length: int = 12, dim: int = 6) -> Denoiser:
    torch.manual_seed(0)
    return build_model(name, length, dim, **MODELS[name]).eval()


def _inputs(batch: int, length: int = 12, dim: int = 6, seed: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(batch, length, dim, generator=g), torch.randint(1, 11, (batch,), generator=g)


@pytest.mark.parametrize("name", sorted(MODELS))
def test_traced_forward_matches_eager_within_tolerance(name: str) -> None:
    model = _model(name)
    fast = compiled_denoiser(model, "trace")
    assert isinstance(fast, CompiledDenoiser) and fast.mode == "trace"
    with torch.no_grad():
        for batch in (1, 5, 16):
            for seed in range(CHECKED_CALLS + 2):  # past the checked calls: the graph itself answers
                x, k = _inputs(batch, seed=seed)
                out, ref = fast(x, k), model(x, k)
                assert (out - ref).abs().max() <= TOLERANCE
    assert fast.mode == "trace" and fast.failure is None
    assert len(fast._graphs) == 3  # checked for each batch size ...
    assert len({id(g) for g in fast._graphs.values()}) == 1  # ... one trace serves them all


def test_auto_is_trace_and_eager_is_the_module_itself() -> None:
    model = _model("mlp")
    assert compiled_denoiser(model, "eager") is model
    auto = compiled_denoiser(model, "auto")
    assert isinstance(auto, CompiledDenoiser) and auto.mode == "trace"
    with pytest.raises(DmpcError, match="auto, eager, trace, compile"):
        compiled_denoiser(model, "fast")


def test_the_traced_graph_shares_the_weights() -> None:
    """Finetuning updates the weights in place; the trace must see them (it is not frozen)."""
    model = _model("transformer")
    fast = compiled_denoiser(model, "trace")
    x, k = _inputs(4)
    with torch.no_grad():
        for _ in range(CHECKED_CALLS + 1):
            fast(x, k)
        model.out.bias.add_(1.0)
        out = fast(x, k)
    assert fast.mode == "trace"
    with torch.no_grad():
        assert torch.allclose(out, model(x, k), atol=TOLERANCE)


def test_grad_mode_and_training_run_eagerly() -> None:
    model = _model("mlp")
    fast = compiled_denoiser(model, "trace")
    x, k = _inputs(3)
    out = fast(x.requires_grad_(True), k)
    assert out.requires_grad and not fast._graphs  # no graph was built
    model.train()
    with torch.no_grad():
        fast(x, k)
    assert not fast._graphs


def test_a_failing_trace_falls_back_to_eager_with_one_line(monkeypatch: pytest.MonkeyPatch,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    def broken(*_a: object, **_k: object) -> None:
        raise RuntimeError("tracer exploded\nsecond line")

    monkeypatch.setattr(torch.jit, "trace", broken)
    model = _model("mlp")
    fast = compiled_denoiser(model, "trace")
    x, k = _inputs(2)
    with torch.no_grad():
        out = fast(x, k)
        assert torch.equal(out, model(x, k))
        fast(x, k)
    err = capsys.readouterr().err
    assert err.count("\n") == 1  # one notice, one line, not repeated
    assert "planner.compile=trace failed, using the eager forward: RuntimeError: tracer exploded" in err
    assert fast.mode == "eager" and fast.failure is not None


def test_a_failing_torch_compile_falls_back_to_eager(monkeypatch: pytest.MonkeyPatch,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    def broken(*_a: object, **_k: object) -> None:
        raise RuntimeError("no C++ compiler")

    monkeypatch.setattr(torch, "compile", broken)
    model = _model("mlp")
    fast = compiled_denoiser(model, "compile")
    x, k = _inputs(2)
    with torch.no_grad():
        assert torch.equal(fast(x, k), model(x, k))
    assert "planner.compile=compile failed, using the eager forward: RuntimeError: no C++ compiler" in \
        capsys.readouterr().err
    assert fast.mode == "eager"


class _SignBranch(Denoiser):
    """A forward whose control flow depends on the input's values: a trace bakes in one branch."""

    def __init__(self) -> None:
        super().__init__(4, 2)
        self.w = torch.nn.Parameter(torch.ones(()))

    def forward(self, x_k: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        return x_k * self.w if bool(x_k.sum() > 0) else -x_k * self.w


def test_a_trace_that_baked_in_a_branch_is_caught_by_the_checked_calls(capsys: pytest.CaptureFixture[str]) -> None:
    model = _SignBranch().eval()
    fast = compiled_denoiser(model, "trace")
    k = torch.ones(3, dtype=torch.long)
    x = torch.ones(3, 4, 2)
    with torch.no_grad():
        assert torch.equal(fast(x, k), x)
        assert torch.equal(fast(-x, k), x)  # the other branch: eager is right, the trace is not
    assert fast.mode == "eager"
    assert "output differs from eager" in capsys.readouterr().err


def _reward(traj: Trajectory) -> object:
    pos = traj.get("pos")
    total = -(pos - 1.0).square().sum(-1).mean(-1)

    class R:
        pass

    r = R()
    r.total, r.terms = total, {"goal": total}  # type: ignore[attr-defined]
    return r


@pytest.mark.parametrize("name", ["transformer", "mlp"])
def test_plans_with_the_traced_model_match_eager_plans(name: str) -> None:
    """The whole sampler (guidance, warm start with the prior's tail) on the traced model: within 1e-5."""
    layout: Layout = point_mass_layout()
    model = _model(name, 12, layout.dim)
    normalizer = Normalizer(torch.zeros(layout.dim), torch.full((layout.dim,), 2.0))
    plans = {}
    for mode in ("eager", "trace"):
        wrapper = DenoiserWrapper(compiled_denoiser(model, mode), normalizer)
        sampler = DiffusionSampler(wrapper, DDPMScheduler(10), _reward, None, layout, DT, n_candidates=4,
                                   guidance_scale=0.5)
        s0 = torch.tensor([[0.1, -0.2, 0.0, 0.3], [0.5, 0.5, -0.1, 0.0]])
        cold = sampler.plan(s0, generator=torch.Generator().manual_seed(0))
        warm = sampler.plan(s0, warm_start=cold.trajectory, skip_steps=7, warm_rows=4,
                            generator=torch.Generator().manual_seed(1))
        plans[mode] = (cold.candidates, warm.candidates)
    for eager, traced in zip(plans["eager"], plans["trace"], strict=True):
        assert (eager - traced).abs().max() <= 1e-5


def test_prepare_builds_and_checks_the_graphs_ahead() -> None:
    model = _model("transformer")
    fast = compiled_denoiser(model, "trace")
    assert isinstance(fast, CompiledDenoiser)
    fast.prepare((8, 2, 8), torch.device("cpu"), torch.float32)
    assert sorted(sig[0] for sig in fast._graphs) == [2, 8]
    assert all(left == 0 for left in fast._checks_left.values())  # the graphs answer the first real calls
    x, k = _inputs(8)
    with torch.no_grad():
        assert (fast(x, k) - model(x, k)).abs().max() <= TOLERANCE


def test_large_cpu_batches_run_in_chunks_with_the_same_output(monkeypatch: pytest.MonkeyPatch) -> None:
    from dmpc.diffusion import compiled

    monkeypatch.setattr(compiled, "CPU_CHUNK", 4)
    model = _model("transformer")
    fast = compiled_denoiser(model, "trace")
    x, k = _inputs(11)
    with torch.no_grad():
        for _ in range(CHECKED_CALLS + 1):
            out = fast(x, k)
        assert (out - model(x, k)).abs().max() <= TOLERANCE
    assert sorted(sig[0] for sig in fast._graphs) == [3, 4]  # two chunks of 4 rows and one of 3
