"""A base for objects that hold a resource until ``close()``: ``with Thing(...) as t:`` closes ``t`` on the way out."""

from __future__ import annotations

from typing import TypeVar

_C = TypeVar("_C", bound="Closeable")


class Closeable:
    """Context-manager protocol over :meth:`close` (which subclasses define and keep safe to call twice)."""

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self: _C) -> _C:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
