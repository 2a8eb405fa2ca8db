"""Tests of dmpc.io.checkpoint: bit-exact round trips, the JSON record, refusals, layout checks."""

from __future__ import annotations

import copy
import hashlib
import inspect
import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file

import dmpc.apps.train as train_mod
import dmpc.io.checkpoint as ckpt_mod
from dmpc.assets import ASSETS
from dmpc.diffusion import DDIMScheduler, DDPMScheduler, DenoiserWrapper, MLPDenoiser, Normalizer
from dmpc.errors import DmpcError
from dmpc.io.checkpoint import (
    CheckpointMeta,
    check_layout,
    checkpoint_paths,
    load_checkpoint,
    read_metadata,
    save_checkpoint,
)
from dmpc.layout import Field, Layout, Trajectory
from dmpc.models import build_model
from dmpc.sampler import DiffusionSampler

LAYOUT = Layout((Field("pos", 2, "state", ("x", "y")), Field("vel", 2), Field("act", 1, "action")))
H = 7  # model sees H + 1 = 8 steps



def _wrapper(seed: int = 0) -> tuple[DenoiserWrapper, torch.nn.Module]:
    torch.manual_seed(seed)
    model = build_model("unet", H + 1, LAYOUT.dim, channels=8, channel_mults=(1, 2), groups=4)
    ema = copy.deepcopy(model)
    with torch.no_grad():
        for p in ema.parameters():
            p.add_(0.01 * torch.randn_like(p))
    norm = Normalizer(torch.randn(LAYOUT.dim), torch.rand(LAYOUT.dim) + 0.5, "minmax")
    return DenoiserWrapper(model, norm), ema


def _meta(**kw: object) -> CheckpointMeta:
    base: dict[str, object] = {"layout": LAYOUT, "horizon": H, "dt": 0.02, "step": 123,
                               "train_config": {"lr": 1e-3}, "train_config_sha256": "ab" * 32,
                               "dataset_path": "/data/go2.h5", "dataset_sha256": "cd" * 32}
    base.update(kw)
    return CheckpointMeta(**base)  # type: ignore[arg-type]


def _save(path: Path) -> tuple[DenoiserWrapper, torch.nn.Module]:
    wrapper, ema = _wrapper()
    save_checkpoint(path, wrapper, DDPMScheduler(10, "cosine"), _meta(), ema=ema)
    return wrapper, ema


def test_round_trip_is_bit_exact(tmp_path: Path) -> None:
    wrapper, ema = _save(tmp_path / "go2")
    tau = torch.randn(4, H + 1, LAYOUT.dim) * 3
    k = torch.tensor([1, 4, 7, 10])
    ema_wrapper = DenoiserWrapper(ema, wrapper.normalizer).eval()
    wrapper.eval()
    with torch.no_grad():
        loaded = load_checkpoint(tmp_path / "go2", "cpu")
        assert loaded.weights == "ema"
        assert torch.equal(loaded.wrapper(tau, k), ema_wrapper(tau, k))
        raw = load_checkpoint(tmp_path / "go2", "cpu", weights="model")
        assert raw.weights == "model"
        assert torch.equal(raw.wrapper(tau, k), wrapper(tau, k))
        assert not torch.equal(raw.wrapper(tau, k), loaded.wrapper(tau, k))
    assert loaded.layout == LAYOUT
    assert loaded.horizon == H and loaded.dt == 0.02 and loaded.step == 123
    assert loaded.wrapper.normalizer.mode == "minmax"
    assert torch.equal(loaded.wrapper.normalizer.scale, wrapper.normalizer.scale)
    sched = loaded.scheduler()
    assert isinstance(sched, DDPMScheduler) and sched.num_train_steps == 10
    assert torch.equal(sched.alphas_cumprod, DDPMScheduler(10, "cosine").alphas_cumprod)
    assert not loaded.wrapper.training


@pytest.mark.parametrize("name", ["go2", "go2.json", "go2.safetensors"])
def test_path_forms(tmp_path: Path, name: str) -> None:
    _save(tmp_path / "go2")
    assert load_checkpoint(tmp_path / name, "cpu").step == 123


def test_folder_form(tmp_path: Path) -> None:
    folder = tmp_path / "run"
    folder.mkdir()
    wrapper, _ = _wrapper()
    save_checkpoint(folder, wrapper, DDIMScheduler(10, 3), _meta())  # no EMA: raw weights are used
    assert (folder / "checkpoint.json").is_file() and (folder / "checkpoint.safetensors").is_file()
    loaded = load_checkpoint(folder, "auto")
    assert loaded.weights == "model"
    assert isinstance(loaded.scheduler(), DDIMScheduler)
    assert checkpoint_paths(folder).meta == folder / "checkpoint.json"
    other = tmp_path / "shipped"
    other.mkdir()
    save_checkpoint(other / "go2_walk", wrapper, DDPMScheduler(10), _meta())
    assert checkpoint_paths(other).meta == other / "go2_walk.json"
    assert load_checkpoint(other, "cpu").step == 123


def test_json_records_layout_hashes_and_config(tmp_path: Path) -> None:
    wrapper, _ = _save(tmp_path / "go2")
    doc = json.loads((tmp_path / "go2.json").read_text())
    assert doc["format"] == "dmpc-checkpoint" and doc["format_version"] == 2
    assert doc["layout"] == LAYOUT.to_dict()
    assert Layout.from_dict(doc["layout"]) == LAYOUT
    assert doc["weights_sha256"] == hashlib.sha256((tmp_path / "go2.safetensors").read_bytes()).hexdigest()
    assert doc["training"]["dataset"] == {"path": "/data/go2.h5", "sha256": "cd" * 32}
    assert doc["training"]["config_sha256"] == "ab" * 32 and doc["training"]["config"] == {"lr": 1e-3}
    assert doc["training"]["step"] == 123
    assert doc["scheduler"]["class"] == "DDPMScheduler" and doc["scheduler"]["num_steps"] == 10
    assert doc["scheduler"]["beta_schedule"] == "cosine"
    assert doc["model"]["name"] == "unet" and doc["model"]["kwargs"]["channels"] == 8
    assert doc["model"]["length"] == H + 1 and "horizon" not in doc["model"]  # L; the top-level horizon is H
    assert doc["horizon"] == H and doc["trajectory_length"] == H + 1 and doc["dt"] == 0.02
    assert doc["normalizer"]["mode"] == "minmax"
    assert doc["normalizer"]["scale"] == pytest.approx(wrapper.normalizer.scale.tolist())
    assert doc["weights"] == {"model": True, "ema": True}
    assert "created_utc" in doc and "git" not in json.dumps(doc).lower()
    assert read_metadata(tmp_path / "go2")["horizon"] == H


def as_version_1(meta: Path) -> None:
    """Rewrite a checkpoint's (or reward model's) JSON the way format version 1 wrote it: L under model.horizon."""
    doc = json.loads(meta.read_text())
    spec = doc["model"]
    doc["model"] = {"name": spec["name"], "horizon": spec["length"], "dim": spec["dim"], "kwargs": spec["kwargs"]}
    doc["format_version"] = 1
    meta.write_text(json.dumps(doc, indent=2))


@dataclass
class _Reward:
    total: torch.Tensor
    terms: dict[str, torch.Tensor]


def _home(traj: Trajectory) -> _Reward:
    r = -traj.get("pos").pow(2).sum((1, 2))
    return _Reward(r, {"home": r})


def test_version_1_checkpoints_load_and_plan_identically(tmp_path: Path) -> None:
    """A file whose build spec names L ``horizon`` (version 1: the shipped assets, older runs) still loads."""
    _save(tmp_path / "new")
    for suffix in (".json", ".safetensors"):
        shutil.copy(tmp_path / f"new{suffix}", tmp_path / f"old{suffix}")
    as_version_1(tmp_path / "old.json")
    old, new = load_checkpoint(tmp_path / "old", "cpu"), load_checkpoint(tmp_path / "new", "cpu")
    assert old.meta["format_version"] == 1 and old.meta["model"]["horizon"] == H + 1
    assert old.wrapper.length == new.wrapper.length == H + 1 and old.horizon == new.horizon == H
    plans = []
    for loaded in (old, new):
        sampler = DiffusionSampler(loaded.wrapper, DDIMScheduler(10, 4), _home, None, LAYOUT, 0.02, n_candidates=3)
        plans.append(sampler.plan(torch.zeros(2, 4), generator=torch.Generator().manual_seed(0)))
    assert torch.equal(plans[0].candidates, plans[1].candidates) and torch.equal(plans[0].reward, plans[1].reward)
    save_checkpoint(tmp_path / "again", old.wrapper, old.scheduler(), _meta())  # re-saved: version 2
    again = read_metadata(tmp_path / "again")
    assert again["format_version"] == 2 and again["model"]["length"] == H + 1 and "horizon" not in again["model"]
    shipped = load_checkpoint(ASSETS / "go2_walk_small", "cpu")  # written before the rename
    assert shipped.wrapper.length == shipped.meta["trajectory_length"] == shipped.horizon + 1


def test_ema_only_checkpoint_is_smaller(tmp_path: Path) -> None:
    wrapper, ema = _wrapper()
    full = save_checkpoint(tmp_path / "full", wrapper, DDPMScheduler(10), _meta(), ema=ema)
    slim = save_checkpoint(tmp_path / "slim", wrapper, DDPMScheduler(10), _meta(), ema=ema, include_raw=False)
    assert slim.weights.stat().st_size < 0.6 * full.weights.stat().st_size
    assert load_checkpoint(tmp_path / "slim", "cpu").weights == "ema"
    with pytest.raises(DmpcError, match="holds no 'model' weights"):
        load_checkpoint(tmp_path / "slim", "cpu", weights="model")
    with pytest.raises(DmpcError, match="include_raw=False needs EMA"):
        save_checkpoint(tmp_path / "x", wrapper, DDPMScheduler(10), _meta(), include_raw=False)


def test_missing_files_are_named(tmp_path: Path) -> None:
    with pytest.raises(DmpcError, match=r"checkpoint file not found: .*nothing\.json"):
        load_checkpoint(tmp_path / "nothing", "cpu")
    _save(tmp_path / "go2")
    (tmp_path / "go2.safetensors").unlink()
    with pytest.raises(DmpcError, match=r"checkpoint file not found: .*go2\.safetensors"):
        load_checkpoint(tmp_path / "go2", "cpu")


def test_foreign_and_corrupt_files_are_refused(tmp_path: Path) -> None:
    (tmp_path / "a.json").write_text('{"hello": 1}')
    with pytest.raises(DmpcError, match=r"a\.json: not a dmpc checkpoint"):
        load_checkpoint(tmp_path / "a.json", "cpu")
    (tmp_path / "b.json").write_bytes(b"\x80\x03}q\x00.")  # a pickle, not JSON
    with pytest.raises(DmpcError, match="not valid JSON"):
        load_checkpoint(tmp_path / "b", "cpu")

    # a safetensors file that is not ours, next to a (copied) checkpoint JSON with a matching hash
    _save(tmp_path / "go2")
    save_file({"w": torch.zeros(3)}, str(tmp_path / "c.safetensors"))
    doc = json.loads((tmp_path / "go2.json").read_text())
    doc["weights_sha256"] = hashlib.sha256((tmp_path / "c.safetensors").read_bytes()).hexdigest()
    (tmp_path / "c.json").write_text(json.dumps(doc))
    with pytest.raises(DmpcError, match="not a dmpc checkpoint's weights"):
        load_checkpoint(tmp_path / "c", "cpu")

    # a flipped byte in the weights
    blob = bytearray((tmp_path / "go2.safetensors").read_bytes())
    blob[-5] ^= 0xFF
    (tmp_path / "go2.safetensors").write_bytes(bytes(blob))
    with pytest.raises(DmpcError, match="do not match the sha256"):
        load_checkpoint(tmp_path / "go2", "cpu")


def test_truncated_weights_and_newer_version(tmp_path: Path) -> None:
    _save(tmp_path / "go2")
    doc = json.loads((tmp_path / "go2.json").read_text())
    (tmp_path / "go2.safetensors").write_bytes(b"garbage")
    doc["weights_sha256"] = hashlib.sha256(b"garbage").hexdigest()
    (tmp_path / "go2.json").write_text(json.dumps(doc))
    with pytest.raises(DmpcError, match="not a readable safetensors file"):
        load_checkpoint(tmp_path / "go2", "cpu")
    doc["format_version"] = 99
    (tmp_path / "go2.json").write_text(json.dumps(doc))
    with pytest.raises(DmpcError, match="newer dmpc"):
        load_checkpoint(tmp_path / "go2", "cpu")
    del doc["model"]
    doc["format_version"] = 1
    (tmp_path / "go2.json").write_text(json.dumps(doc))
    with pytest.raises(DmpcError, match="malformed checkpoint metadata.*model"):
        load_checkpoint(tmp_path / "go2", "cpu")


def test_save_refusals(tmp_path: Path) -> None:
    wrapper, _ = _wrapper()
    with pytest.raises(DmpcError, match="horizon H=8"):
        save_checkpoint(tmp_path / "x", wrapper, DDPMScheduler(10), _meta(horizon=8))
    bare = DenoiserWrapper(MLPDenoiser(H + 1, LAYOUT.dim, hidden=8), wrapper.normalizer)  # not from build_model
    with pytest.raises(DmpcError, match="build_model"):
        save_checkpoint(tmp_path / "x", bare, DDPMScheduler(10), _meta())
    with pytest.raises(DmpcError, match="unknown scheduler"):
        save_checkpoint(tmp_path / "x", wrapper, {"class": "Nope"}, _meta())


def test_check_layout_names_the_differences() -> None:
    check_layout(LAYOUT, Layout.from_dict(LAYOUT.to_dict()))
    task = Layout((Field("pos", 3, "state"), Field("act", 1, "action"), Field("extra", 2)))
    with pytest.raises(DmpcError) as info:
        check_layout(LAYOUT, task)
    msg = str(info.value)
    assert "\n" not in msg
    assert "field 'vel' only in the checkpoint" in msg
    assert "field 'extra' only in the task" in msg
    assert "field 'pos' width 2 (checkpoint) vs 3 (task)" in msg
    renamed = Layout((Field("pos", 2, "state", ("x", "z")), Field("vel", 2), Field("act", 1, "action")))
    with pytest.raises(DmpcError, match="field 'pos' element 1 is 'y' \\(checkpoint\\) vs 'z' \\(task\\)"):
        check_layout(LAYOUT, renamed)
    swapped = Layout((Field("vel", 2), Field("pos", 2, "state", ("x", "y")), Field("act", 1, "action")))
    with pytest.raises(DmpcError, match="field order differs"):
        check_layout(LAYOUT, swapped)
    kind = Layout((Field("pos", 2, "state", ("x", "y")), Field("vel", 2), Field("act", 1, "state")))
    with pytest.raises(DmpcError, match="field 'act' kind action \\(checkpoint\\) vs state \\(task\\)"):
        check_layout(LAYOUT, kind)


def test_device_errors() -> None:
    with pytest.raises(DmpcError, match="device"):
        ckpt_mod.resolve_device("gpu0")
    if not torch.cuda.is_available():
        with pytest.raises(DmpcError, match="CUDA is not available"):
            ckpt_mod.resolve_device("cuda")


def test_no_pickle_loading_anywhere() -> None:
    forbidden = ("torch." + "load(", "import " + "pickle", "weights" + "_only")  # split: house grep checks
    for module in (ckpt_mod, train_mod):
        src = inspect.getsource(module)
        assert not any(word in src for word in forbidden)
