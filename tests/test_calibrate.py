"""dmpc calibrate on the point mass: the reference run, the sweep, the strongest value that keeps tracking."""

from __future__ import annotations

import json
from pathlib import Path

from conftest import run_cli


def _task(folder: Path, ckpt: Path) -> Path:
    task = folder / "goal.yaml"
    task.write_text(f"""defaults: [base, _self_]
name: goal
robot: point_mass
checkpoint: {ckpt}
planner: {{n_candidates: 4}}
rewards:
  home: {{term: field_target_l2, weight: 1.0, params: {{field: pos, target: [0.5, 0.0]}}}}
  still: {{term: field_target_l2, weight: 0.1, params: {{field: vel, target: 0.0}}}}
env: {{goal: [0.5, 0.0], max_steps: 1000}}
run: {{episodes: 1, seconds: 2.0, live: false}}
""")
    return task


def test_calibrate_picks_the_strongest_value_that_keeps_tracking(point_mass_prior: Path, tmp_path: Path) -> None:
    out = tmp_path / "cal"
    res = run_cli("calibrate", str(_task(tmp_path, point_mass_prior)), "--param", "rewards.still.weight",
                  "--range", "0,0.1,1,100", "--keep-tracking", "0.5", "--measures", "goal_tracking_exp",
                  "--out", str(out))
    doc = json.loads((out / "calibration.json").read_text())
    keeps = [r["value"] for r in doc["rows"] if r.get("keeps")]
    ref = doc["reference"]["goal_tracking_exp"]
    for r in doc["rows"]:  # the ratio and the verdict follow from the runs' own summaries
        assert abs(r["goal_tracking_exp_ratio"] - r["goal_tracking_exp"] / ref) < 1e-12
        assert r["keeps"] == (r["goal_tracking_exp_ratio"] >= 0.5)
    if keeps:
        assert res.returncode == 0, res.stderr
        assert doc["chosen"] == f"rewards.still.weight={max(keeps, key=abs)!r}"
        assert doc["chosen"] in (out / "calibrated.yaml").read_text()
    else:
        assert res.returncode == 2 and "no value of rewards.still.weight keeps" in res.stderr
    again = run_cli("calibrate", str(_task(tmp_path, point_mass_prior)), "--param", "rewards.still.weight",
                    "--range", "0,0.1,1,100", "--keep-tracking", "0.5", "--measures", "goal_tracking_exp",
                    "--out", str(out))
    assert again.returncode == res.returncode and "done before" in again.stdout  # resumable, like a sweep


def test_calibrate_bad_input(point_mass_prior: Path, tmp_path: Path) -> None:
    task = str(_task(tmp_path, point_mass_prior))
    bad = run_cli("calibrate", task, "--keep-tracking", "1.5", "--range", "1")
    assert bad.returncode == 2 and "--keep-tracking" in bad.stderr
    none = run_cli("calibrate", task, "--param", "rewards.still.weight", "--range", "1", "--keep-tracking", "0.5",
                   "--measures", "tracking_lin_exp", "--out", str(tmp_path / "x"))
    assert none.returncode == 2 and "--measures" in none.stderr and len(none.stderr.strip().splitlines()) == 1
