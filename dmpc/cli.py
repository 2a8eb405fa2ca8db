"""The `dmpc` command line.

Every subcommand turns a :class:`~dmpc.errors.DmpcError` into one line on stderr and exit code 2;
Ctrl-C exits with 130 after the subcommand has closed what it was writing.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from typing import Any

from dmpc.errors import DmpcError

Handler = Callable[[argparse.Namespace], int]
_COMMANDS: dict[str, tuple[str, Callable[[argparse.ArgumentParser], None], Handler]] = {}


def command(name: str, help: str, args: Callable[[argparse.ArgumentParser], None]) -> Callable[[Handler], Handler]:
    """Register a subcommand: ``args`` adds its arguments, the decorated function runs it."""

    def deco(fn: Handler) -> Handler:
        _COMMANDS[name] = (help, args, fn)
        return fn

    return deco


def console() -> Any:
    """A rich console; a wide fixed width when output is not a terminal (logs, pipes, CI)."""
    from rich.console import Console

    return Console(width=None if sys.stdout.isatty() else 160)


# -- dmpc plugins ----------------------------------------------------------------------------
def _plugins_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--plugin", action="append", default=[], metavar="MODULE_OR_FILE",
                   help="also load this plugin (dotted module or .py file); repeatable")
    p.add_argument("--task", help="also load the plugins listed by this task file")


@command("plugins", "list every reward term and constraint with its parameters", _plugins_args)
def _plugins(args: argparse.Namespace) -> int:
    from rich.table import Table

    from dmpc import registry

    plugins = list(args.plugin)
    if args.task:
        from dmpc.task import load_task

        plugins += load_task(args.task).spec.plugins
    registry.load_all(plugins)
    out = console()
    for kind in ("reward", "constraint"):
        table = Table(title=f"{kind} terms", show_lines=False, expand=False)
        table.add_column("name", style="bold cyan", no_wrap=True)
        table.add_column("parameters (type = default)")
        table.add_column("what it does")
        table.add_column("from", style="dim")
        for name, info in registry.all_terms(kind).items():
            params = "\n".join(f"{n}: {t} = {d}" for n, t, d in info.describe_params()) or "-"
            table.add_row(name, params, info.doc, info.source)
        out.print(table)
    return 0


# -- dmpc validate ---------------------------------------------------------------------------
def _validate_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("task", help="task YAML file")
    p.add_argument("overrides", nargs="*", help="Hydra overrides key=value")
    p.add_argument("--allow-env", action="store_true",
                   help="let the task read environment variables (${oc.env:NAME}); refused otherwise")


@command("validate", "compose and check a task; print the resolved task", _validate_args)
def _validate(args: argparse.Namespace) -> int:
    import yaml

    from dmpc.task import load_task, resolve_layout

    task = load_task(args.task, args.overrides, allow_env=args.allow_env)
    layout, dt = resolve_layout(task.spec)
    objective = task.build_objective(layout, task.spec.planner.horizon + 1, dt)
    out = console()
    print(yaml.safe_dump(task.spec.model_dump(mode="json"), sort_keys=False).rstrip())
    n_sets = 0 if objective.constraints is None else len(getattr(objective.constraints, "sets", [0]))
    out.print(f"[green]ok[/green]: {task.path.name}: {len(task.spec.rewards)} reward term(s), "
                  f"{n_sets} constraint set(s), layout D={layout.dim}")
    return 0


# -- entry point -----------------------------------------------------------------------------
def _load_subcommand_modules() -> None:
    """Modules that add subcommands (collect, train, run, ...) register here when present."""
    import importlib

    for mod in ("dmpc.commands",):
        try:
            importlib.import_module(mod)
        except ModuleNotFoundError as exc:
            if exc.name != mod:
                raise


def build_parser() -> argparse.ArgumentParser:
    _load_subcommand_modules()
    parser = argparse.ArgumentParser(prog="dmpc", description="Diffusion-MPC: plan with a trajectory-diffusion prior")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (help_text, add_args, _) in _COMMANDS.items():
        add_args(sub.add_parser(name, help=help_text, description=help_text))
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    # Hydra overrides may follow flags (`dmpc run t.yaml -m a=1,2 b=3`): argparse leaves them over.
    overrides = [a for a in extra if "=" in a or a.startswith("~")]
    if hasattr(args, "overrides") and len(overrides) == len(extra):
        args.overrides = [*args.overrides, *overrides]
    elif extra:
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    if not args.command:
        parser.print_help()
        return 2
    try:
        return _COMMANDS[args.command][2](args)
    except DmpcError as exc:
        print(f"dmpc {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"dmpc {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # run as a module: use the imported copy, where subcommands register
    from dmpc.cli import main as _main

    sys.exit(_main())
