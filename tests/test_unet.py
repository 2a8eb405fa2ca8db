"""Tests of the denoiser architectures (dmpc.models): shapes, conditioning, factory errors."""

from __future__ import annotations

import json

import pytest
import torch
from torch import nn

from dmpc.diffusion import Denoiser, DenoiserWrapper, Normalizer
from dmpc.errors import DmpcError
from dmpc.models import MODELS, build_model, model_arguments, model_names, num_parameters
from dmpc.models.unet import TemporalUNet

TINY = {"channels": 8, "channel_mults": (1, 2), "groups": 4, "emb_dim": 8}



@pytest.mark.parametrize("length,dim", [(1, 3), (5, 7), (12, 60), (13, 9), (33, 4)])
@pytest.mark.parametrize("mults", [(1, 2), (1, 2, 4)])
def test_unet_shapes_any_length(length: int, dim: int, mults: tuple[int, ...]) -> None:
    torch.manual_seed(0)
    model = build_model("unet", length, dim, channels=8, channel_mults=mults, groups=4)
    x = torch.randn(3, length, dim)
    out = model(x, torch.tensor([1, 5, 10]))
    assert out.shape == (3, length, dim)
    assert torch.isfinite(out).all()


@pytest.mark.parametrize("pad_mode", ["replicate", "zeros", "reflect"])
def test_unet_pad_modes(pad_mode: str) -> None:
    model = build_model("unet", 5, 4, **TINY, pad_mode=pad_mode)
    assert model(torch.randn(2, 5, 4), torch.tensor([1, 2])).shape == (2, 5, 4)


def test_transformer_shapes() -> None:
    model = build_model("transformer", 12, 60, width=32, depth=2, heads=4)
    out = model(torch.randn(4, 12, 60), torch.tensor([1, 3, 7, 10]))
    assert out.shape == (4, 12, 60)


@pytest.mark.parametrize("length", [5, 12, 15, 16, 20])
@pytest.mark.parametrize("train", [False, True])
def test_transformer_padded_attention_matches_the_torch_modules(length: int, train: bool) -> None:
    """The padded, masked forward equals nn.TransformerEncoder's own, values and gradients."""
    torch.manual_seed(0)
    model = build_model("transformer", length, 6, width=32, depth=2, heads=4).train(train)
    x = torch.randn(3, length, 6, requires_grad=True)
    k = torch.tensor([1, 4, 9])
    fast = model(x, k)
    (g_fast,) = torch.autograd.grad(fast.square().sum(), x)
    e = model.step_embed(k)[:, None, :]
    h = model.encoder(torch.cat([e, model.inp(x) + model.pos + e], dim=1))[:, 1:]
    ref = model.out(model.norm(h))
    (g_ref,) = torch.autograd.grad(ref.square().sum(), x)
    assert torch.allclose(fast, ref, atol=1e-5), (fast - ref).abs().max()
    assert torch.allclose(g_fast, g_ref, atol=1e-4), (g_fast - g_ref).abs().max()


@pytest.mark.parametrize("name", ["unet", "transformer", "mlp"])
def test_step_embedding_changes_output(name: str) -> None:
    torch.manual_seed(0)
    kwargs = {"unet": TINY, "transformer": {"width": 16, "depth": 1, "heads": 2}, "mlp": {"hidden": 32}}[name]
    model = build_model(name, 12, 6, **kwargs).eval()
    x = torch.randn(1, 12, 6).expand(3, 12, 6)
    out = model(x, torch.tensor([1, 2, 10]))
    assert not torch.allclose(out[0], out[1])
    assert not torch.allclose(out[0], out[2])
    # the same step gives the same output, whatever the batch neighbours
    again = model(x[:1], torch.tensor([2]))
    torch.testing.assert_close(again[0], out[1])


def test_unet_every_parameter_gets_gradient() -> None:
    torch.manual_seed(0)
    model = build_model("unet", 12, 5, channels=8, channel_mults=(1, 2, 4), groups=4)
    model(torch.randn(4, 12, 5), torch.tensor([1, 4, 7, 10])).pow(2).mean().backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert not missing
    assert all(float(p.grad.abs().sum()) > 0 for p in model.parameters())


def test_unet_time_mixing_reaches_whole_window() -> None:
    """A change at the last step reaches the first step's output (the U-Net sees the whole window)."""
    torch.manual_seed(0)
    model = build_model("unet", 12, 4, **TINY).eval()
    x = torch.randn(1, 12, 4)
    y = x.clone()
    y[0, -1] += 3.0
    k = torch.tensor([5])
    assert not torch.allclose(model(x, k)[0, 0], model(y, k)[0, 0])


def test_default_unet_size() -> None:
    model = build_model("unet", 12, 60)
    n = num_parameters(model)
    assert 500_000 <= n <= 2_000_000
    assert 2 * 4 * n < 10e6  # raw + EMA float32 weights fit the 10 MB budget


def test_build_spec_rebuilds_the_same_network() -> None:
    model = build_model("unet", 12, 6, channels=8, channel_mults=[1, 2], groups=4)
    spec = json.loads(json.dumps(model.build_spec))
    assert spec["name"] == "unet" and spec["length"] == 12 and "horizon" not in spec and spec["dim"] == 6
    assert spec["kwargs"]["channel_mults"] == [1, 2] and spec["kwargs"]["kernel_size"] == 5  # defaults filled in
    twin = build_model(spec["name"], spec["length"], spec["dim"], **spec["kwargs"])
    twin.load_state_dict(model.state_dict())
    x, k = torch.randn(2, 12, 6), torch.tensor([3, 9])
    assert torch.equal(model(x, k), twin(x, k))


class _OldNames(Denoiser):
    """A user's model written against the old names: first parameter ``horizon``, and it keeps ``self.horizon``."""

    def __init__(self, horizon: int, dim: int, width: int = 4) -> None:
        super().__init__(horizon, dim)
        self.horizon = horizon  # its own attribute now: dmpc reads ``length``
        self.lin = nn.Linear(dim, dim)

    def forward(self, x_k: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        self.check_input(x_k, k)
        assert x_k.shape[1] == self.horizon == self.length
        return self.lin(x_k)


class _OtherNames(nn.Module):
    """A plugin that is no Denoiser subclass and names its shape parameters its own way."""

    def __init__(self, rows: int, width: int, hidden: int = 3) -> None:
        super().__init__()
        self.length, self.dim = rows, width
        self.lin = nn.Linear(width, width)

    def forward(self, x_k: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        return self.lin(x_k)


@pytest.mark.parametrize("cls,kwargs", [(_OldNames, {"width": 4}), (_OtherNames, {"hidden": 3})])
def test_plugin_models_get_length_and_dim_by_position(monkeypatch: pytest.MonkeyPatch, cls: type,
                                                      kwargs: dict[str, int]) -> None:
    """build_model passes L and D positionally, so a model's own names for them are not arguments."""
    monkeypatch.setitem(MODELS, "plugin", cls)
    assert model_arguments("plugin") == kwargs
    model = build_model("plugin", 7, 3)
    assert model.length == 7 and model.build_spec["kwargs"] == kwargs
    with pytest.raises(DmpcError, match="no argument.*horizon"):
        build_model("plugin", 7, 3, horizon=7)
    wrapper = DenoiserWrapper(model, Normalizer(torch.zeros(3), torch.ones(3)))
    assert wrapper.length == 7 and wrapper(torch.randn(2, 7, 3), torch.tensor([1, 2])).shape == (2, 7, 3)


def test_factory_errors() -> None:
    with pytest.raises(DmpcError, match="unknown model 'unte'.*did you mean 'unet'.*valid: mlp, transformer, unet"):
        build_model("unte", 12, 6)
    with pytest.raises(DmpcError, match="no argument.*chanels.*valid: channels"):
        build_model("unet", 12, 6, chanels=8)
    with pytest.raises(DmpcError, match="groups"):
        build_model("unet", 12, 6, channels=12, groups=8)
    with pytest.raises(DmpcError, match="kernel_size"):
        build_model("unet", 12, 6, kernel_size=4)
    assert model_names() == ["mlp", "transformer", "unet"]


def test_wrong_input_shape_is_refused() -> None:
    model = build_model("unet", 12, 6, **TINY)
    with pytest.raises(DmpcError, match=r"\(B, 12, 6\)"):
        model(torch.randn(2, 11, 6), torch.tensor([1, 2]))
    with pytest.raises(DmpcError, match="k of shape"):
        model(torch.randn(2, 12, 6), torch.tensor([1]))


def test_unet_in_wrapper_physical_units() -> None:
    torch.manual_seed(0)
    model = build_model("unet", 12, 3, **TINY).eval()
    norm = Normalizer(torch.tensor([1.0, -2.0, 0.5]), torch.tensor([2.0, 0.5, 3.0]))
    wrapper = DenoiserWrapper(model, norm)
    tau = torch.randn(2, 12, 3)
    k = torch.tensor([2, 8])
    expected = model(norm.normalize(tau), k) * norm.scale + norm.offset
    torch.testing.assert_close(wrapper(tau, k), expected)
    assert isinstance(model, TemporalUNet)
