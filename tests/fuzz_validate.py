"""Fuzzing the validate path: random overrides and random task files must end in a DmpcError or succeed.

``tests/test_fuzz.py`` runs 500 cases in CI; ``python benchmarks/bench_fuzz.py --cases 5000`` the long
run. Any exception that is not a one-line :class:`~dmpc.errors.DmpcError` is a bug (a traceback a user
would see).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from dmpc.errors import DmpcError

#: Keys a user would override (a few misspelled), and the raw values they might give.
KEYS = [
    "name", "robot", "checkpoint", "seed", "plugins", "description",
    "planner.horizon", "planner.n_candidates", "planner.scheduler", "planner.steps", "planner.guidance",
    "planner.guidance_scale", "planner.projection", "planner.replan_margin", "planner.cache_skip",
    "planner.cache_refresh", "planner.warm_tail", "planner.refresh_every", "planner.device", "planner.cpu_threads",
    "planner.compile",
    "planner.n_candidate", "run.episodes", "run.seconds", "run.num_envs", "run.live", "run.video",
    "run.weight_schedule", "run.weight_schedule.tracking", "run.output_dir",
    "rewards.tracking.weight", "rewards.tracking.term", "rewards.tracking.params.sigma", "rewards.tracking.params",
    "rewards.new.term", "rewards.new.weight", "rewards.new.params.field",
    "constraints.joint_limits.type", "constraints.joint_limits.enabled", "constraints.joint_limits.params.low",
    "constraints.joint_limits.params.field", "constraints.joint_limits.params.elements",
    "env.command.mode", "env.command.value", "env.terrain", "env.bogus", "env.randomization.enabled",
    "planner", "hydra/launcher", "~rewards.tracking", "+extra",
]


def value_text(v: Any) -> str:
    """How a value is written on the command line (Hydra's grammar)."""
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, (list, tuple)):
        return "[" + ",".join(value_text(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ",".join(f"{k}:{value_text(x)}" for k, x in v.items()) + "}"
    if v is None:
        return "null"
    return str(v)


def check_one(task_file: str | Path, overrides: list[str]) -> str:
    """Compose, validate and bind ``task_file`` with ``overrides`` (what ``dmpc validate --no-checkpoint``
    does); returns ``"ok"`` or ``"error"``. Anything but a DmpcError propagates (that is the bug)."""
    from dmpc.task import load_task, resolve_layout

    try:
        task = load_task(task_file, overrides)
        layout, dt = resolve_layout(task.spec)
        task.build_objective(layout, task.spec.planner.horizon + 1, dt)
        from dmpc import robots

        robots.config_class(task.spec.robot).coerce(task.spec.env)
    except DmpcError as exc:
        text = str(exc)
        if "\n" in text.strip():
            raise AssertionError(f"a DmpcError of several lines: {text!r}") from None
        return "error"
    return "ok"


def strategies() -> Any:
    """Hypothesis strategies: (task YAML text or None, overrides)."""
    from hypothesis import strategies as st

    scalars = st.one_of(st.integers(-10**12, 10**12), st.floats(allow_nan=True, allow_infinity=True),
                        st.booleans(), st.none(), st.text(alphabet="abcxyz_.-/~${}:[] 0123", max_size=12),
                        st.sampled_from(["walk", "config_A", "ddim", "cpu", "auto", "go2", "q", "RL_calf", "fixed"]))
    values = st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=3),
                                                            st.dictionaries(st.sampled_from(["a", "mode", "x"]),
                                                                            inner, max_size=2)), max_leaves=4)
    override = st.builds(lambda k, v: k if k.startswith("~") else f"{k}={value_text(v)}", st.sampled_from(KEYS),
                         values)
    junk = st.text(max_size=20).filter(lambda t: "\n" not in t and "\x00" not in t)
    overrides = st.lists(st.one_of(override, junk.map(lambda t: f"planner.steps={t}")), max_size=4)
    yaml_values = st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=3),
                                                                 st.dictionaries(st.sampled_from(KEYS[:10]), inner,
                                                                                 max_size=3)), max_leaves=6)
    tasks = st.one_of(st.none(), st.dictionaries(st.sampled_from(["name", "planner", "rewards", "run", "env", "robot",
                                                                  "constraints", "seed", "hydra", "plugins"]),
                                                 yaml_values, max_size=4))
    return tasks, overrides


def task_text(data: dict[str, Any] | None) -> str | None:
    """A task YAML file that composes onto ``walk`` and sets ``data``."""
    import yaml

    if data is None:
        return None
    return "defaults:\n  - walk\n  - _self_\n" + yaml.safe_dump(data, sort_keys=False)


def run(cases: int, folder: Path, seed: int = 0) -> dict[str, int]:
    """``cases`` random (task, overrides); returns the counts of ok and error outcomes."""
    import shutil

    from hypothesis import HealthCheck, given, settings
    from hypothesis import seed as hseed

    repo = Path(__file__).resolve().parent.parent  # the checkout (this file is in tests/)
    for sub in ("tasks", "rewards", "constraints"):
        if not (folder / sub).exists():
            shutil.copytree(repo / sub, folder / sub)
    counts = {"ok": 0, "error": 0}
    tasks, overrides = strategies()

    @hseed(seed)
    @settings(max_examples=cases, deadline=None, database=None, derandomize=True,
              suppress_health_check=list(HealthCheck))
    @given(tasks, overrides)
    def one(data: dict[str, Any] | None, ov: list[str]) -> None:
        text = task_text(data)
        path = folder / "tasks" / "walk.yaml"
        if text is not None:
            path = folder / "tasks" / "fuzz.yaml"
            path.write_text(text)
        counts[check_one(path, ov)] += 1

    one()
    return counts


