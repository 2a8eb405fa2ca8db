"""`dmpc collect`: demonstrations from the robot's demonstrator into an episode dataset."""

from __future__ import annotations

import argparse

from dmpc.cli import command


def _args(p: argparse.ArgumentParser) -> None:
    from dmpc.apps.collect import add_collect_arguments

    add_collect_arguments(p)


@command("collect", "run the demonstrator and write episodes to a dataset (interrupt-safe, resumable)", _args)
def _collect(args: argparse.Namespace) -> int:
    from dmpc.apps.collect import collect_with, options_from_args, print_result

    result = collect_with(options_from_args(args))
    print_result(result)
    return 130 if getattr(result, "interrupted", False) else 0
