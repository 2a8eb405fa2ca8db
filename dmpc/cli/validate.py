"""`dmpc validate TASK [key=value ...]`: compose and check a task; print the resolved task."""

from __future__ import annotations

import argparse

from dmpc.cli import command, console


def _args(p: argparse.ArgumentParser) -> None:
    p.add_argument("task", help="task YAML file")
    p.add_argument("overrides", nargs="*", help="Hydra overrides key=value")
    p.add_argument("--allow-env", action="store_true",
                   help="let the task read environment variables (${oc.env:NAME}); refused otherwise")


@command("validate", "compose and check a task; print the resolved task", _args)
def _validate(args: argparse.Namespace) -> int:
    import yaml

    from dmpc.task import load_task, resolve_layout

    task = load_task(args.task, args.overrides, allow_env=args.allow_env)
    layout, dt = resolve_layout(task.spec)
    objective = task.build_objective(layout, task.spec.planner.horizon + 1, dt)
    print(yaml.safe_dump(task.spec.model_dump(mode="json"), sort_keys=False).rstrip())
    n_sets = 0 if objective.constraints is None else len(getattr(objective.constraints, "sets", [0]))
    console().print(f"[green]ok[/green]: {task.path.name}: {len(task.spec.rewards)} reward term(s), "
                    f"{n_sets} constraint set(s), layout D={layout.dim}")
    return 0
