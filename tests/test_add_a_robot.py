"""A robot defined outside dmpc/ -- a tiny MJCF cart on a rail -- goes validate -> collect -> train -> run
through the real CLI (the file is the last code block of docs/add-a-robot.md, so the docs run in CI).

The robot is a plugin file written into a temporary folder: a layout, an env with a config class, a
scripted demonstrator recipe and summary metrics, registered with one ``RobotEntry``. Tasks name it
with ``robot: cart`` and import it through their ``plugins:`` list; ``dmpc collect`` through
``--plugin``.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from dmpc.cli import main

DOC = Path(__file__).resolve().parent.parent / "docs" / "add-a-robot.md"
ROBOT_FILE = re.search(r"```python cart_robot.py\n(.*?)```", DOC.read_text(), re.S).group(1)  # type: ignore[union-attr]


def task_text(checkpoint: Path | None) -> str:
    ckpt = f"checkpoint: {checkpoint}\n" if checkpoint else ""
    return f"""defaults:
  - base
  - _self_
name: cart_home
robot: cart
{ckpt}plugins: [cart_robot.py]
planner:
  n_candidates: 4
rewards:
  home:
    term: field_target_l2
    weight: 1.0
    params: {{field: pos, target: 0.0}}
run:
  episodes: 2
  num_envs: 2
  seconds: 0.6
  live: false
"""


@pytest.fixture()
def cart(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    (tmp_path / "cart_robot.py").write_text(ROBOT_FILE)
    monkeypatch.chdir(tmp_path)
    return tmp_path


def test_a_robot_of_ones_own_goes_validate_collect_train_run(cart: Path, capsys: pytest.CaptureFixture[str]) -> None:
    task = cart / "cart.yaml"
    task.write_text(task_text(None))
    assert main(["validate", str(task)]) == 0, capsys.readouterr().err
    assert "layout D=3" in capsys.readouterr().out

    data = cart / "cart.h5"
    assert main(["collect", "--plugin", "cart_robot.py", "--robot", "cart", "--out", str(data), "-n", "4",
                 "--seconds", "1.0", "--no-progress"]) == 0, capsys.readouterr().err

    ckpt = cart / "ckpt"
    assert main(["train", "--dataset", str(data), "--out", str(ckpt), "--steps", "20", "--batch-size", "16",
                 "--warmup-steps", "2", "--save-every", "20", "--val-every", "20", "--log-every", "10",
                 "--model-kwargs", json.dumps({"channels": 8, "channel_mults": [1, 2], "groups": 4}),
                 "--device=cpu"]) == 0, capsys.readouterr().err

    task.write_text(task_text(ckpt))
    out = cart / "results"
    assert main(["run", str(task), "--out", str(out), "--no-live"]) == 0, capsys.readouterr().err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["episodes"] == 2 and summary["mean_abs_x"] is not None
    assert set(summary["reward_terms_executed"]) == {"home"}
    header = (out / "steps.csv").read_text().splitlines()[0]
    assert header == "episode,step,time,x,fallen"


def test_a_task_naming_an_unregistered_robot_lists_the_robots(cart: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    task = cart / "cart.yaml"
    task.write_text(task_text(None).replace("plugins: [cart_robot.py]\n", "").replace("robot: cart", "robot: kart"))
    assert main(["validate", str(task)]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "unknown robot 'kart'" in err and "go2" in err
