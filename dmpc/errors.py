"""User-facing errors: the CLI prints them on one line and exits with code 2."""

from __future__ import annotations

import difflib
from collections.abc import Iterable


class DmpcError(Exception):
    """A problem with the user's input (task, file, name, value); never a bug in dmpc."""


class NonFiniteError(DmpcError):
    """A NaN/inf where a finite value is required (a reward, a projection's input, a plan).

    Raised inside planning, it makes that plan a failed plan: the controller keeps playing its
    buffer and counts the failure instead of stopping (see :mod:`dmpc.mpc.runtime`).
    """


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
