"""Subcommands of `dmpc` beyond `plugins` and `validate`; importing this package registers them."""

from dmpc.commands import collect, run, train  # noqa: F401
