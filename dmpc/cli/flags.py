"""Command-line flags generated from a pydantic config: one ``--flag`` per field.

Used by `dmpc train`, `dmpc train-reward` and `dmpc finetune`, so every config field is a flag
with its description and default, and ``--config FILE.yaml`` supplies any of them.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from dmpc.errors import DmpcError


def config_flags(p: argparse.ArgumentParser, model: Any, skip: tuple[str, ...] = ()) -> None:
    """One flag per field of the pydantic ``model`` but ``skip`` (``--batch-size`` for ``batch_size``; bools
    as ``--x/--no-x``; other values parsed as JSON when they parse, else taken as strings)."""
    p.add_argument("--config", type=Path, help=f"YAML file of {model.__name__} fields (flags override it)")
    for name, f in model.model_fields.items():
        if name in skip:
            continue
        flag = "--" + name.replace("_", "-")
        text = (f.description or "").replace("%", "%%")  # argparse formats help with %
        if f.annotation is bool:
            p.add_argument(flag, dest=name, action=argparse.BooleanOptionalAction, default=None, help=text)
        else:
            default = "required" if f.is_required() else json.dumps(f.get_default(call_default_factory=True))
            p.add_argument(flag, dest=name, default=None, metavar=name.upper(), help=f"{text} (default {default})")


def config_values(args: argparse.Namespace, model: Any, skip: tuple[str, ...] = ()) -> dict[str, Any]:
    """The values given on the command line (and in ``--config``), ready for ``model(**values)``."""
    import yaml

    values: dict[str, Any] = {}
    if args.config is not None:
        if not args.config.is_file():
            raise DmpcError(f"--config: file not found: {args.config}")
        loaded = yaml.safe_load(args.config.read_text()) or {}
        if not isinstance(loaded, dict):
            raise DmpcError(f"--config {args.config}: expected a mapping of {model.__name__} fields")
        values.update(loaded)
    for name, f in model.model_fields.items():
        v = None if name in skip else getattr(args, name, None)
        if v is None:
            continue
        text_field = f.annotation in (str, str | None)
        values[name] = v if isinstance(v, bool) or text_field else _value(v)
    return values


def _value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text
