"""Tests of dmpc.apps.train: config validation, a tiny run that learns, resumption after a kill."""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Any

import pytest
import torch
from safetensors.torch import load_file

from dmpc.apps import train as train_mod
from dmpc.apps.train import (
    STATE_FILE,
    TrainConfig,
    learning_rate,
    parse_train_config,
    split_windows,
    train,
    train_on_windows,
)
from dmpc.errors import DmpcError
from dmpc.io.checkpoint import load_checkpoint
from dmpc.layout import Field, Layout

LAYOUT = Layout((Field("pos", 2), Field("vel", 2), Field("act", 1, "action")))
H = 7
TINY_UNET = {"channels": 8, "channel_mults": [1, 2], "groups": 4, "emb_dim": 8}



def sinusoid_windows(n_episodes: int = 24, length: int = 40, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Windows (N, H + 1, 5) of sinusoids with random amplitude, frequency and phase, and their episode ids."""
    g = torch.Generator().manual_seed(seed)
    t = torch.arange(length, dtype=torch.float32)[None, :, None] * 0.1
    amp = torch.rand(n_episodes, 1, 2, generator=g) + 0.5
    freq = torch.rand(n_episodes, 1, 2, generator=g) * 2 + 1
    phase = torch.rand(n_episodes, 1, 2, generator=g) * 2 * math.pi
    pos = amp * torch.sin(freq * t + phase)
    vel = amp * freq * torch.cos(freq * t + phase)
    act = (pos[..., :1] - vel[..., 1:]) * 0.5
    episodes = torch.cat([pos, vel, act], dim=-1)  # (E, T, 5)
    windows = episodes.unfold(1, H + 1, 1).permute(0, 1, 3, 2)  # (E, T - H, H + 1, 5)
    ids = torch.arange(n_episodes)[:, None].expand(-1, windows.shape[1])
    return windows.reshape(-1, H + 1, 5).contiguous(), ids.reshape(-1)


def _cfg(out: Path, **kw: Any) -> TrainConfig:
    base: dict[str, Any] = {"out": str(out), "horizon": H, "steps": 40, "batch_size": 32, "lr": 2e-3,
                            "warmup_steps": 5, "log_every": 10, "val_every": 20, "save_every": 20,
                            "model_kwargs": TINY_UNET, "device": "cpu"}
    base.update(kw)
    return TrainConfig(**base)


def test_config_validation() -> None:
    cfg = parse_train_config({"K": 20, "out": "x"})
    assert cfg.diffusion_steps == 20 and cfg.horizon == 11 and cfg.window == 12
    with pytest.raises(DmpcError, match="train config: btach_size: unknown key; valid: dataset, out"):
        parse_train_config({"btach_size": 3})
    with pytest.raises(DmpcError, match="model: .*unknown model 'unte'"):
        parse_train_config({"model": "unte"})
    with pytest.raises(DmpcError, match="steps"):
        parse_train_config({"steps": 0})
    # operational fields do not enter the hash; numerical ones do
    assert cfg.sha256() == cfg.model_copy(update={"out": "y", "log_every": 7, "device": "cuda"}).sha256()
    assert cfg.sha256() != cfg.model_copy(update={"lr": 1e-2}).sha256()


def test_learning_rate_schedule() -> None:
    cfg = TrainConfig(steps=100, lr=1.0, warmup_steps=10, min_lr_ratio=0.1)
    assert learning_rate(cfg, 0) == pytest.approx(0.1)
    assert learning_rate(cfg, 9) == pytest.approx(1.0)
    assert learning_rate(cfg, 10) == pytest.approx(1.0)
    assert learning_rate(cfg, 99) == pytest.approx(0.1, abs=1e-3)
    assert learning_rate(cfg.model_copy(update={"lr_schedule": "constant"}), 99) == 1.0


def test_split_holds_out_whole_episodes() -> None:
    windows, ids = sinusoid_windows(10)
    tr, va = split_windows(windows.shape[0], ids, 0.2, seed=3)
    assert set(ids[tr].tolist()).isdisjoint(ids[va].tolist())
    assert len(set(ids[va].tolist())) == 2
    assert tr.numel() + va.numel() == windows.shape[0]
    tr2, va2 = split_windows(windows.shape[0], ids, 0.2, seed=3)
    assert torch.equal(va, va2)
    _, none = split_windows(windows.shape[0], ids, 0.0, seed=3)
    assert none.numel() == 0


def test_tiny_run_learns_and_saves(tmp_path: Path) -> None:
    windows, ids = sinusoid_windows()
    cfg = _cfg(tmp_path / "run", steps=150, lr=4e-3, batch_size=64, log_every=25, val_every=75, save_every=75)
    result = train_on_windows(windows, LAYOUT, cfg, episode_ids=ids, dt=0.1)
    losses = [h["loss"] for h in result.history if "loss" in h]
    assert len(losses) == 6
    assert losses[-1] < 0.5 * losses[0], losses
    vals = [h["val_loss"] for h in result.history if "val_loss" in h]
    assert len(vals) == 2 and vals[-1] < vals[0]
    assert result.step == 150 and result.val_loss == vals[-1]

    loaded = load_checkpoint(tmp_path / "run", "cpu")
    assert loaded.step == 150 and loaded.horizon == H and loaded.dt == 0.1 and loaded.layout == LAYOUT
    tau = windows[:4] + 0.3 * torch.randn(4, H + 1, 5)
    k = torch.tensor([1, 3, 6, 10])
    with torch.no_grad():
        assert torch.equal(loaded.wrapper(tau, k), result.ema_wrapper.eval()(tau, k))
    doc = loaded.meta
    assert doc["training"]["config_sha256"] == cfg.sha256()
    assert doc["training"]["config"]["model_kwargs"] == TINY_UNET
    assert len(doc["training"]["dataset"]["sha256"]) == 64
    assert doc["extra"]["val_loss"] == pytest.approx(vals[-1])
    log = [json.loads(line) for line in (tmp_path / "run" / "train_log.jsonl").read_text().splitlines()]
    assert log == json.loads(json.dumps(result.history))


class _Kill(Exception):
    pass


def _kill_at(step: int):  # noqa: ANN202
    def callback(s: int, loss: float) -> None:
        if s == step:
            raise _Kill

    return callback


def test_resume_after_kill_matches_uninterrupted_run(tmp_path: Path) -> None:
    windows, ids = sinusoid_windows(12)
    full = train_on_windows(windows, LAYOUT, _cfg(tmp_path / "full"), episode_ids=ids)

    with pytest.raises(_Kill):
        train_on_windows(windows, LAYOUT, _cfg(tmp_path / "cut"), episode_ids=ids, callback=_kill_at(25))
    state = load_file(str(tmp_path / "cut" / STATE_FILE))
    assert load_checkpoint(tmp_path / "cut", "cpu").step == 20  # the last save before the kill
    assert any(k.startswith("opt.") and k.endswith(".exp_avg_sq") for k in state)
    assert state["rng.train"].dtype == torch.uint8

    seen: dict[str, Any] = {}

    def first_step(s: int, loss: float) -> None:
        seen.setdefault("first", s)

    resumed = train_on_windows(windows, LAYOUT, _cfg(tmp_path / "cut", resume=True), episode_ids=ids,
                               callback=first_step)
    assert seen["first"] == 21 and resumed.step == 40
    for a, b in zip(full.wrapper.model.state_dict().values(), resumed.wrapper.model.state_dict().values(),
                    strict=True):
        assert torch.equal(a, b)
    for a, b in zip(full.ema_wrapper.model.state_dict().values(), resumed.ema_wrapper.model.state_dict().values(),
                    strict=True):
        assert torch.equal(a, b)
    assert resumed.history == full.history


def test_ctrl_c_saves_the_step_it_stopped_at_and_resume_matches(tmp_path: Path) -> None:
    """SIGINT at step 7 (save_every 20): the run saves step 7 on its way out; resuming reaches the same weights."""
    import os
    import signal

    windows, ids = sinusoid_windows(12)
    full = train_on_windows(windows, LAYOUT, _cfg(tmp_path / "full"), episode_ids=ids)

    def interrupt(step: int, loss: float) -> None:
        if step == 7:
            os.kill(os.getpid(), signal.SIGINT)

    with pytest.raises(KeyboardInterrupt, match="interrupted at step 7"):
        train_on_windows(windows, LAYOUT, _cfg(tmp_path / "cut"), episode_ids=ids, callback=interrupt)
    assert load_checkpoint(tmp_path / "cut", "cpu").step == 7
    resumed = train_on_windows(windows, LAYOUT, _cfg(tmp_path / "cut", resume=True), episode_ids=ids)
    for a, b in zip(full.wrapper.model.state_dict().values(), resumed.wrapper.model.state_dict().values(),
                    strict=True):
        assert torch.equal(a, b)


def test_a_flipped_byte_in_the_state_file_is_refused_on_resume(tmp_path: Path) -> None:
    windows, ids = sinusoid_windows(12)
    with pytest.raises(_Kill):
        train_on_windows(windows, LAYOUT, _cfg(tmp_path / "r"), episode_ids=ids, callback=_kill_at(25))
    path = tmp_path / "r" / STATE_FILE
    blob = bytearray(path.read_bytes())
    blob[-40:-36] = bytes(b ^ 0xFF for b in blob[-40:-36])  # inside the last tensor's data
    path.write_bytes(bytes(blob))
    with pytest.raises(DmpcError, match="do not match the sha256"):
        train_on_windows(windows, LAYOUT, _cfg(tmp_path / "r", resume=True), episode_ids=ids)


def test_resume_restores_saved_weights_and_optimizer(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    windows, ids = sinusoid_windows(12)
    with pytest.raises(_Kill):
        train_on_windows(windows, LAYOUT, _cfg(tmp_path / "r"), episode_ids=ids, callback=_kill_at(20))
    state = load_file(str(tmp_path / "r" / STATE_FILE))
    checked: dict[str, bool] = {}
    original_run = train_mod._Run.run

    def spy(self: Any, progress: bool, callback: Any) -> None:  # runs right after restore()
        assert self.step == 20
        for name, v in self.model.state_dict().items():
            assert torch.equal(v, state[f"model.{name}"])
        for name, v in self.ema.state_dict().items():
            assert torch.equal(v, state[f"ema.{name}"])
        opt_state = self.opt.state_dict()["state"]
        assert len(opt_state) == len(list(self.model.parameters()))
        for i, st in opt_state.items():
            assert torch.equal(st["exp_avg"], state[f"opt.{i}.exp_avg"])
            assert torch.equal(st["exp_avg_sq"], state[f"opt.{i}.exp_avg_sq"])
            assert float(st["step"]) == 20.0
        assert torch.equal(self.gen.get_state(), state["rng.train"])
        checked["spy"] = True
        original_run(self, progress, callback)

    monkeypatch.setattr(train_mod._Run, "run", spy)
    result = train_on_windows(windows, LAYOUT, _cfg(tmp_path / "r", resume=True), episode_ids=ids)
    assert checked == {"spy": True} and result.step == 40
    assert load_checkpoint(tmp_path / "r", "cpu").step == 40


def test_resume_refusals(tmp_path: Path) -> None:
    windows, ids = sinusoid_windows(8)
    with pytest.raises(DmpcError, match="resume: no saved run"):
        train_on_windows(windows, LAYOUT, _cfg(tmp_path / "empty", resume=True), episode_ids=ids)
    train_on_windows(windows, LAYOUT, _cfg(tmp_path / "a", steps=10, save_every=10), episode_ids=ids)
    with pytest.raises(DmpcError, match=r"config differs .* lr \(0\.002 saved, 0\.001 now\)"):
        train_on_windows(windows, LAYOUT, _cfg(tmp_path / "a", steps=10, lr=1e-3, resume=True), episode_ids=ids)
    with pytest.raises(DmpcError, match="training data differ"):
        train_on_windows(windows + 1, LAYOUT, _cfg(tmp_path / "a", steps=10, resume=True), episode_ids=ids)
    with pytest.raises(DmpcError, match="already holds a training run"):
        train_on_windows(windows, LAYOUT, _cfg(tmp_path / "a", steps=10), episode_ids=ids)
    # operational fields may change; a finished run resumes to a no-op
    done = train_on_windows(windows, LAYOUT, _cfg(tmp_path / "a", steps=10, resume=True, log_every=3),
                            episode_ids=ids)
    assert done.step == 10
    again = train_on_windows(windows, LAYOUT, _cfg(tmp_path / "a", steps=10, overwrite=True), episode_ids=ids)
    assert again.step == 10
    with pytest.raises(DmpcError, match="resume and overwrite exclude each other"):
        train_on_windows(windows, LAYOUT, _cfg(tmp_path / "a", resume=True, overwrite=True), episode_ids=ids)


def test_input_errors(tmp_path: Path) -> None:
    windows, _ = sinusoid_windows(4)
    with pytest.raises(DmpcError, match=r"training windows must be \(N, 12, 5\)"):
        train_on_windows(windows, LAYOUT, _cfg(tmp_path / "x", horizon=11))
    bad = windows.clone()
    bad[0, 0, 0] = float("nan")
    with pytest.raises(DmpcError, match="NaN"):
        train_on_windows(bad, LAYOUT, _cfg(tmp_path / "x"))
    with pytest.raises(DmpcError, match="model_kwargs: model 'unet' has no argument"):
        train_on_windows(windows, LAYOUT, _cfg(tmp_path / "x", model_kwargs={"width": 3}))
    with pytest.raises(DmpcError, match="dataset: required"):
        train(_cfg(tmp_path / "x"), progress=False)
    with pytest.raises(DmpcError, match="dataset: file not found: .*missing.h5"):
        train(_cfg(tmp_path / "x", dataset=str(tmp_path / "missing.h5")), progress=False)


def test_other_architectures_train(tmp_path: Path) -> None:
    windows, ids = sinusoid_windows(6)
    for name, kw in (("transformer", {"width": 16, "depth": 1, "heads": 2}), ("mlp", {"hidden": 32, "depth": 1})):
        r = train_on_windows(windows, LAYOUT, _cfg(tmp_path / name, steps=5, model=name, model_kwargs=kw,
                                                   val_every=3, log_every=2), episode_ids=ids, progress=True)
        assert load_checkpoint(tmp_path / name, "cpu").meta["model"]["name"] == name
        assert r.step == 5


def _write_dataset(path: Path, n_episodes: int = 6, length: int = 30, dt: float | None = 0.1) -> None:
    from dmpc.io.dataset import DatasetWriter, Episode

    g = torch.Generator().manual_seed(1)
    env_config = {"control_dt": dt} if dt is not None else {}
    with DatasetWriter(path, LAYOUT, env_config, mode="create") as writer:
        for e in range(n_episodes):
            t = torch.arange(length + 1, dtype=torch.float32)[:, None] * 0.1
            freq = 1 + torch.rand(1, 2, generator=g)
            state = torch.cat([torch.sin(freq * t + e), freq * torch.cos(freq * t + e)], dim=1)
            action = state[:length, :1] * 0.5
            writer.add_episode(Episode(observations=state.numpy(), actions=action.numpy(),
                                       rewards=torch.zeros(length).numpy(), terminations=torch.zeros(length).numpy(),
                                       truncations=torch.zeros(length).numpy(), state=state.numpy(),
                                       action=action.numpy()))


def test_train_from_dataset_file(tmp_path: Path) -> None:
    pytest.importorskip("h5py")
    data_path = tmp_path / "demo.h5"
    _write_dataset(data_path)
    cfg = _cfg(tmp_path / "run", dataset=str(data_path), steps=10, save_every=10, val_fraction=0.34)
    out = train(cfg, progress=False)
    loaded = load_checkpoint(out, "cpu")
    assert loaded.dt == 0.1 and loaded.layout == LAYOUT and loaded.step == 10
    info = loaded.meta["training"]["dataset"]
    assert info["path"] == str(data_path.resolve())
    assert info["sha256"] == hashlib.sha256(data_path.read_bytes()).hexdigest()
    extra = loaded.meta["extra"]
    assert extra["n_train_windows"] + extra["n_val_windows"] == 6 * (30 - H)
    assert extra["n_val_windows"] == 2 * (30 - H)  # two whole episodes held out
    # the normalizer saw the training episodes' steps
    assert torch.all(loaded.wrapper.normalizer.scale > 0)
    # no dt in the file: an explicit dt is required
    _write_dataset(tmp_path / "nodt.h5", dt=None)
    with pytest.raises(DmpcError, match="control period"):
        train(_cfg(tmp_path / "run2", dataset=str(tmp_path / "nodt.h5"), steps=1), progress=False)
    assert train(_cfg(tmp_path / "run3", dataset=str(tmp_path / "nodt.h5"), steps=1, dt=0.05),
                 progress=False) == tmp_path / "run3"


def test_cli_no_progress_prints_only_the_checkpoint_and_resumes_either_way(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """`dmpc train --no-progress` (for logs): no bar, no closing line, one `checkpoint:` line; progress is an
    operational field, so a run started without the bar resumes with it."""
    from dmpc.cli import main

    _write_dataset(tmp_path / "demo.h5")
    args = ["train", "--dataset", str(tmp_path / "demo.h5"), "--out", str(tmp_path / "run"), "--horizon", str(H),
            "--batch-size", "8", "--warmup-steps", "1", "--save-every", "2", "--val-every", "2", "--log-every", "1",
            "--model-kwargs", json.dumps(TINY_UNET), "--device", "cpu"]
    assert main([*args, "--steps", "2", "--no-progress"]) == 0
    out = capsys.readouterr()
    assert out.out.splitlines() == [f"checkpoint: {tmp_path / 'run'}"] and out.err == ""
    assert main([*args, "--steps", "2", "--resume"]) == 0  # with the bar this time: the same run
    out = capsys.readouterr().out
    assert "trained 2 steps" in out and out.rstrip().endswith(f"checkpoint: {tmp_path / 'run'}")
    assert load_checkpoint(tmp_path / "run", "cpu").step == 2
