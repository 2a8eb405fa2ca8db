"""Reward-weighted finetuning: the weights against hand-computed values, realized returns, one Go2
iteration that trains and saves, resumption after an interrupt, and the refusals."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from dmpc.apps import finetune as ft
from dmpc.apps.finetune import (
    STATE_FILE,
    FinetuneConfig,
    ReplayBuffer,
    ReturnSpec,
    cut_windows,
    finetune,
    reward_weights,
)
from dmpc.apps.train import TrainConfig, train_on_windows
from dmpc.errors import DmpcError
from dmpc.io.checkpoint import load_checkpoint
from dmpc.layout import Field, Layout

H = 4
K = 3
TASK = Path(__file__).resolve().parent.parent / "tasks" / "walk.yaml"
# a short, cheap planner: H = 4, D = 1, K = 3 DDPM steps, m = 1, two candidates
PLANNER = [f"planner.horizon={H}", "planner.replan_margin=1", f"planner.steps={K}", "planner.cache_skip=1",
           "planner.n_candidates=2"]
TINY_MLP = {"hidden": 32, "depth": 1, "emb_dim": 8}



# -- the weights -----------------------------------------------------------------------------
def test_reward_weights_hand_computed() -> None:
    r = torch.tensor([1.0, 2.0, 3.0, 4.0])
    w = reward_weights(r, 1.0, 2)  # keep e^3, e^4; mean over all four = (e^3 + e^4) / 4
    e3, e4 = math.exp(3), math.exp(4)
    expected = [0.0, 0.0, 4 * e3 / (e3 + e4), 4 * e4 / (e3 + e4)]
    assert w.tolist() == pytest.approx(expected, rel=1e-6)
    assert float(w.mean()) == pytest.approx(1.0)
    # all kept, T = 0.5: w_i = e^{2 R_i} / mean_j e^{2 R_j}
    w = reward_weights(r, 0.5, 4)
    ex = [math.exp(2 * x) for x in (1, 2, 3, 4)]
    assert w.tolist() == pytest.approx([4 * x / sum(ex) for x in ex], rel=1e-6)
    # top-1 of three: everything on the best one, normalized to mean 1 -> N
    assert reward_weights(torch.tensor([0.3, -1.0, 0.2]), 0.1, 1).tolist() == pytest.approx([3.0, 0.0, 0.0])
    # order does not matter, huge returns do not overflow, equal returns give equal weights
    assert reward_weights(torch.tensor([4.0, 1.0, 3.0, 2.0]), 1.0, 2).tolist() == pytest.approx(
        [expected[3], 0.0, expected[2], 0.0], rel=1e-6)
    big = reward_weights(torch.tensor([1000.0, 999.0]), 0.01, 2)
    assert torch.isfinite(big).all() and float(big.mean()) == pytest.approx(1.0)
    assert reward_weights(torch.full((5,), 7.0), 0.3, 5).tolist() == pytest.approx([1.0] * 5)


def test_reward_weights_refusals() -> None:
    r = torch.tensor([1.0, 2.0, 3.0, 4.0])
    for bad_t in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(DmpcError, match="temperature"):
            reward_weights(r, bad_t, 2)
    for bad_k in (0, 5):
        with pytest.raises(DmpcError, match=r"top_k: must be an integer in \[1, 4\]"):
            reward_weights(r, 1.0, bad_k)
    with pytest.raises(DmpcError, match="NaN"):
        reward_weights(torch.tensor([1.0, float("nan")]), 1.0, 1)


def test_config_refusals_are_one_line() -> None:
    cases = [({"temperature": 0}, "temperature"), ({"temperature": -0.5}, "temperature"),
             ({"top_k": 300, "batch_size": 128}, "top_k: 300 exceeds batch_size 128"),
             ({"mix_ratio": 0.5}, "mix_ratio"), ({"tempreature": 1.0}, "tempreature: unknown key"),
             ({"checkpoint": None}, "checkpoint: required"),
             ({"episode_baseline": True, "command_bins": 2}, "choose one baseline")]
    for extra, match in cases:
        values: dict[str, Any] = {"checkpoint": "c", **extra}
        with pytest.raises(DmpcError, match=match) as info:
            FinetuneConfig(**values)
        assert "\n" not in str(info.value)


# -- realized returns and the buffer --------------------------------------------------------
LAYOUT = Layout((Field("base_lin_vel", 3), Field("base_ang_vel", 3), Field("command", 3), Field("a", 1, "action")))


def test_realized_returns_hand_computed() -> None:
    from dmpc.robots.go2.returns import TrackingReturn

    spec = ReturnSpec(TrackingReturn(lin=1.0, yaw=0.5, alive=0.2, sigma=0.25), fall_penalty=1.0, fall_window=1)
    rows = torch.zeros((6, LAYOUT.dim))
    rows[:, 6] = 0.5  # command vx = 0.5
    rows[:, 0] = torch.tensor([0.5, 0.5, 0.0, 0.0, 0.5, 0.5])  # vx: on, on, off, off | second segment: on, on
    r_on, r_off = 1.0 + 0.5 + 0.2, math.exp(-0.25 / 0.25) + 0.5 + 0.2
    # two segments: 4 rows that end in a fall, then 2 rows that do not; windows of 2 rows
    ws = cut_windows(rows, torch.tensor([4, 2]), torch.tensor([True, False]), 2, 1, spec, LAYOUT)
    assert ws.starts.tolist() == [0, 1, 2, 4]
    # fall_window 1: windows whose last row is within 1 step of the segment's last row (3) are penalized
    assert ws.fell.tolist() == [False, True, True, False]
    expected = [r_on, (r_on + r_off) / 2 - 1.0, r_off - 1.0, r_on]
    assert ws.returns.tolist() == pytest.approx(expected, rel=1e-6)
    assert ws.gather(torch.tensor([3])).shape == (1, 2, LAYOUT.dim)


def test_command_advantage_hand_computed() -> None:
    """Each window's return minus the mean return of its command cell, the cells and means shared by the pools."""
    from dmpc.io.windows import WindowSet

    rows = torch.zeros((6, LAYOUT.dim))
    rows[:, 6] = torch.tensor([1.0, 0.9, 0.8, -0.8, -0.8, -0.7])  # command vx: three forward, three backward
    rows[:, 8] = torch.tensor([0.0, 0.0, 0.0, 0.0, 1.0, 0.0])  # yaw: one backward window also turns
    returns = torch.tensor([1.6, 1.4, 1.5, 0.3, 0.1, 0.5])
    ws = WindowSet(rows, torch.arange(6), 1, returns=returns)
    (adv,) = ft.command_advantage([ws], LAYOUT, 2)
    # cells (2 bins per component over [min, max]): vx forward / backward; yaw 0 / 1; vy constant
    assert adv.returns.tolist() == pytest.approx([0.1, -0.1, 0.0, -0.1, 0.0, 0.1], abs=1e-6)
    assert adv.rows is ws.rows and adv.starts is ws.starts and ws.returns is returns  # nothing else changes
    # absolute returns: the top 3 are the forward windows; advantages keep the best of each command
    assert set(torch.topk(returns, 3).indices.tolist()) == {0, 1, 2}
    kept = reward_weights(adv.returns, 1.0, 3).nonzero().flatten().tolist()
    assert {0, 5} <= set(kept)
    (one,) = ft.command_advantage([ws], LAYOUT, 1)
    assert one.returns.tolist() == pytest.approx((returns - returns.mean()).tolist(), abs=1e-6)
    # two pools share the cells and their means: a demonstration keeps its lead over a rollout of its command
    demo = WindowSet(rows[:1].clone(), torch.arange(1), 1, returns=torch.tensor([2.5]))  # forward, yaw 0
    pooled, pooled_demo = ft.command_advantage([ws, demo], LAYOUT, 2)
    forward_mean = (1.6 + 1.4 + 1.5 + 2.5) / 4
    assert pooled_demo.returns.tolist() == pytest.approx([2.5 - forward_mean], abs=1e-6)
    assert pooled.returns[:3].tolist() == pytest.approx([r - forward_mean for r in (1.6, 1.4, 1.5)], abs=1e-6)
    assert pooled.returns[3:].tolist() == pytest.approx(adv.returns[3:].tolist(), abs=1e-6)
    empty = WindowSet(rows[:0], torch.arange(0), 1, returns=torch.zeros(0))
    assert ft.command_advantage([empty], LAYOUT, 2)[0] is empty
    with pytest.raises(DmpcError, match="no 'command' field"):
        ft.command_advantage([ws], Layout((Field("x", 2), Field("a", 1, "action"))), 2)


def test_episode_advantage_hand_computed() -> None:
    """A window's return minus its episode's mean return without the fall penalty; pre-fall windows keep it."""
    from dmpc.io.windows import WindowSet

    rows = torch.zeros((6, LAYOUT.dim))
    # episode 0 (easy): 1.6, 1.4, 1.5; episode 1 (a hard randomization): 1.0, 1.2, and a window before its fall
    returns = torch.tensor([1.6, 1.4, 1.5, 1.0, 1.2, 1.1 - 2.0])
    fell = torch.tensor([False, False, False, False, False, True])
    ws = WindowSet(rows, torch.arange(6), 1, episode_ids=torch.tensor([0, 0, 0, 7, 7, 7]), returns=returns, fell=fell)
    adv = ft.episode_advantage(ws, fall_penalty=2.0)
    assert adv.returns.tolist() == pytest.approx([0.1, -0.1, 0.0, -0.1, 0.1, 0.0 - 2.0], abs=1e-6)
    assert adv.rows is ws.rows and ws.returns is returns  # nothing else changes
    # absolute returns keep only the easy episode's windows; advantages keep the best of each episode
    assert set(torch.topk(returns, 2).indices.tolist()) == {0, 2}
    assert set(reward_weights(adv.returns, 1.0, 2).nonzero().flatten().tolist()) == {0, 4}
    with pytest.raises(DmpcError, match="episode ids"):
        ft.episode_advantage(WindowSet(rows, torch.arange(6), 1, returns=returns, fell=fell), 2.0)
    empty = WindowSet(rows[:0], torch.arange(0), 1, returns=torch.zeros(0))
    assert ft.episode_advantage(empty, 2.0) is empty


def test_cut_windows_records_each_windows_episode() -> None:
    """cut_windows gives every window its segment's index, which the episode baseline groups by."""
    spec = ft.ReturnSpec(lambda rows, layout: rows[:, 0].to(torch.float64), fall_penalty=1.0, fall_window=0)
    rows = torch.arange(9, dtype=torch.float32)[:, None].repeat(1, 2)
    ws = ft.cut_windows(rows, torch.tensor([4, 2, 3]), torch.tensor([False, False, True]), 2, 1, spec, LAYOUT)
    assert ws.episode_ids.tolist() == [0, 0, 0, 1, 2, 2] and ws.fell.tolist() == [False] * 5 + [True]
    assert ws.returns.tolist() == pytest.approx([0.5, 1.5, 2.5, 4.5, 6.5, 7.5 - 1.0])
    adv = ft.episode_advantage(ws, 1.0)
    assert adv.returns.tolist() == pytest.approx([-1.0, 0.0, 1.0, 0.0, -0.5, 0.5 - 1.0])


def test_replay_buffer_keeps_the_newest_windows() -> None:
    buf = ReplayBuffer(length=3, stride=1, capacity=10, dim=2)
    for it in range(4):
        buf.add([(np.full((6, 2), it, np.float32), False)], it)  # 4 windows per segment
    assert buf.num_windows == 8 and buf.seg_iter.tolist() == [2, 3]
    assert float(buf.rows[0, 0]) == 2.0
    buf.add([(np.zeros((20, 2), np.float32), True)], 4)  # bigger than the capacity alone: kept anyway
    assert buf.seg_iter.tolist() == [4] and buf.num_windows == 18
    again = ReplayBuffer(3, 1, 10, 2)
    again.load_tensors(buf.to_tensors())
    assert torch.equal(again.rows, buf.rows) and again.seg_fell.tolist() == [True]


# -- one Go2 iteration, resume, refusals ----------------------------------------------------
def _go2_windows(n_envs: int = 3, steps: int = 20) -> torch.Tensor:
    from dmpc.robots.go2 import Go2Env

    rows = []
    for seed in range(n_envs):
        env = Go2Env()
        _, info = env.reset(seed=seed)
        for _ in range(steps):
            a = np.random.default_rng(seed).normal(0.0, 0.2, size=12)
            state = info["state"]
            _, _, _, _, info = env.step(a)
            rows.append(np.concatenate([state, info["action"]]))
        env.close()
    arr = torch.as_tensor(np.asarray(rows), dtype=torch.float32).view(n_envs, steps, -1)
    return arr.unfold(1, H + 1, 1).permute(0, 1, 3, 2).reshape(-1, H + 1, arr.shape[-1]).contiguous()


@pytest.fixture(scope="module")
def prior(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny Go2 prior (an MLP, K = 3, H = 4), trained for a few steps: plumbing, not walking."""
    from dmpc.robots.go2 import layout

    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("prior")
    cfg = TrainConfig(out=str(out), horizon=H, steps=5, batch_size=16, warmup_steps=0, diffusion_steps=K,
                      model="mlp", model_kwargs=TINY_MLP, device="cpu", val_fraction=0.0, save_every=5, log_every=5)
    train_on_windows(_go2_windows(), layout(), cfg)
    return out


def _cfg(prior: Path, out: Path, **kw: Any) -> FinetuneConfig:
    base: dict[str, Any] = {"checkpoint": str(prior), "task": str(TASK), "overrides": PLANNER, "out": str(out),
                            "iterations": 1, "envs": 1, "rollout_seconds": 1.0, "steps_per_iteration": 3,
                            "batch_size": 16, "top_k": 4, "lr": 1e-3, "device": "cpu", "progress": False}
    base.update(kw)
    return FinetuneConfig(**base)


def test_one_iteration_changes_the_weights_and_writes_state(prior: Path, tmp_path: Path) -> None:
    before = load_checkpoint(prior, "cpu").wrapper.model.state_dict()
    result = finetune(_cfg(prior, tmp_path / "ft"))
    assert result.iteration == 1 and len(result.history) == 1
    h = result.history[0]
    assert h["env_steps"] > 0 and h["episodes"] == 1 and h["new_windows"] > 0 and h["loss"] is not None
    assert h["plans"] >= 1 and h["return_mean"] is not None
    after = result.wrapper.model.state_dict()
    assert any(not torch.equal(before[k], after[k]) for k in before)
    out = tmp_path / "ft"
    for name in (STATE_FILE, "checkpoint.json", "checkpoint.safetensors", "returns.json", "returns.png"):
        assert (out / name).is_file(), name
    assert json.loads((out / "returns.json").read_text())[0]["iteration"] == 1
    state = load_file(out / STATE_FILE)
    assert int(state["buffer.seg_len"].sum()) == h["env_steps"] == state["buffer.rows"].shape[0]
    assert any(k.startswith("opt.") for k in state)
    reloaded = load_checkpoint(out, "cpu")  # the finetuned planner loads like any checkpoint
    assert all(torch.equal(reloaded.wrapper.model.state_dict()[k], after[k]) for k in after)
    with pytest.raises(DmpcError, match="already holds a finetuning run"):
        finetune(_cfg(prior, out))


def test_resume_after_an_interrupt_continues_the_saved_iteration(prior: Path, tmp_path: Path,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    full = finetune(_cfg(prior, tmp_path / "full", iterations=2))
    real = ft.rollout_planner
    calls = {"n": 0}

    def interrupted(*args: Any, **kwargs: Any) -> Any:
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt  # killed during the second iteration's rollout
        return real(*args, **kwargs)

    monkeypatch.setattr(ft, "rollout_planner", interrupted)
    with pytest.raises(KeyboardInterrupt):
        finetune(_cfg(prior, tmp_path / "cut", iterations=2))
    monkeypatch.setattr(ft, "rollout_planner", real)
    saved = json.loads((tmp_path / "cut" / "returns.json").read_text())
    assert [h["iteration"] for h in saved] == [1]  # the first iteration survived, the second is lost
    with pytest.raises(DmpcError, match="resume: the config differs .* lr"):
        finetune(_cfg(prior, tmp_path / "cut", iterations=2, resume=True, lr=5e-4))
    resumed = finetune(_cfg(prior, tmp_path / "cut", iterations=2, resume=True))
    assert resumed.iteration == 2 and [h["iteration"] for h in resumed.history] == [1, 2]
    # every random stream is derived from (seed, iteration): the resumed run is the uninterrupted one
    a, b = load_file(tmp_path / "full" / STATE_FILE), load_file(tmp_path / "cut" / STATE_FILE)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert resumed.history[1]["env_steps"] == full.history[1]["env_steps"]


def test_layout_mismatch_refused(tmp_path: Path) -> None:
    from dmpc.robots.point_mass import point_mass_layout

    out = tmp_path / "pm"
    windows = torch.randn(40, H + 1, 6)
    train_on_windows(windows, point_mass_layout(), TrainConfig(out=str(out), horizon=H, steps=1, batch_size=4,
                                                               warmup_steps=0, diffusion_steps=K, model="mlp",
                                                               model_kwargs=TINY_MLP, device="cpu",
                                                               val_fraction=0.0))
    with pytest.raises(DmpcError) as info:
        finetune(_cfg(out, tmp_path / "ft"))
    msg = str(info.value)
    assert "\n" not in msg and "layout does not match" in msg and "'pos' only in the checkpoint" in msg


def test_from_scratch_fits_the_normalizer_from_the_first_rollouts(tmp_path: Path) -> None:
    cfg = _cfg(Path("unused"), tmp_path / "scratch", checkpoint=None, from_scratch=True, model="mlp",
               model_kwargs=TINY_MLP)
    result = finetune(cfg)
    norm = result.wrapper.normalizer
    assert not torch.equal(norm.scale, torch.ones_like(norm.scale))  # no longer the identity
    doc = json.loads((tmp_path / "scratch" / "checkpoint.json").read_text())
    assert doc["extra"]["finetune"]["prior"]["from_scratch"] is True
    assert result.history[0]["env_steps"] > 0


def test_cli_refusals_exit_2_one_line() -> None:
    from conftest import run_cli

    cases = [(("finetune", "--checkpoint", "c", "--temperature", "0"), "temperature"),
             (("finetune", "--checkpoint", "c", "--top-k", "200", "--batch-size", "100"), "top_k: 200 exceeds"),
             (("train-reward", "--dataset", "x.h5", "--label", "height"), "unknown label 'height'")]
    for args, match in cases:
        out = run_cli(*args)
        assert out.returncode == 2, (args, out.stderr)
        assert len(out.stderr.strip().splitlines()) == 1 and "Traceback" not in out.stderr, out.stderr
        assert match in out.stderr and out.stderr.startswith(f"dmpc {args[0]}: error: "), out.stderr


def test_out_of_range_windows_are_left_out() -> None:
    from dmpc.apps.finetune import windows_in_range
    from dmpc.diffusion.normalizer import Normalizer
    from dmpc.io.windows import WindowSet

    rows = torch.zeros((6, 2))
    rows[3, 1] = 5.0  # 50 scales away in column 1 (scale 0.1)
    ws = WindowSet(rows, torch.tensor([0, 1, 2, 3, 4]), 2, returns=torch.arange(5.0),
                   fell=torch.zeros(5, dtype=torch.bool))
    norm = Normalizer(torch.zeros(2), torch.tensor([1.0, 0.1]))
    kept = windows_in_range(ws, norm, 20.0)
    assert kept.starts.tolist() == [0, 1, 4] and kept.returns.tolist() == [0.0, 1.0, 4.0]  # 2, 3 hold row 3
    assert windows_in_range(ws, norm, None) is ws and windows_in_range(ws, norm, 60.0).num_windows == 5


def test_several_datasets_share_the_dataset_part_of_each_minibatch(prior: Path, tmp_path: Path,
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """`dataset: [a, b]` with mix_ratio 0.5 and batch 16: 8 buffer windows, then 4 from a and 4 from b."""
    from dmpc.robots.go2 import layout

    dim, marks = layout().dim, {"a.h5": 1000.0, "b.h5": -1000.0}

    def fake_windows(path: str, length: int, *_: Any) -> ft.WindowSet:
        rows = torch.full((30, dim), marks[path])
        n = 30 - length + 1
        return ft.WindowSet(rows, torch.arange(n), length, returns=torch.zeros(n),
                            fell=torch.zeros(n, dtype=torch.bool))

    seen: list[torch.Tensor] = []
    real_loss = ft.x0_loss

    def spy(wrapper: Any, scheduler: Any, batch: torch.Tensor, *args: Any, **kwargs: Any) -> torch.Tensor:
        seen.append(batch[:, 0, 0].clone())
        return real_loss(wrapper, scheduler, batch.clamp(-5, 5), *args, **kwargs)

    monkeypatch.setattr(ft, "dataset_windows", fake_windows)
    monkeypatch.setattr(ft, "x0_loss", spy)
    cfg = _cfg(prior, tmp_path / "two", dataset=["a.h5", "b.h5"], mix_ratio=0.5)
    assert cfg.datasets == ["a.h5", "b.h5"]
    finetune(cfg)
    assert len(seen) == cfg.steps_per_iteration
    for first in seen:
        assert first.shape == (16,)
        assert int((first == 1000.0).sum()) == 4 and int((first == -1000.0).sum()) == 4
        assert bool((first[:8].abs() < 1000.0).all())  # the buffer part comes first
    meta = json.loads((tmp_path / "two" / "checkpoint.json").read_text())
    assert meta["training"]["dataset"]["path"] == "a.h5, b.h5"
    with pytest.raises(DmpcError, match="dataset: an empty list"):
        _cfg(prior, tmp_path / "none", dataset=[], mix_ratio=0.5)


def test_command_bins_reach_training_as_shared_cell_advantages(prior: Path, tmp_path: Path,
                                                               monkeypatch: pytest.MonkeyPatch) -> None:
    """With command_bins the buffer and dataset windows reach training with cell means 0 over both pools."""
    pools: list[list[ft.WindowSet]] = []
    real_train = ft._Finetune._train

    def spy(self: Any, windows: ft.WindowSet, datasets: list[ft.WindowSet], view: Any) -> Any:
        pools.append([windows, *datasets])
        return real_train(self, windows, datasets, view)

    monkeypatch.setattr(ft._Finetune, "_train", spy)
    data = tmp_path / "demo.h5"
    from dmpc.apps.collect import collect

    collect(data, 2, seconds=0.5, workers=1, seed=0, vx=(-0.8, 0.8), progress=False)
    finetune(_cfg(prior, tmp_path / "adv", command_bins=3, dataset=str(data), mix_ratio=0.5))
    from dmpc.robots.go2 import layout

    assert len(pools) == 1 and len(pools[0]) == 2
    again = ft.command_advantage(pools[0], layout(), 3)  # applying it again changes nothing: the cell means are 0
    for before, after in zip(pools[0], again, strict=True):
        torch.testing.assert_close(after.returns, before.returns, atol=1e-6, rtol=0)
    with pytest.raises(DmpcError, match="command_bins"):
        _cfg(prior, tmp_path / "bad", command_bins=-1)


def test_noisy_policy_adds_its_seeded_draws() -> None:
    from dmpc.apps.rollout import NoisyPolicy

    class Constant:
        def reset(self, states: np.ndarray, observations: list[Any], infos: list[dict[str, Any]]) -> None:
            self.was_reset = True

        def act(self, states: np.ndarray, observations: list[Any], infos: list[dict[str, Any]]) -> np.ndarray:
            return np.full((3, 2), 0.5)

    states = np.zeros((3, 4))
    plain = NoisyPolicy(Constant(), 0.0, seed=1)
    assert np.array_equal(plain.act(states, [None] * 3, [{}] * 3), np.full((3, 2), 0.5))
    noisy = NoisyPolicy(Constant(), 0.2, seed=7)
    noisy.reset(states, [None] * 3, [{}] * 3)
    assert noisy.policy.was_reset  # type: ignore[attr-defined]
    rng = np.random.default_rng(7)
    for _ in range(2):  # one (E, A) draw per tick, in order
        assert np.array_equal(noisy.act(states, [None] * 3, [{}] * 3), 0.5 + rng.normal(0.0, 0.2, (3, 2)))
    with pytest.raises(DmpcError, match="must be >= 0"):
        NoisyPolicy(Constant(), -0.1, seed=0)


def test_action_noise_reaches_the_envs_and_the_recorded_rows(prior: Path, tmp_path: Path) -> None:
    """With ``action_noise`` the first action the env applied is the planner's plus the run's seeded draw
    (same seeds: the same first state and plan), the rows record it, and the run repeats itself."""
    from dmpc.robots.go2 import layout

    A = layout().index("action")
    rows = {}
    for name, noise in (("clean", 0.0), ("noisy", 0.05), ("again", 0.05)):
        finetune(_cfg(prior, tmp_path / name, action_noise=noise))
        rows[name] = load_file(tmp_path / name / STATE_FILE)["buffer.rows"].double().numpy()
    draw = np.random.default_rng(ft._iteration_seed(0, 0, 3) % (2**31)).normal(0.0, 0.05, (1, len(A)))
    assert np.allclose(rows["noisy"][0, A] - rows["clean"][0, A], draw[0], atol=1e-6)  # float32 rows
    assert np.array_equal(rows["noisy"][0, :A[0]], rows["clean"][0, :A[0]])  # the same first state
    assert np.array_equal(rows["noisy"], rows["again"])
    assert not np.allclose(rows["noisy"][1:, A], rows["clean"][1:, A])
