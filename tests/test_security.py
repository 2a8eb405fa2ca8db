"""A task file configures dmpc, never Hydra, and reads nothing of the machine: one test per vector.

Each hostile task tries to make a file appear (``PWNED``) through Hydra's machinery; it must be
refused with one line and exit code 2 by every command, and the file must not appear.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from dmpc.cli import main
from dmpc.config import compose_task
from dmpc.errors import DmpcError


@pytest.fixture()
def tasks(repo: Path, tmp_path: Path) -> Path:
    """A copy of the shipped tasks/rewards/constraints folders, where hostile tasks are written."""
    for folder in ("tasks", "rewards", "constraints"):
        shutil.copytree(repo / folder, tmp_path / folder)
    return tmp_path / "tasks"


def _write(folder: Path, name: str, text: str) -> Path:
    path = folder / name
    path.write_text(text)
    return path


def _hostile(folder: Path, body: str) -> tuple[Path, Path]:
    pwned = folder.parent / "PWNED"
    text = "defaults:\n  - walk\n  - _self_\nname: hostile\n" + body.replace("PWNED_PATH", str(pwned))
    return _write(folder, "hostile.yaml", text), pwned


HYDRA_VECTORS = {
    "callbacks": "hydra:\n  callbacks:\n    x:\n      _target_: builtins.open\n      file: PWNED_PATH\n      mode: w\n",
    "launcher_target": "hydra:\n  launcher:\n    _target_: builtins.open\n    file: PWNED_PATH\n",
    "sweeper_target": "hydra:\n  sweeper:\n    _target_: builtins.open\n    file: PWNED_PATH\n",
    "logging_factory": ("hydra:\n  job_logging:\n    version: 1\n    handlers:\n      h:\n"
                        "        (): builtins.open\n        file: PWNED_PATH\n"),
    "env_set": "hydra:\n  job:\n    env_set:\n      LD_PRELOAD: PWNED_PATH\n",
}


@pytest.mark.parametrize("vector", sorted(HYDRA_VECTORS))
def test_a_hydra_block_in_a_task_is_refused(tasks: Path, vector: str) -> None:
    path, pwned = _hostile(tasks, HYDRA_VECTORS[vector])
    with pytest.raises(DmpcError, match="a task may not configure Hydra"):
        compose_task(path)
    assert not pwned.exists()


def test_a_hydra_block_in_a_global_snippet_is_refused(tasks: Path) -> None:
    pwned = tasks.parent / "PWNED"
    _write(tasks.parent / "rewards", "sneaky.yaml",
           f"# @package _global_\nhydra:\n  callbacks:\n    x:\n      _target_: builtins.open\n"
           f"      file: {pwned}\n      mode: w\n")
    path = _write(tasks, "hostile.yaml", "defaults:\n  - walk\n  - /rewards: sneaky\n  - _self_\nname: h\n")
    with pytest.raises(DmpcError, match="hydra.callbacks"):
        compose_task(path)


def test_an_override_of_hydra_in_the_defaults_list_is_refused(tasks: Path) -> None:
    path = _write(tasks, "hostile.yaml",
                  "defaults:\n  - walk\n  - override hydra/launcher: joblib\n  - _self_\nname: h\n")
    with pytest.raises(DmpcError, match="hydra.launcher"):
        compose_task(path)


@pytest.mark.parametrize("override", ["hydra.callbacks.x._target_=builtins.open", "+hydra.callbacks.x.file=/tmp/x",
                                      "hydra.launcher._target_=builtins.open", "hydra.job.env_set.X=1",
                                      "~hydra.launcher"])
def test_hydra_overrides_other_than_the_launcher_are_refused(repo: Path, override: str) -> None:
    with pytest.raises(DmpcError, match="only hydra/launcher=NAME"):
        compose_task(repo / "tasks/walk.yaml", [override])


def test_the_launcher_may_be_chosen_on_the_command_line(repo: Path) -> None:
    data = compose_task(repo / "tasks/walk.yaml", ["hydra/launcher=joblib", "hydra.launcher.n_jobs=2"])
    assert data["name"] == "walk" and "hydra" not in data


@pytest.mark.parametrize("value", ["${oc.env:HOME}", "${oc.env:PATH,x}", "pre-${now:%Y}", "${hydra:runtime.cwd}",
                                   "${oc.env:${oc.select:name}}"])
def test_resolvers_that_read_the_machine_are_refused(tasks: Path, value: str) -> None:
    path = _write(tasks, "leak.yaml", f"defaults:\n  - walk\n  - _self_\nname: leak\ndescription: '{value}'\n")
    with pytest.raises(DmpcError, match="description: resolver '.*' is not allowed"):
        compose_task(path)


def test_allow_env_lets_a_task_read_the_environment(tasks: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("DMPC_TEST_VALUE", "seen")
    path = _write(tasks, "env.yaml", "defaults:\n  - walk\n  - _self_\ndescription: ${oc.env:DMPC_TEST_VALUE}\n")
    assert compose_task(path, allow_env=True)["description"] == "seen"


def test_plain_interpolation_and_select_still_work(tasks: Path) -> None:
    path = _write(tasks, "interp.yaml",
                  "defaults:\n  - walk\n  - _self_\nname: ${oc.select:missing_key,interp}\ndescription: ${name}\n")
    data = compose_task(path)
    assert data["name"] == "interp" and data["description"] == "interp"


def test_a_yaml_python_tag_is_refused(tasks: Path) -> None:
    pwned = tasks.parent / "PWNED"
    path = _write(tasks, "tag.yaml", f"defaults:\n  - walk\n  - _self_\nname: !!python/object/apply:os.system "
                                     f"['touch {pwned}']\n")
    with pytest.raises(DmpcError):
        compose_task(path)
    assert not pwned.exists()


@pytest.mark.parametrize("command", [["validate"], ["run", "--no-live"], ["run", "--no-live", "-m"], ["plugins"]])
def test_every_command_refuses_a_hydra_block(tasks: Path, command: list[str],
                                             capsys: pytest.CaptureFixture[str]) -> None:
    path, pwned = _hostile(tasks, HYDRA_VECTORS["callbacks"])
    argv = [*command, "--task", str(path)] if command == ["plugins"] else [*command, str(path)]
    if "-m" in command:
        argv += ["rewards.tracking.weight=1,2", "--out", str(tasks.parent / "sweep")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "a task may not configure Hydra" in err
    assert not pwned.exists()
    assert not (tasks.parent / "sweep").exists()


def test_a_sweep_never_hands_the_task_file_to_hydra(tasks: Path) -> None:
    """Defence in depth: even a hostile task that got past the up-front check (here: written into
    sweep.json directly) never reaches Hydra's loader; the job composes it through load_task, which
    refuses it into error.txt, and the callback never runs."""
    import json

    from dmpc.apps.sweep import launch as _launch_hydra

    path, pwned = _hostile(tasks, HYDRA_VECTORS["callbacks"])
    sweep = tasks.parent / "sweep"
    sweep.mkdir()
    (sweep / "sweep.json").write_text(json.dumps({"task_file": str(path), "combos": [[]], "digests": ["x"]}))
    _launch_hydra(sweep, 1, [])
    assert not pwned.exists()
    assert "a task may not configure Hydra" in (sweep / "0" / "error.txt").read_text()
    assert not list(sweep.rglob("config.yaml"))  # Hydra writes no copy of any config
