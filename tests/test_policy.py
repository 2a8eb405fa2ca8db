"""The Diffusion Policy baseline: trained on demonstrations, conditioned by inpainting, run in dmpc run."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from conftest import run_cli

from dmpc.apps.collect import collect
from dmpc.apps.policy import PolicySampler, obs_fields
from dmpc.io.checkpoint import load_checkpoint
from dmpc.robots.go2.constants import layout as go2_layout

TINY = {"channels": 8, "channel_mults": [1, 2], "groups": 4, "emb_dim": 8}


@pytest.fixture(scope="module")
def tiny_policy(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("policy")
    data = root / "go2.h5"
    collect(data, episodes=2, seconds=1.5, workers=1, seed=0, progress=False)
    res = run_cli("train-policy", "--dataset", str(data), "--out", str(root / "ckpt"), "--steps", "30",
                  "--batch-size", "32", "--warmup-steps", "2", "--model-kwargs", json.dumps(TINY), "--no-progress",
                  "--device", "cpu")
    assert res.returncode == 0, res.stderr
    assert f"checkpoint: {root / 'ckpt'} (30 steps, validation loss " in res.stdout
    return root / "ckpt"


def test_train_policy_refuses_an_existing_checkpoint(tiny_policy: Path) -> None:
    data = tiny_policy.parent / "go2.h5"
    res = run_cli("train-policy", "--dataset", str(data), "--out", str(tiny_policy), "--steps", "1")
    assert res.returncode == 2 and "already holds a checkpoint" in res.stderr and len(res.stderr.splitlines()) == 1


def test_the_go2_policy_observes_its_45_proprioceptive_columns() -> None:
    fields = obs_fields("go2", go2_layout())
    assert "base_lin_vel" not in fields and sum(go2_layout().field(f).width for f in fields) == 45


def test_the_observation_is_imposed_at_every_step_and_row(tiny_policy: Path) -> None:
    loaded = load_checkpoint(tiny_policy, "cpu")
    sampler = PolicySampler(loaded, go2_layout())
    seen: list[torch.Tensor] = []
    model = loaded.wrapper.model
    real = model.forward

    def spy(x: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        seen.append(x[:, :, :sampler.n_obs].clone())
        return real(x, k)

    model.forward = spy  # type: ignore[method-assign]
    s0 = torch.randn(3, go2_layout().state_dim)
    plan = sampler.plan(s0, generator=torch.Generator().manual_seed(0))
    assert plan.trajectory.shape == (3, 12, go2_layout().dim) and len(seen) == 10
    w = loaded.wrapper
    obs = torch.cat([s0[:, sampler.obs_cols], torch.zeros(3, 12)], -1)
    expected = w.normalize(obs[:, None].expand(-1, 12, -1))[:, :, :sampler.n_obs]
    for x in seen:
        torch.testing.assert_close(x, expected)
    torch.testing.assert_close(plan.trajectory[:, :, go2_layout().indices("state")], s0[:, None].expand(-1, 12, -1))


def test_dmpc_run_with_planner_diffusion_policy_scores_what_it_executed(tiny_policy: Path, repo: Path,
                                                                         tmp_path: Path) -> None:
    out = tmp_path / "dp"
    res = run_cli("run", str(repo / "tasks/walk.yaml"), "planner=diffusion_policy",
                  f"planner.policy_checkpoint={tiny_policy}", "run.seconds=0.5", "--out", str(out), "--no-live")
    assert res.returncode == 0, res.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["reward_terms_planned"] == {} and set(summary["reward_terms_executed"]) == {"tracking"}
    assert summary["violation_planned_max"] == 0.0  # nothing planned to check: the policy plans no states
    assert "violation_executed_max" in summary and summary["consistency_rms"] == {}


def test_a_prior_is_not_a_policy(repo: Path) -> None:
    res = run_cli("validate", str(repo / "tasks/walk.yaml"), "planner=diffusion_policy",
                  "planner.policy_checkpoint=go2_walk_small")
    assert res.returncode == 2 and "is not a diffusion policy" in res.stderr


def test_the_shipped_policy_is_small_loads_by_name_and_walks(tmp_path: Path, repo: Path) -> None:
    """dmpc/assets/go2_walk_policy (scripts/reproduce_checkpoint.sh policy): < 5 MB, a policy, walks 2 s."""
    folder = repo / "dmpc" / "assets" / "go2_walk_policy"
    assert sum(f.stat().st_size for f in folder.iterdir()) < 5_000_000
    assert json.loads((folder / "checkpoint.json").read_text())["extra"]["kind"] == "diffusion_policy"
    out = tmp_path / "dp"
    res = run_cli("run", "walk", "planner=diffusion_policy", "planner.policy_checkpoint=go2_walk_policy",
                  "run.seconds=2", "--out", str(out), "--no-live")
    assert res.returncode == 0, res.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["falls"] == 0 and summary["distance"] > 0.3  # it walked forward at the 0.5 m/s command
