"""Faults never abort control: a reward that goes NaN or raises fails that plan, the controller keeps
playing its buffer, the run completes and the summary counts the failures by kind and term; only a
run in which every plan failed ends with one line and exit code 2 (its results still written)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import run_cli

FLAKY = '''
import torch
from dmpc.layout import Trajectory
from dmpc.registry import register_reward

CALLS = {"n": 0}


@register_reward("flaky_l2")
def flaky_l2(traj: Trajectory, *, every: int = 3, how: str = "nan") -> torch.Tensor:
    """Rewards small positions, but fails on every ``every``-th call (NaN or an exception); returns (B,)."""
    CALLS["n"] += 1
    if CALLS["n"] % every == 0:
        if how == "raise":
            raise RuntimeError("flaky term broke")
        return torch.full((traj.batch,), float("nan"))
    return -traj.get("pos").pow(2).sum(-1).mean(-1)
'''


def _task(folder: Path, ckpt: Path, every: int, how: str) -> Path:
    plugin = ckpt.parent / "flaky.py"  # one file for the module: a term registers once per process
    plugin.write_text(FLAKY)
    task = folder / "flaky.yaml"
    task.write_text(f"""defaults: [base, _self_]
name: flaky
robot: point_mass
checkpoint: {ckpt}
plugins: [{plugin}]
planner: {{n_candidates: 4, guidance: false}}
rewards:
  pos: {{term: flaky_l2, params: {{every: {every}, how: {how}}}}}
env: {{goal: [0.5, 0.0], max_steps: 1000}}
run: {{episodes: 1, seconds: 3.0, live: false}}
""")
    return task


@pytest.mark.parametrize("how", ["nan", "raise"])
def test_a_failing_reward_fails_plans_not_the_run(point_mass_prior: Path, tmp_path: Path, how: str) -> None:
    out = tmp_path / "res"
    res = run_cli("run", str(_task(tmp_path, point_mass_prior, 3, how)), "--out", str(out), "--no-live")
    assert res.returncode == 0, res.stderr
    summary = json.loads((out / "summary.json").read_text())
    kind = "non_finite" if how == "nan" else "term_error"
    assert 0 < summary["nonfinite_plans"] < summary["plans"]
    assert summary["failures"][kind] >= 1 and summary["failures"][f"{kind}:rewards.pos"] >= 1
    assert "flaky" in summary["first_failure"] or "NaN" in summary["first_failure"]
    rows = (out / "steps.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + 30  # every tick of the 3 s episode was executed


def test_every_plan_failing_is_one_line_exit_2_with_the_results_kept(point_mass_prior: Path, tmp_path: Path) -> None:
    out = tmp_path / "res"
    res = run_cli("run", str(_task(tmp_path, point_mass_prior, 1, "raise")), "--out", str(out), "--no-live")
    assert res.returncode == 2
    assert len(res.stderr.strip().splitlines()) == 1 and "every plan failed" in res.stderr
    assert "flaky term broke" in res.stderr
    assert (out / "summary.json").is_file() and "every plan failed" in (out / "error.txt").read_text()
