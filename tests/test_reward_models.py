"""Neural reward models: a fit that learns a known label, labels from a dataset, save/load, the
`neural_reward` term (differentiable, guided through the sampler) and its refusals."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from dmpc import registry
from dmpc.apps.train_reward import RewardModelConfig, fit_reward_model, train_reward_model
from dmpc.diffusion.denoiser import DenoiserWrapper, MLPDenoiser
from dmpc.diffusion.normalizer import Normalizer
from dmpc.diffusion.schedulers import DDPMScheduler
from dmpc.errors import DmpcError
from dmpc.io.dataset import DatasetWriter, Episode
from dmpc.io.reward_model import load_reward_model, save_reward_model
from dmpc.layout import Field, Layout, Trajectory
from dmpc.registry import BuildContext
from dmpc.rewards.composite import CompositeReward
from dmpc.robots.go2.labels import swing_clearance as foot_clearance
from dmpc.sampler import DiffusionSampler

LAYOUT = Layout((Field("pos", 2, "state", ("x", "y")), Field("vel", 2, "state", ("x", "y")),
                 Field("act", 1, "action")))
H = 5
L = H + 1
DT = 0.1
K = 5
TINY = {"channels": 16, "depth": 1, "kernel_size": 3, "emb_dim": 8}



def synthetic(n_episodes: int = 40, length: int = 30, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor,
                                                                           torch.Tensor]:
    """Windows of random smooth episodes and their label: mean over the window of pos_x + 0.5 vel_y."""
    g = torch.Generator().manual_seed(seed)
    t = torch.arange(length, dtype=torch.float32)[None, :, None] * 0.2
    amp = torch.rand(n_episodes, 1, 5, generator=g) + 0.2
    freq = torch.rand(n_episodes, 1, 5, generator=g) + 0.5
    phase = torch.rand(n_episodes, 1, 5, generator=g) * 6.28
    offset = torch.randn(n_episodes, 1, 5, generator=g)
    episodes = offset + amp * torch.sin(freq * t + phase)  # (E, T, 5)
    windows = episodes.unfold(1, L, 1).permute(0, 1, 3, 2).reshape(-1, L, 5).contiguous()
    ids = torch.arange(n_episodes)[:, None].expand(-1, length - L + 1).reshape(-1)
    label = windows[..., 0].mean(1) + 0.5 * windows[..., 3].mean(1)
    return windows, label, ids


@pytest.fixture(scope="module")
def fitted(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    torch.set_num_threads(1)
    windows, label, ids = synthetic()
    sched = DDPMScheduler(K)
    result = fit_reward_model(windows, label, LAYOUT, sched, episode_ids=ids, steps=400, batch_size=64, lr=3e-3,
                              val_fraction=0.2, seed=0, net_kwargs=TINY)
    out = tmp_path_factory.mktemp("rm")
    save_reward_model(out, result.model, LAYOUT, sched, horizon=H, dt=DT, label="base_height",
                      metrics=result.metrics)
    return out, result.metrics


def test_fit_learns_a_known_label_held_out(fitted: tuple[Path, dict]) -> None:
    _, metrics = fitted
    assert metrics["split"] == "held-out episodes" and metrics["n_val"] > 0
    clean = metrics["clean"]
    # a model that learnt nothing (the train mean) has R^2 ~ 0 and MAE ~ 0.8 label std
    assert clean["r2"] > 0.95, clean
    assert clean["mae"] < 0.2 * metrics["label_std"], clean
    assert math.isclose(clean["rmse"] ** 2, metrics["per_k"][0]["rmse"] ** 2)
    # noisier inputs can only be worse on average than clean ones (the first state stays clean)
    assert metrics["per_k"][-1]["mae"] >= clean["mae"]


def test_save_load_round_trip_same_predictions(fitted: tuple[Path, dict]) -> None:
    out, metrics = fitted
    rm = load_reward_model(out)
    assert rm.layout == LAYOUT and rm.horizon == H and rm.dt == DT and rm.label == "base_height"
    assert rm.metrics["clean"]["mae"] == pytest.approx(metrics["clean"]["mae"])
    windows, label, _ = synthetic(n_episodes=3, seed=5)
    pred = rm.model(windows)  # k defaults to 0: clean
    assert pred.shape == (windows.shape[0],)
    assert float((pred - label).abs().mean()) < 0.3
    k = torch.full((windows.shape[0],), 2)
    assert not torch.allclose(rm.model(windows, k), pred)  # the step is an input
    assert not any(p.requires_grad for p in rm.model.parameters())


def test_version_1_reward_models_load_with_the_same_predictions(fitted: tuple[Path, dict],
                                                                 tmp_path: Path) -> None:
    """A reward model whose net spec names L ``horizon`` (format version 1, the shipped ones) still loads."""
    out, _ = fitted
    doc = json.loads((out / "reward_model.json").read_text())
    assert doc["format_version"] == 2 and doc["model"]["length"] == L and "horizon" not in doc["model"]
    old = tmp_path / "old"
    shutil.copytree(out, old)
    spec = doc["model"]
    doc["model"] = {"name": spec["name"], "horizon": spec["length"], "dim": spec["dim"], "kwargs": spec["kwargs"]}
    doc["format_version"] = 1
    (old / "reward_model.json").write_text(json.dumps(doc))
    a, b = load_reward_model(out), load_reward_model(old)
    assert a.model.length == b.model.length == L and a.horizon == b.horizon == H
    windows, _, _ = synthetic(n_episodes=2, seed=6)
    k = torch.full((windows.shape[0],), 3)
    assert torch.equal(a.model(windows, k), b.model(windows, k))
    shipped = load_reward_model("base_height")  # written before the rename
    assert shipped.model.length == shipped.meta["trajectory_length"] == shipped.horizon + 1


def _term(path: Path, layout: Layout = LAYOUT, length: int = L, dt: float = DT, **params: object):  # noqa: ANN202
    registry.load_builtins()
    info = registry.get("reward", "neural_reward")
    return info.bind(BuildContext(layout=layout, length=length, dt=dt), {"checkpoint": str(path), **params},
                     where="rewards.nr.params")


def test_neural_term_is_differentiable_and_uses_k(fitted: tuple[Path, dict]) -> None:
    out, _ = fitted
    term = _term(out)
    target_term = _term(out, target=0.5, scale=2.0)
    windows, _, _ = synthetic(n_episodes=2, seed=3)
    tau = windows[:8].clone().requires_grad_(True)
    r = term(Trajectory(tau, LAYOUT, DT))
    assert r.shape == (8,)
    (grad,) = torch.autograd.grad(r.sum(), tau)
    assert torch.isfinite(grad).all() and grad.abs().sum() > 0
    # the label grows with pos_x and vel_y: so does the learnt reward, on average over the window
    assert float(grad[..., 0].sum()) > 0 and float(grad[..., 3].sum()) > 0
    f = term(Trajectory(tau, LAYOUT, DT)).detach()
    assert torch.allclose(target_term(Trajectory(tau, LAYOUT, DT)).detach(), -2.0 * (f - 0.5) ** 2, atol=1e-6)
    zeros = torch.zeros(8, dtype=torch.long)
    assert torch.allclose(term(Trajectory(tau, LAYOUT, DT, zeros)), r)  # k None means 0
    assert not torch.allclose(term(Trajectory(tau, LAYOUT, DT, zeros + 4)), r)


def test_guidance_follows_the_neural_reward(fitted: tuple[Path, dict]) -> None:
    out, _ = fitted
    reward = CompositeReward([("nr", 1.0, _term(out))])
    model = MLPDenoiser(L, LAYOUT.dim, hidden=16, depth=1, emb_dim=8)
    wrapper = DenoiserWrapper(model, Normalizer(torch.zeros(5), torch.ones(5))).eval()
    sampler = DiffusionSampler(wrapper, DDPMScheduler(K), reward, None, LAYOUT, DT, n_candidates=4,
                               guidance_scale=1.0)
    windows, _, _ = synthetic(n_episodes=1, seed=4)
    tau = windows[:4].clone()
    guided, finite = sampler.apply_guidance(tau, K)
    assert bool(finite)
    before = reward(Trajectory(tau, LAYOUT, DT)).total
    after = reward(Trajectory(guided, LAYOUT, DT)).total
    assert not torch.equal(guided, tau) and bool((after > before).all())
    plan = sampler.plan(torch.zeros(2, 4), generator=torch.Generator().manual_seed(0))  # end to end
    assert plan.trajectory.shape == (2, L, 5) and "nr" in plan.reward_terms


def test_layout_horizon_and_dt_mismatch_refused(fitted: tuple[Path, dict]) -> None:
    out, _ = fitted
    other = Layout((Field("pos", 2, "state", ("x", "y")), Field("speed", 2, "state", ("x", "y")),
                    Field("act", 1, "action")))
    with pytest.raises(DmpcError) as info:
        _term(out, layout=other)
    msg = str(info.value)
    assert "\n" not in msg and "rewards.nr.params" in msg and "layout" in msg
    assert "'vel' only in the reward model" in msg and "'speed' only in the task" in msg
    with pytest.raises(DmpcError, match="windows of 6 steps"):
        _term(out, length=9)
    with pytest.raises(DmpcError, match="dt"):
        _term(out, dt=0.02)
    with pytest.raises(DmpcError, match="reward model not found: nowhere"):
        _term(Path("nowhere"))


def test_unknown_label_refused() -> None:
    """The label is the dataset robot's (here the default, the Go2), checked before the dataset is read."""
    with pytest.raises(DmpcError) as info:
        train_reward_model(RewardModelConfig(dataset="x.h5", label="height"))
    msg = str(info.value)
    assert "label" in msg and "'height'" in msg and "base_height, foot_clearance, mech_energy" in msg
    with pytest.raises(DmpcError, match="btach_size: unknown key"):
        RewardModelConfig(dataset="x.h5", btach_size=3)


def go2_like_dataset(path: Path, with_feet: bool = True) -> None:
    """Two short episodes in LAYOUT with base_height and mech_power labels (and feet when asked)."""
    with DatasetWriter(path, LAYOUT, {"control_dt": DT}) as w:
        for e in range(3):
            t = 12
            rng = np.random.default_rng(e)
            state = rng.normal(size=(t + 1, 4))
            action = rng.normal(size=(t, 1))
            labels = {"base_height": 0.2 + 0.01 * np.arange(t + 1) + 0.05 * e, "mech_power": np.arange(t + 1.0)}
            if with_feet:
                labels["foot_pos"] = rng.uniform(0, 0.1, size=(t + 1, 4, 3))
                labels["foot_contact"] = rng.random((t + 1, 4)) > 0.5
            w.add_episode(Episode(observations=state, actions=action, rewards=np.zeros(t),
                                  terminations=np.zeros(t, bool), truncations=np.zeros(t, bool), state=state,
                                  action=action, labels=labels))


def test_labels_from_a_dataset_and_missing_label(tmp_path: Path) -> None:
    from dmpc.apps.train_reward import robot_labels, window_labels
    from dmpc.io.dataset import Dataset

    go2_like_dataset(tmp_path / "d.h5")
    ds = Dataset(tmp_path / "d.h5")
    bh = window_labels(ds, robot_labels("go2"), "base_height", L, DT)
    # window starting at step s of episode e: mean of 0.2 + 0.01 (s .. s+5) + 0.05 e
    assert bh[0] == pytest.approx(0.2 + 0.01 * 2.5) and bh[7] == pytest.approx(0.2 + 0.01 * 2.5 + 0.05)
    en = window_labels(ds, robot_labels("go2"), "mech_energy", L, DT)
    # minus sum of mech_power at time points s+1 .. s+6 (the power the window's actions produce) times dt
    assert en[0] == pytest.approx(-(1 + 2 + 3 + 4 + 5 + 6) * DT) and en[1] == pytest.approx(-(2 + 7) * 3 * DT)
    go2_like_dataset(tmp_path / "nofeet.h5", with_feet=False)
    cfg = RewardModelConfig(dataset=str(tmp_path / "nofeet.h5"), out=str(tmp_path / "o"), label="foot_clearance",
                            horizon=H, steps=2, progress=False)
    with pytest.raises(DmpcError) as info:
        train_reward_model(cfg)
    msg = str(info.value)
    assert "foot_clearance" in msg and "foot_pos" in msg and "valid labels for this dataset: base_height, mech_energy" \
        in msg


def test_train_reward_model_end_to_end(tmp_path: Path) -> None:
    go2_like_dataset(tmp_path / "d.h5")
    cfg = RewardModelConfig(dataset=str(tmp_path / "d.h5"), out=str(tmp_path / "rm"), label="mech_energy",
                            horizon=H, diffusion_steps=K, steps=20, batch_size=16, val_fraction=0.34,
                            progress=False, **TINY)
    path = train_reward_model(cfg)
    rm = load_reward_model(path)
    assert rm.label == "mech_energy" and rm.scheduler().num_train_steps == K
    assert rm.meta["label"]["higher_is_better"] and rm.meta["label"]["units"] == "J"
    assert rm.metrics["n_val"] > 0 and set(rm.metrics["clean"]) >= {"mae", "rmse", "r2"}
    assert rm.meta["training"]["dataset"]["sha256"]
    with pytest.raises(DmpcError, match="already holds a reward model"):
        train_reward_model(cfg)


def test_foot_clearance_hand_computed() -> None:
    # one window of 2 time points, 4 feet; t0: feet 0,1 in contact at z 0.02, 0.04 -> reference 0.03;
    # feet 2, 3 swing at 0.08 and 0.01 -> clearances 0.05 and 0 (clipped). t1: no contact -> reference =
    # lowest foot 0.02; all 4 swing: 0.0, 0.02, 0.04, 0.06.
    z = np.array([[[0.02, 0.04, 0.08, 0.01], [0.02, 0.04, 0.06, 0.08]]])
    contact = np.array([[[True, True, False, False], [False, False, False, False]]])
    expected = (0.05 + 0.0 + 0.0 + 0.02 + 0.04 + 0.06) / 6
    assert foot_clearance(z, contact)[0] == pytest.approx(expected)
    assert foot_clearance(z, np.ones_like(contact))[0] == 0.0  # no swing step


def test_a_diffusion_checkpoint_is_not_a_reward_model(tmp_path: Path) -> None:
    from dmpc.io.reward_model import read_reward_metadata

    (tmp_path / "checkpoint.json").write_text('{"format": "dmpc-checkpoint", "format_version": 1}')
    (tmp_path / "checkpoint.safetensors").write_bytes(b"")
    with pytest.raises(DmpcError, match="not a dmpc reward model.*diffusion checkpoint"):
        read_reward_metadata(tmp_path)
