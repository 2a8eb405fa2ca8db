"""bench_table1 resumes an interrupted table from its folder, but never reuses a cell run with other
overrides or another resolved task."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import pytest
from conftest import load_benchmark


def test_a_cell_is_reused_only_with_the_same_overrides_and_task(tmp_path: Path,
                                                                monkeypatch: pytest.MonkeyPatch) -> None:
    bench = load_benchmark("bench_table1")
    runs: list[list[str]] = []
    task_file_weight = {"energy": 1.0}  # what the task file on disk says; edited below

    def fake_load_task(task_file: str, overrides: list[str]) -> SimpleNamespace:
        return SimpleNamespace(config={"rewards": {"energy": {"weight": task_file_weight["energy"]}},
                                       "overrides": list(overrides)})

    def fake_run_one(task: SimpleNamespace, out: Path, overrides: list[str]) -> None:
        runs.append(list(overrides))
        out.mkdir(parents=True, exist_ok=True)
        (out / "task.json").write_text(json.dumps(task.config))
        (out / "summary.json").write_text(json.dumps({"overrides": list(overrides), "run": len(runs)}))

    monkeypatch.setattr(bench, "run_one", fake_run_one)
    monkeypatch.setattr(bench, "load_task", fake_load_task)
    cell = tmp_path / "Energy" / "C1_Roff_Coff"
    small = ["run.num_envs=16", "seed=0"]
    assert bench.run_cell("tasks/energy.yaml", small, cell)["run"] == 1
    assert bench.run_cell("tasks/energy.yaml", small, cell)["run"] == 1  # resumed: not run again
    full = ["run.num_envs=64", "seed=0"]
    assert bench.run_cell("tasks/energy.yaml", full, cell) == {"overrides": full, "run": 2}  # another size: re-run
    task_file_weight["energy"] = 0.5  # the task file edited, the same overrides
    assert bench.run_cell("tasks/energy.yaml", full, cell)["run"] == 3
    assert bench.run_cell("tasks/energy.yaml", full, cell)["run"] == 3
    assert runs == [small, full, full]


def test_a_bad_override_is_one_line_and_exit_2(tmp_path: Path) -> None:
    import subprocess
    import sys

    repo = Path(__file__).resolve().parent.parent
    res = subprocess.run([sys.executable, str(repo / "benchmarks/bench_table1.py"), "--envs", "2", "--steps", "10",
                          "--only", "Energy", "--out", str(tmp_path / "t1"), "--override", "rewards.nope.weight=1"],
                         cwd=repo, capture_output=True, text=True, timeout=120)
    assert res.returncode == 2
    assert res.stderr.strip().splitlines() == ["bench_table1: error: energy.yaml: rewards.nope.term: Field required"]
    assert not (tmp_path / "t1").exists()
