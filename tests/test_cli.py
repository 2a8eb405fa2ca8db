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


def test_validate_imports_no_physics_solver_or_compiler(repo: Path) -> None:
    """`dmpc validate` plans once (torch) but needs no MuJoCo, cvxpy, scipy or torch._dynamo: each of
    them cost 0.5-2.4 s of its start (python -X importtime), so they are imported where they are used."""
    import os
    import subprocess
    import sys

    heavy = ("mujoco", "cvxpy", "scipy", "torch._dynamo")
    code = ("import contextlib, io, sys\nfrom dmpc.cli import main\n"
            "with contextlib.redirect_stdout(io.StringIO()):\n"
            f"    rc = main(['validate', {str(repo / 'tasks/walk.yaml')!r}])\n"
            f"print(rc, sorted(m for m in {heavy!r} if m in sys.modules))\n")
    env = {**os.environ, "PYTHONPATH": str(repo), "PYTHONDONTWRITEBYTECODE": "1"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split("\n")[-2] == "0 []", out.stdout
