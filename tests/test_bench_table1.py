"""bench_table1 resumes an interrupted table from its folder, but never reuses a cell run with other overrides."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import load_benchmark


def test_a_cell_is_reused_only_with_the_same_overrides(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    bench = load_benchmark("bench_table1")
    runs: list[list[str]] = []

    def fake_run_one(task: object, out: Path, overrides: list[str]) -> None:
        runs.append(list(overrides))
        out.mkdir(parents=True, exist_ok=True)
        (out / "summary.json").write_text(json.dumps({"overrides": list(overrides), "run": len(runs)}))

    monkeypatch.setattr(bench, "run_one", fake_run_one)
    monkeypatch.setattr(bench, "load_task", lambda task_file, overrides: object())
    cell = tmp_path / "Energy" / "C1_Roff_Coff"
    small = ["run.num_envs=16", "seed=0"]
    assert bench.run_cell("tasks/energy.yaml", small, cell)["run"] == 1
    assert bench.run_cell("tasks/energy.yaml", small, cell)["run"] == 1  # resumed: not run again
    full = ["run.num_envs=64", "seed=0"]
    assert bench.run_cell("tasks/energy.yaml", full, cell) == {"overrides": full, "run": 2}  # another size: re-run
    assert runs == [small, full]
