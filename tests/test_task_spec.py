"""Task composition (Hydra), validation (pydantic) and objective building, on the shipped tasks."""

from __future__ import annotations

from pathlib import Path

import pytest

from dmpc.config import PACKAGE_DIR, compose_task, packaged_tasks
from dmpc.errors import DmpcError
from dmpc.task import load_task, resolve_layout

TASKS = sorted((Path(__file__).resolve().parent.parent / "tasks").glob("*.yaml"))


@pytest.mark.parametrize("path", TASKS, ids=[p.stem for p in TASKS])
def test_every_shipped_task_loads_and_builds(path: Path) -> None:
    task = load_task(path)
    layout, dt = resolve_layout(task.spec)
    objective = task.build_objective(layout, task.spec.planner.horizon + 1, dt)
    assert task.spec.rewards, "a task without a reward plans nothing"
    assert objective.reward is not None


def test_overrides_and_planner_group(repo: Path) -> None:
    task = load_task(repo / "tasks/energy.yaml", ["rewards.energy.weight=0.5", "planner=config_A", "seed=3"])
    assert task.spec.rewards["energy"].weight == 0.5
    assert task.spec.planner.replan_margin == 0 and task.spec.planner.cache_skip == 0
    assert task.spec.seed == 3
    # composed from walk: the tracking term and the joint box come along
    assert "tracking" in task.spec.rewards and "joint_limits" in task.spec.constraints


def test_baseline_is_one_override(repo: Path) -> None:
    p = load_task(repo / "tasks/walk.yaml", ["planner=baseline"]).spec.planner
    assert (p.n_candidates, p.guidance, p.projection) == (1, False, False)


def _err(path: Path, overrides: list[str] | None = None) -> str:
    with pytest.raises(DmpcError) as info:
        task = load_task(path, overrides or [])
        layout, dt = resolve_layout(task.spec)
        task.build_objective(layout, task.spec.planner.horizon + 1, dt)
    msg = str(info.value)
    assert "\n" not in msg, "errors are one line"
    return msg


# (id, task, overrides, substrings the one-line error must all hold, substrings of which it must hold one)
ERRORS = [
    ("unknown-top-level-key", "walk", ["+planer.horizon=3"], ("planer", "valid:", "planner"), ()),
    ("unknown-planner-key", "walk", ["+planner.horizn=3"], ("planner.horizn", "horizon"), ()),
    ("wrong-type", "walk", ["planner.n_candidates=many"], ("planner.n_candidates",), ()),
    ("unknown-term-did-you-mean", "walk", ["rewards.tracking.term=velocity_traking_exp"],
     ("rewards.tracking.term", "did you mean 'velocity_tracking_exp'"), ()),
    ("unknown-param", "walk", ["+rewards.tracking.params.sigmaa=1"], ("rewards.tracking.params.sigmaa", "sigma"), ()),
    ("param-wrong-type", "walk", ["rewards.tracking.params.sigma=wide"], ("rewards.tracking.params.sigma",), ()),
    ("joint-not-in-layout", "joint_position_neg", ["rewards.rear_calf.params.elements=[RR_calf,RL_calff]"],
     ("RL_calff", "RL_calf"), ()),
    ("field-not-in-layout", "joint_position_neg", ["constraints.rear_calf_box.params.field=qq"], ("qq",), ()),
    ("box-low-above-high", "joint_position_neg", ["constraints.rear_calf_box.params.low=-1.0"],
     (), ("rear_calf_box", "low")),
    # two boxes on the same joints that do not overlap: each feasible alone, empty together
    ("infeasible-intersection", "joint_position_neg",
     ["+constraints.other.type=box", "+constraints.other.params.field=q",
      "+constraints.other.params.elements=[RR_calf]", "+constraints.other.params.low=-1.2",
      "+constraints.other.params.high=-1.0"],
     (), ("empty", "infeasible")),
]


@pytest.mark.parametrize(("task", "overrides", "all_of", "one_of"), [c[1:] for c in ERRORS],
                         ids=[c[0] for c in ERRORS])
def test_bad_task_is_one_line_naming_it(repo: Path, task: str, overrides: list[str], all_of: tuple[str, ...],
                                        one_of: tuple[str, ...]) -> None:
    msg = _err(repo / f"tasks/{task}.yaml", overrides)
    for part in all_of:
        assert part in msg
    assert not one_of or any(part in msg for part in one_of)


def test_missing_task_file() -> None:
    with pytest.raises(DmpcError, match="task file not found: nowhere.yaml"):
        compose_task("nowhere.yaml")


def test_missing_snippet_is_one_line(tmp_path: Path) -> None:
    (tmp_path / "t.yaml").write_text("defaults:\n  - base\n  - /rewards@rewards.x: no_such_snippet\n  - _self_\n")
    msg = _err(tmp_path / "t.yaml")
    assert "no_such_snippet" in msg


def test_task_outside_the_repo_uses_packaged_base(tmp_path: Path) -> None:
    (tmp_path / "rewards").mkdir()
    (tmp_path / "rewards" / "mine.yaml").write_text("term: joint_vel_l2\nweight: 0.1\n")
    (tmp_path / "tasks").mkdir()
    (tmp_path / "tasks" / "t.yaml").write_text(
        "defaults:\n  - base\n  - /rewards@rewards.mine: mine\n  - _self_\nname: mine\n")
    task = load_task(tmp_path / "tasks" / "t.yaml")
    assert task.spec.rewards["mine"].weight == 0.1
    assert task.spec.planner.horizon == 11  # from the packaged base


def test_task_anywhere_composes_packaged_tasks_and_snippets(tmp_path: Path) -> None:
    """A task in any folder extends a shipped task and pulls shipped reward / constraint snippets."""
    (tmp_path / "mine.yaml").write_text(
        "defaults:\n  - energy\n  - /rewards@rewards.jv: joint_vel\n"
        "  - /constraints@constraints.rate: action_rate\n  - _self_\nname: mine\n")
    task = load_task(tmp_path / "mine.yaml")
    assert set(task.spec.rewards) == {"tracking", "energy", "jv"}
    assert set(task.spec.constraints) == {"joint_limits", "rate"}


def test_packaged_task_by_name_and_the_repo_links() -> None:
    assert compose_task("walk")["name"] == "walk"
    assert "walk" in packaged_tasks() and "energy" in packaged_tasks()
    repo = Path(__file__).resolve().parent.parent
    for folder in ("tasks", "rewards", "constraints"):  # the repo's folders are the packaged ones
        assert (repo / folder).resolve() == (repo / "dmpc" / "conf" / folder).resolve()
    with pytest.raises(DmpcError, match=r"packaged task name \(balance, .*walk\): walkk"):
        compose_task("walkk")


def test_missing_snippet_lists_folders_searched_and_choices(tmp_path: Path) -> None:
    (tmp_path / "t.yaml").write_text("defaults:\n  - base\n  - /rewards@rewards.x: joint_velx\n  - _self_\n")
    msg = _err(tmp_path / "t.yaml")
    assert f"searched: {tmp_path}" in msg and str(PACKAGE_DIR) in msg
    assert "rewards/ has: " in msg and "joint_vel," in msg


def test_weight_schedule_is_piecewise_constant(repo: Path) -> None:
    task = load_task(repo / "tasks/height_transition.yaml")
    run = task.spec.run
    assert run.weights_at(0.0) == {} and run.weights_at(3.99) == {}
    assert run.weights_at(4.0) == {"height_nominal": 0.0, "height": 200.0} == run.weights_at(9.0)


@pytest.mark.parametrize(("override", "needle"), [
    ("+run.weight_schedule.heigt=[[1.0,2.0]]", "run.weight_schedule.heigt: no such reward term; valid: height,"),
    ("run.weight_schedule.height=[[4.0,1.0],[2.0,0.0]]", "strictly increasing"),
    ("run.weight_schedule.height=[]", "at least one"),
])
def test_bad_weight_schedule_names_the_key(repo: Path, override: str, needle: str) -> None:
    assert needle in _err(repo / "tasks/height_transition.yaml", [override])
