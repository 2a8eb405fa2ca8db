"""User-facing errors: the CLI prints them on one line and exits with code 2."""

from __future__ import annotations

import difflib
from collections.abc import Iterable
from typing import Any


class DmpcError(Exception):
    """A problem with the user's input (task, file, name, value); never a bug in dmpc."""


class PlanFailure(DmpcError):
    """One plan failed (NaN/inf, a reward or constraint term that raised); control goes on.

    Raised inside planning, it makes that plan a failed plan: the controller keeps playing its
    buffer and counts the failure by ``kind`` and ``where`` (the term or part that failed) instead
    of stopping (see :mod:`dmpc.mpc.runtime`).
    """

    kind = "failed"

    def __init__(self, message: str, where: str = "") -> None:
        super().__init__(message)
        self.where = where


class NonFiniteError(PlanFailure):
    """A NaN/inf where a finite value is required (a reward, a projection's input, a plan)."""

    kind = "non_finite"


class TermError(PlanFailure):
    """A reward or constraint term raised an exception while a plan was made (``where``: its key)."""

    kind = "term_error"


def did_you_mean(name: str, choices: Iterable[str]) -> str:
    """Return ' (did you mean 'x'?)' for the closest choice, or '' when nothing is close."""
    close = difflib.get_close_matches(name, list(choices), n=1, cutoff=0.6)
    return f" (did you mean '{close[0]}'?)" if close else ""


def unknown(what: str, name: str, choices: Iterable[str]) -> DmpcError:
    """Build the standard 'unknown X' error that lists the valid choices."""
    choices = sorted(choices)
    return DmpcError(
        f"unknown {what} '{name}'{did_you_mean(name, choices)}; valid: {', '.join(choices) or '(none)'}"
    )


def validation_error(exc: Any, source: str = "", *, valid: Iterable[str] | None = None,
                     prefix: str = "") -> DmpcError:
    """The one-line DmpcError of a pydantic ``ValidationError``: ``source: key.path: message``.

    ``prefix`` is put before the key path (the YAML section the model validates); for an unknown key
    the message lists ``valid`` (default: the fields of the model that failed, when pydantic says).
    The count of further errors is appended, so a user fixing one knows more will follow.
    """
    errors = exc.errors()
    err = errors[0]
    loc = ".".join(str(p) for p in err["loc"])
    key = ".".join(p for p in (prefix, loc) if p)
    msg = str(err["msg"]).removeprefix("Value error, ")
    if err["type"] == "extra_forbidden":
        names = list(valid) if valid is not None else []
        msg = f"unknown key; valid: {', '.join(names)}" if names else "unknown key"
    more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
    head = f"{source}: " if source else ""
    where = f"{key}: " if key else ("" if source else "(top level): ")
    return DmpcError(f"{head}{where}{msg}{more}")
