"""`dmpc calibrate TASK --keep-tracking 0.97 [--param KEY] [--range A,B,...]`: the strongest reward weight
that keeps velocity tracking within a fraction of the no-planning baseline's (the paper's Table I rule)."""

from __future__ import annotations

import argparse
from pathlib import Path

from dmpc.cli import command, console
from dmpc.errors import DmpcError


def _values(text: str) -> list[float]:
    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None


def _args(p: argparse.ArgumentParser) -> None:
    p.add_argument("task", help="task YAML file")
    p.add_argument("overrides", nargs="*", help="Hydra overrides key=value applied to every run")
    p.add_argument("--keep-tracking", type=float, default=0.97,
                   help="fraction of the no-planning baseline's tracking every run must keep (default 0.97)")
    p.add_argument("--param", help="the key to calibrate (default: the first non-tracking reward's weight)")
    p.add_argument("--range", dest="values", type=_values,
                   help="values to try, comma-separated (default: the current weight x 0.25, 0.5, 1, 2, 4, 8)")
    p.add_argument("--out", type=Path, help="results folder (default runs/<task>/calibrate-<param>)")
    p.add_argument("--measures", default="tracking_lin_exp,tracking_yaw_exp",
                   help="the summary's tracking measures to keep, higher is better (default: the planar and yaw "
                        "exponential tracking of the paper's protocol)")


@command("calibrate", "choose the strongest reward weight that keeps tracking (the paper's Table I rule)", _args)
def _calibrate(args: argparse.Namespace) -> int:
    from rich.table import Table

    from dmpc.apps.calibrate import best_found, calibrate, default_param

    param, current = (args.param, None) if args.param else default_param(args.task, args.overrides)
    values = args.values
    if values is None:
        if current is None:
            raise DmpcError("--range: give the values to try for --param")
        values = [current * f for f in (0.25, 0.5, 1.0, 2.0, 4.0, 8.0)]
    measures = tuple(m.strip() for m in args.measures.split(",") if m.strip())
    result = calibrate(args.task, param, values, keep=args.keep_tracking, overrides=args.overrides, out=args.out,
                       measures=measures)
    ref = ", ".join(f"{k} {v:.4f}" for k, v in result.reference.items())
    table = Table(title=f"calibrate {param}: keep {', '.join(measures)} >= {result.keep:g} x the no-planning "
                        f"baseline ({ref})")
    for col in ("value", *measures, "ratios", "keeps", "executed rewards"):
        table.add_column(col, overflow="fold")
    for r in result.rows:
        if r["status"] != "done":
            table.add_row(f"{r['value']:g}", r["status"], *[""] * (len(measures) + 2))
            continue
        executed = ", ".join(f"{k} {v:.4g}" for k, v in r["executed"].items())
        table.add_row(f"{r['value']:g}", *[f"{r[m]:.4f}" for m in measures],
                      " / ".join(f"{r[m + '_ratio']:.3f}" for m in measures), "yes" if r["keeps"] else "no",
                      executed)
    console().print(table)
    if result.chosen is None:
        raise DmpcError(f"calibrate: no value of {param} keeps tracking >= {result.keep:g} x the baseline's; "
                        f"{best_found(result)} (results in {result.folder})")
    console().print(f"[green]chosen[/green]: {result.chosen} -> {result.folder / 'calibrated.yaml'}")
    return 0
