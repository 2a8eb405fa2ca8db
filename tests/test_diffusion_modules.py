"""Normalizer, denoiser wrapper, MLP denoiser and the x0 loss."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

from dmpc.diffusion import DDPMScheduler, Denoiser, DenoiserWrapper, MLPDenoiser, Normalizer, fit, x0_loss
from dmpc.errors import DmpcError


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def data() -> torch.Tensor:
    base = torch.randn(200, 5, 3, generator=gen(0))
    return base * torch.tensor([2.0, 0.1, 1.0]) + torch.tensor([5.0, -1.0, 0.0])


# -- normalizer ----------------------------------------------------------------------------------
def test_meanstd_normalizes_to_zero_mean_unit_std() -> None:
    x = data()
    n = Normalizer.fit(x, "meanstd")
    z = n.normalize(x).reshape(-1, 3)
    torch.testing.assert_close(z.mean(0), torch.zeros(3), atol=1e-5, rtol=0)
    torch.testing.assert_close(z.std(0, unbiased=False), torch.ones(3), atol=1e-5, rtol=0)
    torch.testing.assert_close(n.unnormalize(n.normalize(x)), x)


def test_minmax_maps_data_to_unit_box() -> None:
    x = data()
    n = Normalizer.fit(x, "minmax")
    z = n.normalize(x).reshape(-1, 3)
    torch.testing.assert_close(z.min(0).values, -torch.ones(3))
    torch.testing.assert_close(z.max(0).values, torch.ones(3))


def test_constant_column_gets_unit_scale() -> None:
    x = data()
    x[..., 1] = 3.0
    for mode in ("meanstd", "minmax"):
        n = Normalizer.fit(x, mode)
        assert float(n.scale[1]) == 1.0 and float(n.offset[1]) == 3.0
        assert bool((n.normalize(x)[..., 1] == 0).all())


def test_normalizer_serializes_to_tensors_and_json(tmp_path: Path) -> None:
    from safetensors.torch import load_file, save_file

    n = Normalizer.fit(data(), "minmax")
    save_file(n.to_tensors(), str(tmp_path / "norm.safetensors"))
    back = Normalizer.from_tensors(load_file(str(tmp_path / "norm.safetensors")), n.to_json())
    assert back.mode == "minmax" and back.dim == 3
    assert torch.equal(back.offset, n.offset) and torch.equal(back.scale, n.scale)
    with pytest.raises(DmpcError, match="dim"):
        Normalizer.from_tensors(n.to_tensors(), {"mode": "minmax", "dim": 4})
    with pytest.raises(DmpcError, match="lack"):
        Normalizer.from_tensors({"offset": n.offset}, n.to_config())


def test_normalizer_bad_input_is_a_user_error() -> None:
    with pytest.raises(DmpcError, match="did you mean 'minmax'"):
        Normalizer.fit(data(), "min_max")
    bad = data()
    bad[0, 0, 0] = float("nan")
    with pytest.raises(DmpcError, match="NaN"):
        Normalizer.fit(bad)
    with pytest.raises(DmpcError, match="positive"):
        Normalizer(torch.zeros(2), torch.tensor([1.0, 0.0]))


# -- denoiser and wrapper ------------------------------------------------------------------------
def test_mlp_denoiser_shapes_and_checks() -> None:
    m = MLPDenoiser(5, 3, hidden=32, depth=1)
    assert isinstance(m, Denoiser) and (m.length, m.dim) == (5, 3)
    x = torch.randn(4, 5, 3)
    assert m(x, torch.tensor([1, 2, 3, 10])).shape == (4, 5, 3)
    with pytest.raises(DmpcError, match=r"\(B, 5, 3\)"):
        m(torch.randn(4, 6, 3), torch.ones(4, dtype=torch.long))
    with pytest.raises(DmpcError, match="k of shape"):
        m(x, torch.ones(3, dtype=torch.long))


def test_wrapper_works_in_physical_units() -> None:
    m = MLPDenoiser(5, 3, hidden=32, depth=1)
    n = Normalizer.fit(data())
    w = DenoiserWrapper(m, n)
    tau = data()[:4]
    k = torch.tensor([1, 4, 7, 10])
    torch.testing.assert_close(w(tau, k), n.unnormalize(m(n.normalize(tau), k)))
    assert (w.length, w.dim) == (5, 3) and torch.equal(w.scale, n.scale)
    assert w.device == torch.device("cpu") and w.dtype == torch.float32
    with pytest.raises(DmpcError, match="columns"):
        DenoiserWrapper(MLPDenoiser(5, 4, hidden=8, depth=0), n)
    only_horizon = torch.nn.Linear(3, 3)
    only_horizon.horizon, only_horizon.dim = 5, 3  # the old name for L: refused, not read as L or as H
    with pytest.raises(DmpcError, match="`length`"):
        DenoiserWrapper(only_horizon, n)  # type: ignore[arg-type]


# -- loss and fit --------------------------------------------------------------------------------
class _Recorder(Denoiser):
    """Returns zeros; remembers its inputs."""

    def __init__(self) -> None:
        super().__init__(5, 3)
        self.bias = torch.nn.Parameter(torch.zeros(()))
        self.seen: list[tuple[torch.Tensor, torch.Tensor]] = []

    def forward(self, x_k: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        self.seen.append((x_k, k))
        return torch.zeros_like(x_k) + self.bias


def test_x0_loss_is_the_normalized_mse_with_weights_and_conditioning() -> None:
    x = data()
    n = Normalizer.fit(x)
    rec = _Recorder()
    w = DenoiserWrapper(rec, n)
    s = DDPMScheduler(10)
    tau = x[:8]
    loss = x0_loss(w, s, tau, generator=gen(1))
    expected = n.normalize(tau).pow(2).mean()  # the model predicts 0
    torch.testing.assert_close(loss, expected)
    x_k, k = rec.seen[-1]
    assert k.shape == (8,) and int(k.min()) >= 1 and int(k.max()) <= 10
    weights = torch.zeros(8)
    weights[3] = 8.0
    torch.testing.assert_close(x0_loss(w, s, tau, weights, gen(1)), n.normalize(tau[3]).pow(2).mean() * 8 / 8)
    x0_loss(w, s, tau, generator=gen(2), cond_idx=[0, 2])
    x_k, _ = rec.seen[-1]
    torch.testing.assert_close(x_k[:, 0, [0, 2]], n.normalize(tau)[:, 0, [0, 2]])
    assert not torch.allclose(x_k[:, 0, 1], n.normalize(tau)[:, 0, 1])
    with pytest.raises(DmpcError, match="weights"):
        x0_loss(w, s, tau, torch.ones(7))
    with pytest.raises(DmpcError, match="training batch"):
        x0_loss(w, s, tau[:, :4])


@pytest.fixture
def one_thread() -> Iterator[None]:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny matrices: one thread is fastest and does not fight other processes
    yield
    torch.set_num_threads(threads)


def test_fit_reduces_the_loss_and_is_seeded(one_thread: None) -> None:
    x = data()

    def run() -> tuple[list[float], DenoiserWrapper]:
        torch.manual_seed(1)
        w = DenoiserWrapper(MLPDenoiser(5, 3, hidden=32, depth=1), Normalizer.fit(x))
        return fit(w, DDPMScheduler(10), x, steps=150, batch_size=64, lr=3e-3, generator=gen(3)), w

    losses, w = run()
    again, _ = run()
    assert losses == again
    assert sum(losses[-20:]) / 20 < 0.7 * sum(losses[:20]) / 20
    assert not w.model.training
    with pytest.raises(DmpcError, match="steps"):
        fit(w, DDPMScheduler(10), x, steps=0)
