"""bench_table1 resumes an interrupted table from its folder, but never reuses a cell run with other overrides."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path
from typing import Any

import pytest


def load_bench(repo: object) -> Any:
    path = Path(str(repo)) / "benchmarks" / "bench_table1.py"
    spec = importlib.util.spec_from_file_location("bench_table1", path)
    assert spec is not None and spec.loader is not None
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    return bench


def test_a_cell_is_reused_only_with_the_same_overrides(repo: object, tmp_path: Path,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    bench = load_bench(repo)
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
