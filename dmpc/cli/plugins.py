"""`dmpc plugins`: every registered reward term and constraint set, with its parameters and defaults."""

from __future__ import annotations

import argparse

from dmpc.cli import command, console


def _args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--plugin", action="append", default=[], metavar="MODULE_OR_FILE",
                   help="also load this plugin (dotted module or .py file, relative to the working directory); "
                        "repeatable")
    p.add_argument("--task", help="also load the plugins listed by this task file (paths relative to the task file)")


@command("plugins", "list every reward term and constraint with its parameters", _args)
def _plugins(args: argparse.Namespace) -> int:
    from rich.table import Table

    from dmpc import registry

    registry.load_all(list(args.plugin))
    if args.task:
        from dmpc.task import load_task

        load_task(args.task)  # loads the task's plugins, resolved against the task file as `run` does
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
