"""`dmpc validate TASK [key=value ...]`: everything `dmpc run` checks, short of stepping physics.

Composes and validates the task, checks the env config, the planner device and the checkpoint
(found, loads, its layout is the robot's), builds the planner, plans once from the prior's mean state
and checks every reward term on the candidates (shape, dtype, finite, a gradient where guidance is
on). Prints the resolved task and one ``ok`` line, or one error line naming the key (exit 2).
"""

from __future__ import annotations

import argparse

from dmpc.cli import command, console


def _args(p: argparse.ArgumentParser) -> None:
    p.add_argument("task", help="task YAML file")
    p.add_argument("overrides", nargs="*", help="Hydra overrides key=value")
    p.add_argument("--allow-env", action="store_true",
                   help="let the task read environment variables (${oc.env:NAME}); refused otherwise")
    p.add_argument("--no-checkpoint", dest="checkpoint", action="store_false",
                   help="check the task only (no checkpoint, no planning): for a robot without a prior yet")


@command("validate", "compose and check a task as `run` would, short of stepping physics", _args)
def _validate(args: argparse.Namespace) -> int:
    import yaml

    from dmpc.task import load_task, resolve_layout

    task = load_task(args.task, args.overrides, allow_env=args.allow_env)
    layout, dt = resolve_layout(task.spec)
    objective = task.build_objective(layout, task.spec.planner.horizon + 1, dt)
    detail = ""
    if args.checkpoint and (task.spec.checkpoint is not None or _ships_prior(task.spec.robot)):
        from dmpc.apps.evaluate import prepare_planner
        from dmpc.apps.planner import checkpoint_path, dry_run

        planner = prepare_planner(task, record=False)  # one plan: autograd, no recording to pay for
        if task.spec.planner.kind == "diffusion_policy":
            detail = f", diffusion policy {task.spec.planner.policy_checkpoint} loaded"
        else:
            means = dry_run(planner)
            detail = f", checkpoint {checkpoint_path(task)}, one plan: " + (
                ", ".join(f"{k} {v:.4g}" for k, v in means.items()) or "no reward terms")
    else:
        from dmpc.apps.evaluate import check_env

        check_env(task)
        detail = ", no checkpoint to check"
    print(yaml.safe_dump(task.spec.model_dump(mode="json"), sort_keys=False).rstrip())
    n_sets = 0 if objective.constraints is None else len(getattr(objective.constraints, "sets", [0]))
    console().print(f"[green]ok[/green]: {task.path.name}: {len(task.spec.rewards)} reward term(s), "
                    f"{n_sets} constraint set(s), layout D={layout.dim}{detail}")
    return 0


def _ships_prior(robot: str) -> bool:
    from dmpc import robots

    return robots.get(robot).checkpoint is not None
