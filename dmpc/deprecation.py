"""Renamed keywords: for one release a public function still takes the old name, with a warning."""

from __future__ import annotations

import functools
import inspect
import warnings
from collections.abc import Callable
from typing import ParamSpec, TypeVar

P = ParamSpec("P")
R = TypeVar("R")


def renamed_keyword(old: str, new: str, meaning: str) -> Callable[[Callable[P, R]], Callable[P, R]]:
    """Decorator: the function also takes ``old=`` for its parameter ``new``, for one release.

    Such a call warns (DeprecationWarning) to use ``new=`` and says what it means (``meaning``); a call
    that passes both (``new`` by keyword or by position) is a TypeError. The signature is the new one.
    """

    def wrap(fn: Callable[P, R]) -> Callable[P, R]:
        sig = inspect.signature(fn)
        where = f"{fn.__qualname__}()"

        @functools.wraps(fn)
        def call(*args: P.args, **kwargs: P.kwargs) -> R:
            if old in kwargs:
                if new in kwargs or new in sig.bind_partial(*args).arguments:
                    raise TypeError(f"{where} got both {new}= and its deprecated name {old}=; pass {new}= only "
                                    f"({meaning})")
                warnings.warn(f"{where}: the keyword {old}= is deprecated and will be removed in the next release; "
                              f"use {new}= ({meaning})", DeprecationWarning, stacklevel=2)
                kwargs[new] = kwargs.pop(old)
            return fn(*args, **kwargs)

        return call

    return wrap


def length_was_horizon(fn: Callable[P, R]) -> Callable[P, R]:
    """``length=`` of the window functions (``Dataset.windows`` and its kin, point-mass ``make_windows``)
    was ``horizon=`` until it became clear it counts rows, L = H + 1, while ``horizon`` means H elsewhere."""
    return renamed_keyword("horizon", "length", "the rows of each window: L = H + 1 for a planning horizon H")(fn)
