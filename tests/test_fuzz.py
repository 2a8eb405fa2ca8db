"""500 random tasks and override lists through the validate path: each succeeds or is one DmpcError line."""

from __future__ import annotations

from pathlib import Path

from fuzz_validate import check_one, run


def test_500_random_tasks_and_overrides_never_raise_anything_but_a_one_line_error(tmp_path: Path) -> None:
    counts = run(500, tmp_path)
    assert sum(counts.values()) == 500
    assert counts["error"] > 0 and counts["ok"] > 0  # both outcomes are exercised, not one by construction


def test_the_fuzz_check_passes_a_good_task_and_catches_a_bad_one(repo: Path) -> None:
    assert check_one(repo / "tasks" / "walk.yaml", []) == "ok"
    assert check_one(repo / "tasks" / "walk.yaml", ["planner.n_candidates=abc"]) == "error"
