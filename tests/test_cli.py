"""The command line: `dmpc plugins`, `dmpc validate`, and one-line errors with exit code 2."""

from __future__ import annotations

from pathlib import Path

from conftest import CliResult, run_cli


def run(*args: str, cwd: Path | None = None) -> CliResult:
    return run_cli(*args, cwd=cwd)


def test_plugins_lists_builtins_with_params() -> None:
    out = run("plugins")
    assert out.returncode == 0, out.stderr
    for name in ("joint_posture_l2", "mech_power_l1", "velocity_tracking_exp", "box", "polytope", "rate_limit"):
        assert name in out.stdout


def test_validate_prints_resolved_task(repo: Path) -> None:
    out = run("validate", str(repo / "tasks/composite.yaml"), "rewards.energy.weight=0.25")
    assert out.returncode == 0, out.stderr
    assert "weight: 0.25" in out.stdout and "ok" in out.stdout


def test_validate_bad_input_is_one_line_exit_2(repo: Path) -> None:
    cases = [
        ("tasks/walk.yaml", "rewards.tracking.term=nope"),
        ("tasks/walk.yaml", "+rewards.tracking.params.bogus=1"),
        ("tasks/missing.yaml", None),
        ("tasks/walk.yaml", "planner.steps=abc"),
    ]
    for task, override in cases:
        args = [str(repo / task)] + ([override] if override else [])
        out = run("validate", *args)
        assert out.returncode == 2, (task, override, out.stderr)
        assert "Traceback" not in out.stderr
        assert len(out.stderr.strip().splitlines()) == 1, out.stderr
        assert out.stderr.startswith("dmpc validate: error: ")
