"""`dmpc layout [--robot NAME]`: a robot's per-step vector, field by field: columns, elements, units, frame."""

from __future__ import annotations

import argparse

from dmpc.cli import command, console


def _args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot", default=None, help="robot name (default: every registered robot)")
    p.add_argument("--plugin", action="append", default=[], metavar="MODULE_OR_FILE",
                   help="import this module or .py file first (a robot of your own); repeatable")


@command("layout", "list a robot's trajectory layout: fields, elements, units and frames", _args)
def _layout(args: argparse.Namespace) -> int:
    from rich.table import Table

    from dmpc import registry, robots

    registry.load_all(list(args.plugin))
    out = console()
    for name in [args.robot] if args.robot else robots.names():
        layout = robots.layout(name)
        docs = robots.field_docs(name)
        entry = robots.get(name)
        table = Table(title=f"{name}: {entry.description or 'robot'} -- row width W = {layout.dim} "
                            f"({layout.state_dim} state + {layout.action_dim} action), dt = "
                            f"{robots.control_dt(name):g} s")
        for col in ("field", "kind", "columns", "elements", "units", "frame", "what"):
            table.add_column(col, overflow="fold")
        for f in layout.fields:
            sl = layout.slice(f.name)
            doc = docs.get(f.name)
            table.add_row(f.name, f.kind, f"{sl.start}:{sl.stop}", ", ".join(map(str, f.elements or [])) or "-",
                          doc.units if doc else "", doc.frame if doc else "", doc.description if doc else "")
        out.print(table)
    return 0
