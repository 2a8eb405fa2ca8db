"""`dmpc run` end to end on a tiny Go2 prior trained here: one run, a two-point sweep, bad inputs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from conftest import CliResult, run_cli

from dmpc.apps.collect import collect
from dmpc.apps.train import parse_train_config, train, train_on_windows
from dmpc.layout import Field, Layout

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def tiny_go2_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Collect 2 demonstrator episodes of 2 s and train a tiny transformer prior for 30 steps."""
    root = tmp_path_factory.mktemp("tiny")
    data = root / "go2.h5"
    collect(data, episodes=2, seconds=2.0, workers=1, seed=0, progress=False)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        cfg = parse_train_config({"dataset": str(data), "out": str(root / "ckpt"), "steps": 30, "batch_size": 32,
                                  "model": "transformer", "model_kwargs": {"width": 32, "depth": 1, "heads": 2},
                                  "warmup_steps": 5, "save_every": 30, "val_every": 30, "log_every": 10})
        path = train(cfg, progress=False)
    finally:
        torch.set_num_threads(threads)
    return path


def dmpc(*args: str, cwd: Path) -> CliResult:
    return run_cli(*args, cwd=cwd)


def test_run_writes_summary_and_steps(tiny_go2_checkpoint: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    res = dmpc("run", str(REPO / "tasks/joint_position_neg.yaml"), f"checkpoint={tiny_go2_checkpoint}",
               "run.seconds=0.6", "run.episodes=2", "run.num_envs=2", "--out", str(out), "--no-live", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["episodes"] == 2 and 0.0 <= summary["stability"] <= 1.0
    assert summary["plans"] >= 2 and summary["plan_latency_ms_p50"] > 0
    assert summary["cold_plans"] < summary["plans"] and summary["plan_latency_warm_ms_p50"] > 0  # m=7 warm starts
    # the rear-calf box is projected exactly on every planned trajectory
    assert summary["violation_planned_max"] <= 1e-4
    assert set(summary["reward_terms_planned"]) == {"tracking", "rear_calf"}
    lines = (out / "steps.csv").read_text().strip().splitlines()
    # one row per env step: 30 per episode, fewer for an episode that ended in a fall
    assert lines[0].startswith("episode,step,time")
    assert 1 + 2 * 30 - 30 * summary["falls"] <= len(lines) <= 1 + 2 * 30
    assert "stability" in res.stdout and "plan latency" in res.stdout


def test_two_point_sweep_compares_and_resumes(tiny_go2_checkpoint: Path, tmp_path: Path) -> None:
    sweep = tmp_path / "sweep"
    args = ["run", str(REPO / "tasks/walk.yaml"), f"checkpoint={tiny_go2_checkpoint}", "run.seconds=0.3", "-m",
            "planner.n_candidates=1,4", "--out", str(sweep)]
    res = dmpc(*args, cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    for job in ("0", "1"):
        assert (sweep / job / "summary.json").is_file()
    rows = (sweep / "comparison.csv").read_text().strip().splitlines()
    assert len(rows) == 3 and "planner.n_candidates=1" in rows[1] and "planner.n_candidates=4" in rows[2]
    assert (sweep / "comparison.png").stat().st_size > 0
    before = (sweep / "0" / "summary.json").stat().st_mtime_ns
    again = dmpc(*args, cwd=tmp_path)  # an interrupted (here: finished) sweep resumes: done jobs are kept
    assert again.returncode == 0, again.stderr
    assert "2 of 2 runs already done" in again.stdout
    assert (sweep / "0" / "summary.json").stat().st_mtime_ns == before


@pytest.mark.parametrize(("overrides", "needle"), [
    (["checkpoint=/nowhere/ckpt"], "checkpoint: file not found: /nowhere/ckpt"),
    (["planner.horizon=7"], "planner.horizon"),
    (["-m", "planner.n_candidates=2,many"], "planner.n_candidates"),
    (["+env.bogus=1"], "env: bogus"),
])
def test_bad_input_is_one_line_exit_2(tiny_go2_checkpoint: Path, tmp_path: Path, overrides: list[str],
                                      needle: str) -> None:
    args = [f"checkpoint={tiny_go2_checkpoint}", *overrides] if "checkpoint=" not in overrides[0] else overrides
    res = dmpc("run", str(REPO / "tasks/walk.yaml"), "run.seconds=0.2", *args, "--out", str(tmp_path / "o"),
               cwd=tmp_path)
    assert res.returncode == 2, (res.stdout, res.stderr)
    assert "Traceback" not in res.stderr and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert needle in res.stderr
    assert not (tmp_path / "o" / "0").exists()  # a bad sweep value starts no job


def test_checkpoint_with_another_layout_is_refused(tmp_path: Path) -> None:
    layout = Layout((Field("pos", 2, "state"), Field("force", 2, "action")))
    windows = torch.randn(64, 12, layout.dim)
    cfg = parse_train_config({"out": str(tmp_path / "other"), "steps": 2, "batch_size": 8, "model": "mlp",
                              "warmup_steps": 0, "save_every": 2, "val_every": 2})
    train_on_windows(windows, layout, cfg)
    res = dmpc("run", str(REPO / "tasks/walk.yaml"), f"checkpoint={tmp_path / 'other'}", "run.seconds=0.2",
               cwd=tmp_path)
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert "layout" in res.stderr and len(res.stderr.strip().splitlines()) == 1, res.stderr


def test_shipped_checkpoint_runs_the_walk_task(tmp_path: Path) -> None:
    """The README's main command, shortened: `dmpc run tasks/walk.yaml` with the packaged checkpoint."""
    out = tmp_path / "walk"
    res = dmpc("run", str(REPO / "tasks/walk.yaml"), "run.seconds=0.5", "--out", str(out), cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["episodes"] == 1 and summary["falls"] == 0


@pytest.mark.parametrize(("name", "max_params"), [("go2_walk_small", 200_000), ("go2_walk_finetuned", 500_000),
                                                 ("go2_walk_dr", 500_000), ("go2_walk_dr_obs", 500_000),
                                                 ("go2_walk_2880", 500_000)])
def test_a_shipped_checkpoint_is_found_by_name(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, name: str,
                                               max_params: int) -> None:
    """A shipped prior's name (go2_walk_small, go2_walk_finetuned, go2_walk_dr, go2_walk_dr_obs, go2_walk_2880)
    resolves to dmpc/assets/."""
    from dmpc.apps.planner import ASSETS, checkpoint_path, load_task_checkpoint
    from dmpc.task import load_task

    monkeypatch.chdir(tmp_path)
    task = load_task(REPO / "tasks/walk.yaml", [f"checkpoint={name}"])
    assert checkpoint_path(task) == ASSETS / name
    loaded = load_task_checkpoint(task, "cpu")
    assert loaded.horizon == 11 and sum(p.numel() for p in loaded.wrapper.model.parameters()) < max_params
