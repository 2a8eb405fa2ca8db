"""Subcommands of `dmpc` beyond `plugins` and `validate`; importing this package registers them."""

from dmpc.commands import collect, finetune, reward_model, run, train  # noqa: F401
