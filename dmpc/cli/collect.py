"""`dmpc collect`: demonstrations from the robot's demonstrator into an episode dataset.

Every :class:`~dmpc.apps.collect.CollectOptions` field is a flag, and so is every field of the
robot's recipe options (``--robot NAME`` picks them; the Go2's are the default): ranges as
``LOW,HIGH`` (``--vx -1,1``; a negative first number needs ``--vx=-1,1``), the fixed command as
``--command VX,VY,YAW``, fractions as numbers, ``--randomize [FRACTION]`` (bare: every episode),
``--env KEY=VALUE`` (repeatable, dotted keys, JSON values: ``--env terrain=rough --env
randomization.latency=[0.01,0.02]``).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import types
import typing
from pathlib import Path
from typing import Any

from dmpc.cli import command, console, current_argv
from dmpc.errors import DmpcError

_OWN = ("out", "episodes", "seconds", "workers", "seed", "resume", "robot", "env", "states", "progress",
        "start_method")


def _range_arg(text: str) -> tuple[float, float]:
    parts = text.replace(":", ",").split(",")
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"expected LOW,HIGH, got {text!r}")
    try:
        return float(parts[0]), float(parts[1])
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected two numbers LOW,HIGH, got {text!r}") from None


def _tuple_arg(n: int) -> Any:
    def parse(text: str) -> tuple[float, ...]:
        try:
            vals = tuple(float(p) for p in text.split(","))
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {n} comma-separated numbers, got {text!r}") from None
        if len(vals) != n:
            raise argparse.ArgumentTypeError(f"expected {n} comma-separated numbers, got {text!r}")
        return vals

    return parse


def _env_arg(text: str) -> tuple[str, Any]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    try:
        parsed = json.loads(value)
    except json.JSONDecodeError:
        parsed = value
    return key, parsed


def _robot(argv: list[str]) -> str:
    for i, a in enumerate(argv):
        if a == "--robot" and i + 1 < len(argv):
            return argv[i + 1]
        if a.startswith("--robot="):
            return a.split("=", 1)[1]
    return "go2"


def _recipe_flag(p: argparse.ArgumentParser, name: str, f: Any) -> None:
    """One flag for a recipe option: tuples of floats as comma lists, floats and ints as numbers."""
    ann = f.annotation
    if typing.get_origin(ann) in (typing.Union, types.UnionType):  # X | None: the X
        ann = next(a for a in typing.get_args(ann) if a is not type(None))
    base = ann
    flag, dest = "--" + name.replace("_", "-"), name
    if name == "command":  # the subcommand's name lives in args.command
        dest = "fixed_command"
    default = f.get_default(call_default_factory=True)
    shown = ",".join(f"{v:g}" for v in default) if isinstance(default, tuple) else default
    help_text = f"{f.description or ''} (default {shown})".replace("%", "%%")
    if typing.get_origin(base) is tuple:
        n = len(typing.get_args(base))
        p.add_argument(flag, dest=dest, type=_range_arg if n == 2 else _tuple_arg(n), default=None,
                       metavar="LOW,HIGH" if n == 2 else ",".join(["X"] * n), help=help_text)
    elif name == "randomize":
        p.add_argument(flag, dest=dest, type=float, nargs="?", const=1.0, default=None, metavar="FRACTION",
                       help=help_text)
    elif base in (int, float):
        p.add_argument(flag, dest=dest, type=base, default=None, help=help_text)
    elif base is bool:
        p.add_argument(flag, dest=dest, action=argparse.BooleanOptionalAction, default=None, help=help_text)
    else:
        p.add_argument(flag, dest=dest, type=_env_value, default=None, help=help_text)


def _env_value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def add_collect_arguments(parser: argparse.ArgumentParser, robot: str | None = None) -> None:
    """The ``dmpc collect`` flags for ``robot`` (default: the one ``--robot`` names on the command line)."""
    from dmpc.apps.collect import CollectOptions, get_recipe, options_model

    d = CollectOptions.model_fields
    p = parser
    p.add_argument("--out", "-o", required=True, type=Path, help="dataset file to write (.h5)")
    p.add_argument("--episodes", "-n", required=True, type=int, help=d["episodes"].description)
    p.add_argument("--seconds", type=float, default=d["seconds"].default, help=d["seconds"].description)
    p.add_argument("--workers", "-j", type=int, default=d["workers"].default, help=d["workers"].description)
    p.add_argument("--seed", type=int, default=d["seed"].default, help=d["seed"].description)
    p.add_argument("--resume", action="store_true", help=d["resume"].description)
    p.add_argument("--robot", default=d["robot"].default, help=d["robot"].description)
    p.add_argument("--plugin", action="append", default=[], metavar="MODULE_OR_FILE",
                   help="import this module or .py file first (a robot of your own registers there); repeatable")
    p.add_argument("--env", type=_env_arg, action="append", default=[], metavar="KEY=VALUE",
                   help=d["env"].description + " (repeatable; dotted keys, JSON values)")
    p.add_argument("--states", choices=typing.get_args(d["states"].annotation), default=None,
                   help=f"{d['states'].description} (default: {d['states'].default})")
    p.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar")
    p.add_argument("--start-method", choices=["auto", "fork", "spawn", "forkserver"], default=None,
                   help="how worker processes start (default auto: fork on Linux, else spawn)")
    argv = current_argv()
    _load_plugins(argv)
    try:
        model = options_model(get_recipe(robot or _robot(argv)))
    except DmpcError:
        return  # an unknown robot is reported when the command runs, with the valid names
    for name, f in model.model_fields.items():
        if name not in _OWN and name not in d:
            _recipe_flag(p, name, f)


def _load_plugins(argv: list[str]) -> None:
    from dmpc import registry

    plugins = [argv[i + 1] for i, a in enumerate(argv[:-1]) if a == "--plugin"]
    plugins += [a.split("=", 1)[1] for a in argv if a.startswith("--plugin=")]
    if plugins:
        with contextlib.suppress(DmpcError):  # reported again, on one line, when the command runs
            registry.load_all(plugins)


def options_from_args(args: argparse.Namespace) -> Any:
    """The validated collect options of a namespace parsed with :func:`add_collect_arguments`."""
    from dmpc import registry
    from dmpc.apps.collect import CollectOptions, get_recipe, options_model

    registry.load_all(list(getattr(args, "plugin", []) or []))
    model = options_model(get_recipe(getattr(args, "robot", "go2") or "go2"))
    values: dict[str, Any] = {}
    if getattr(args, "fixed_command", None) is not None:
        values["command"] = args.fixed_command
    for name in model.model_fields:
        if name in ("env", "command") or not hasattr(args, name):
            continue
        value = getattr(args, name)
        if value is not None:
            values[name] = value
    env: dict[str, Any] = {}
    for key, value in getattr(args, "env", []) or []:
        cur = env
        parts = key.split(".")
        for part in parts[:-1]:
            cur = cur.setdefault(part, {})
            if not isinstance(cur, dict):
                raise DmpcError(f"--env {key}: '{part}' is set to a value and used as a section")
        cur[parts[-1]] = value
    values["env"] = env
    return CollectOptions.build(**values)


def _args(p: argparse.ArgumentParser) -> None:
    add_collect_arguments(p)


@command("collect", "run the demonstrator and write episodes to a dataset (interrupt-safe, resumable)", _args)
def _collect(args: argparse.Namespace) -> int:
    from dmpc.apps.collect import collect_with, format_result, get_recipe
    from dmpc.robots.recipes import recipe_notes

    opts = options_from_args(args)
    recipe = get_recipe(opts.robot)
    for line in recipe_notes(recipe, opts):
        print(f"dmpc collect: note: {line}", file=sys.stderr, flush=True)
    result = collect_with(opts, recipe)
    console().print(format_result(result))
    return 130 if getattr(result, "interrupted", False) else 0
