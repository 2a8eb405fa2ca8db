"""Load a task file and build its objective: the composite reward and the constraint set.

    load_task("tasks/walk.yaml", ["rewards.energy.weight=0.5"])  -> Task
    task.build_objective(layout, length, dt)                      -> Objective   (length L = H + 1 rows)

Loading composes the YAML (Hydra), validates it (pydantic), imports the task's plugins and
checks every term's parameters against its signature. Building resolves field and element names
against the layout and refuses an empty constraint set, so a bad task fails before any planning.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dmpc import registry
from dmpc.constraints.base import ConstraintSet
from dmpc.errors import DmpcError, unknown
from dmpc.layout import Layout
from dmpc.registry import BuildContext
from dmpc.spec import TaskSpec, parse_task


@dataclass
class Objective:
    """What the sampler needs from a task: R(tau) and C."""

    reward: Any  # dmpc.rewards.composite.CompositeReward
    constraints: ConstraintSet | None


@dataclass
class Task:
    spec: TaskSpec
    config: dict[str, Any]
    path: Path

    @property
    def base_dir(self) -> Path:
        return self.path.parent

    def build_objective(self, layout: Layout, length: int, dt: float, device: str = "cpu") -> Objective:
        """Bind every enabled reward term and constraint set to ``layout``, for trajectories of L = H + 1 rows."""
        from dmpc.constraints.intersection import Intersection
        from dmpc.rewards.composite import CompositeReward

        ctx = BuildContext(layout=layout, length=length, dt=dt, device=device)
        terms = []
        for name, r in self.spec.rewards.items():
            info = _term("reward", r.term, where=f"rewards.{name}.term")
            terms.append((name, r.weight, info.bind(ctx, r.params, where=f"rewards.{name}.params")))
        sets: list[ConstraintSet] = []
        for name, c in self.spec.constraints.items():
            if not c.enabled:
                continue
            info = _term("constraint", c.type, where=f"constraints.{name}.type")
            cset = info.bind(ctx, c.params, where=f"constraints.{name}.params")
            cset.name = name
            try:
                cset.check_feasible()
            except DmpcError as exc:
                raise DmpcError(f"constraints.{name}: {exc}") from None
            sets.append(cset)
        constraints: ConstraintSet | None
        if not sets:
            constraints = None
        elif len(sets) == 1:
            constraints = sets[0]
        else:
            constraints = Intersection(sets)
            try:
                constraints.check_feasible()
            except DmpcError as exc:
                names = ", ".join(s.name for s in sets)
                raise DmpcError(f"constraints ({names}): their intersection is empty: {exc}") from None
        return Objective(reward=CompositeReward(terms), constraints=constraints)


def _term(kind: registry.TermKind, name: str, where: str) -> registry.TermInfo:
    """The registered term ``name``, or an error at YAML key ``where`` with a did-you-mean."""
    terms = registry.all_terms(kind)
    if name not in terms:
        raise DmpcError(f"{where}: {unknown(f'{kind} term', name, terms)}")
    return terms[name]


def load_task(task_file: str | Path, overrides: list[str] | tuple[str, ...] = (), *,
              allow_env: bool = False) -> Task:
    """Compose, validate and load plugins; check term names and parameters (layout-free checks).

    ``allow_env`` lets the task read the machine through ``${oc.env:...}`` (refused otherwise).
    """
    from dmpc.config import compose_task, split_overrides

    path = Path(task_file).resolve() if Path(task_file).exists() else Path(task_file)
    data = compose_task(task_file, split_overrides(overrides)[0], allow_env=allow_env)
    spec = parse_task(data, source=Path(task_file).name)
    registry.load_all(spec.plugins, base_dir=path.parent)
    for name, r in spec.rewards.items():
        _term("reward", r.term, f"rewards.{name}.term").validate(r.params, where=f"rewards.{name}.params")
    for name, c in spec.constraints.items():
        _term("constraint", c.type, f"constraints.{name}.type").validate(c.params, where=f"constraints.{name}.params")
    return Task(spec=spec, config=data, path=path.resolve())


def resolve_layout(spec: TaskSpec) -> tuple[Layout, float]:
    """The layout and control period the task's terms bind to (the robot's; a checkpoint must match it)."""
    from dmpc import robots

    try:
        return robots.layout(spec.robot), robots.control_dt(spec.robot)
    except DmpcError as exc:
        raise DmpcError(f"robot: {exc}") from None
