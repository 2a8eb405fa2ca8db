"""The `dmpc` command line: one module per subcommand, loaded only when that subcommand runs.

Every subcommand turns a :class:`~dmpc.errors.DmpcError` into one line on stderr and exit code 2
(``--debug`` prints the traceback instead); Ctrl-C exits with 130 after the subcommand has closed
what it was writing. ``dmpc --help`` imports no subcommand (so no torch): the table below is all it
needs.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Callable, Sequence
from typing import Any

from dmpc.errors import DmpcError

Handler = Callable[[argparse.Namespace], int]
ArgsBuilder = Callable[[argparse.ArgumentParser], None]

#: subcommand -> (module that registers it, one-line help shown by `dmpc --help`)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "run": ("dmpc.cli.run", "run a task in closed loop (or sweep it with -m) and summarize"),
    "validate": ("dmpc.cli.validate", "compose and check a task as `run` would, short of stepping physics"),
    "plugins": ("dmpc.cli.plugins", "list every reward term and constraint with its parameters"),
    "layout": ("dmpc.cli.layout", "list a robot's trajectory layout: fields, elements, units and frames"),
    "calibrate": ("dmpc.cli.calibrate", "choose the strongest reward weight that keeps tracking (Table I rule)"),
    "collect": ("dmpc.cli.collect", "run the demonstrator and write episodes to a dataset (resumable)"),
    "train": ("dmpc.cli.train", "train the diffusion prior on a dataset (x0 loss, EMA, resumable)"),
    "train-reward": ("dmpc.cli.train_reward", "train a neural reward model f(tau_k, k) on a dataset label"),
    "train-policy": ("dmpc.cli.train_policy", "train the Diffusion Policy baseline (actions given the observation) "
                                              "on a dataset"),
    "finetune": ("dmpc.cli.finetune", "finetune the prior by reward-weighted denoising on its own rollouts"),
}
_REGISTERED: dict[str, tuple[ArgsBuilder, Handler]] = {}
_ARGV: list[str] = []


def command(name: str, help: str, args: ArgsBuilder) -> Callable[[Handler], Handler]:
    """Register subcommand ``name`` (listed in :data:`SUBCOMMANDS`): ``args`` adds its arguments, the
    decorated function runs it. ``help`` is the table's line (kept beside the handler for readers)."""

    def deco(fn: Handler) -> Handler:
        _REGISTERED[name] = (args, fn)
        return fn

    return deco


def console() -> Any:
    """A rich console; a wide fixed width when output is not a terminal (logs, pipes, CI)."""
    from rich.console import Console

    return Console(width=None if sys.stdout.isatty() else 160)


def current_argv() -> list[str]:
    """The arguments :func:`main` is parsing (for a builder whose flags depend on another flag)."""
    return list(_ARGV)


def _load(name: str) -> tuple[ArgsBuilder, Handler]:
    if name not in _REGISTERED:
        importlib.import_module(SUBCOMMANDS[name][0])
    return _REGISTERED[name]


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line (``dmpc run: error: ... (see dmpc run --help)``), exit 2."""

    def error(self, message: str) -> Any:  # noqa: D401 - argparse's hook
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The parser; subcommand arguments are added for ``only`` (None: for every subcommand)."""
    parser = _Parser(prog="dmpc", description="Diffusion-MPC: plan with a trajectory-diffusion prior")
    parser.add_argument("--debug", action="store_true", help="print the traceback of an error instead of one line")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, help_text) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if only is None or name == only:
            _load(name)[0](p)
    return parser


def _chosen(argv: list[str]) -> str | None:
    """The subcommand named in ``argv`` (the first word that is one), or None."""
    return next((a for a in argv if a in SUBCOMMANDS), None)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv  # accepted anywhere on the line, not only before the subcommand
    argv = [a for a in argv if a != "--debug"]
    name = _chosen(argv)
    _ARGV[:] = argv  # read by builders while this line is parsed, then cleared (no later caller sees it)
    try:
        parser = build_parser(only=name or "")
        args, extra = parser.parse_known_args(argv)
    finally:
        _ARGV.clear()
    args.debug = debug
    # Hydra overrides may follow flags (`dmpc run t.yaml -m a=1,2 b=3`): argparse leaves them over.
    overrides = [a for a in extra if "=" in a or a.startswith("~")]
    if hasattr(args, "overrides") and len(overrides) == len(extra):
        args.overrides = [*args.overrides, *overrides]
    elif extra:
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    if not args.command:
        parser.print_help()
        return 2
    handler = _load(args.command)[1]
    previous = _stop_on_sigterm()
    try:
        return handler(args)
    except DmpcError as exc:
        if args.debug:
            raise
        print(f"dmpc {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # the disk or the file system said no: name the path, no traceback
        if args.debug:
            raise
        from dmpc.io.files import disk_error

        print(f"dmpc {args.command}: error: {disk_error(getattr(exc, 'filename', '') or '?', exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"dmpc {args.command}: interrupted", file=sys.stderr)
        return 130
    finally:
        _restore_sigterm(previous)


def _stop_on_sigterm() -> Any:
    """SIGTERM (a scheduler, ``kill``) stops a command like Ctrl-C does: it saves and exits 130."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return None

    def handler(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    return signal.signal(signal.SIGTERM, handler)


def _restore_sigterm(previous: Any) -> None:
    import signal
    import threading

    if previous is not None and threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":  # run as a module: use the imported copy, where subcommands register
    from dmpc.cli import main as _main

    sys.exit(_main())
