"""Plugins: a .py file through a task's `plugins:` list, a package through its entry point."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from dmpc import registry
from dmpc.errors import DmpcError
from dmpc.task import load_task, resolve_layout

PLUGIN_SRC = '''
import torch
from dmpc import register_reward, Trajectory

CALLS = []

@register_reward("outside_reward_l2")
def outside_reward_l2(traj: Trajectory, *, scale: float = 1.0) -> torch.Tensor:
    """Rewards small joint positions; returns (B,)."""
    CALLS.append(1)
    return -scale * traj.get("q").square().sum(-1).mean(-1)
'''


def _task_with_plugins(tmp_path: Path, plugins: list[str]) -> Path:
    task = tmp_path / "task.yaml"
    lines = "\n".join(f"  - {p}" for p in plugins)
    task.write_text(
        "defaults:\n  - base\n  - _self_\n"
        f"plugins:\n{lines}\n"
        "rewards:\n  mine:\n    term: outside_reward_l2\n    weight: 2.0\n    params: {scale: 0.5}\n")
    return task


def test_file_plugin_outside_the_repo_registers_once(tmp_path: Path) -> None:
    plugin_dir = tmp_path / "elsewhere"
    plugin_dir.mkdir()
    (plugin_dir / "my_terms.py").write_text(PLUGIN_SRC)
    # the same file reached twice: by relative path and by absolute path
    task_file = _task_with_plugins(tmp_path, ["elsewhere/my_terms.py", str(plugin_dir / "my_terms.py")])
    task = load_task(task_file)
    info = registry.get("reward", "outside_reward_l2")
    assert info.params.model_fields["scale"].default == 1.0
    layout, dt = resolve_layout(task.spec)
    objective = task.build_objective(layout, 12, dt)
    import torch

    from dmpc.layout import Trajectory
    out = objective.reward(Trajectory(torch.ones(3, 12, layout.dim), layout, dt))
    assert out.total.shape == (3,)
    assert torch.allclose(out.total, torch.full((3,), 2.0 * -0.5 * 12))


def test_missing_plugin_file(tmp_path: Path) -> None:
    with pytest.raises(DmpcError, match="plugins: file not found: nope.py"):
        load_task(_task_with_plugins(tmp_path, ["nope.py"]))


def test_missing_plugin_module(tmp_path: Path) -> None:
    with pytest.raises(DmpcError, match="no module named 'not_a_module_xyz'"):
        load_task(_task_with_plugins(tmp_path, ["not_a_module_xyz"]))


def test_plugin_that_fails_to_import(tmp_path: Path) -> None:
    (tmp_path / "broken.py").write_text("raise RuntimeError('boom')\n")
    with pytest.raises(DmpcError, match="broken.py failed to import: RuntimeError: boom"):
        load_task(_task_with_plugins(tmp_path, ["broken.py"]))


def test_term_without_annotation_is_refused() -> None:
    with pytest.raises(TypeError, match="needs a type annotation"):
        @registry.register_reward("bad_term_no_annotation")
        def bad(traj, *, scale=1.0):  # type: ignore[no-untyped-def]
            return traj


def test_installed_package_registers_through_entry_point(tmp_path: Path, repo: Path) -> None:
    """pip-install the example plugin package into a folder, then list it with `dmpc plugins`.

    The package is copied first, so the build writes nothing into the checkout."""
    target = tmp_path / "site"
    source = tmp_path / "src"
    shutil.copytree(repo / "examples" / "dmpc-example-plugin", source,
                    ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__"))
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation", "--no-index",
         "--target", str(target), str(source)],
        check=True, capture_output=True, timeout=300)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (str(target), os.environ.get("PYTHONPATH")) if p)}
    out = subprocess.run([sys.executable, "-m", "dmpc", "plugins"], env=env, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "action_magnitude_l2" in out.stdout and "symmetric_box" in out.stdout
    # and a task can use them
    task = tmp_path / "t.yaml"
    task.write_text("defaults:\n  - base\n  - _self_\nrewards:\n  small:\n    term: action_magnitude_l2\n"
                    "constraints:\n  sym:\n    type: symmetric_box\n    params: {field: action, bound: 0.5}\n")
    out = subprocess.run([sys.executable, "-m", "dmpc", "validate", str(task)], env=env,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
