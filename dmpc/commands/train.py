"""`dmpc train`: fit the trajectory-diffusion prior on a dataset; every TrainConfig field is a flag."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from dmpc.cli import command
from dmpc.errors import DmpcError


def _args(p: argparse.ArgumentParser) -> None:
    from dmpc.train import TrainConfig

    p.add_argument("--config", type=Path, help="YAML file of TrainConfig fields (flags override it)")
    for name, f in TrainConfig.model_fields.items():
        flag = "--" + name.replace("_", "-")
        if f.annotation is bool:
            p.add_argument(flag, dest=name, action=argparse.BooleanOptionalAction, default=None, help=f.description)
        else:
            default = f.get_default(call_default_factory=True)
            p.add_argument(flag, dest=name, default=None, metavar=name.upper(),
                           help=f"{f.description} (default {json.dumps(default)})")


def _value(text: str) -> Any:
    """Flag values are JSON when they parse as JSON (numbers, lists, objects, null), else strings."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


@command("train", "train the diffusion prior on a dataset (x0 loss, EMA, resumable)", _args)
def _train(args: argparse.Namespace) -> int:
    import yaml

    from dmpc.train import TrainConfig, parse_train_config, train

    values: dict[str, Any] = {}
    if args.config is not None:
        if not args.config.is_file():
            raise DmpcError(f"--config: file not found: {args.config}")
        loaded = yaml.safe_load(args.config.read_text()) or {}
        if not isinstance(loaded, dict):
            raise DmpcError(f"--config {args.config}: expected a mapping of TrainConfig fields")
        values.update(loaded)
    for name, f in TrainConfig.model_fields.items():
        v = getattr(args, name, None)
        if v is None:
            continue
        text_field = f.annotation in (str, str | None)
        values[name] = v if isinstance(v, bool) or text_field else _value(v)
    cfg = parse_train_config(values, source="dmpc train")
    path = train(cfg)
    print(f"checkpoint: {path}")
    return 0
