"""Closeable: ``with`` closes the object once on the way out, also when the block raises."""

from __future__ import annotations

import pytest

from dmpc.closeable import Closeable
from dmpc.io.dataset import DatasetWriter
from dmpc.mpc.runtime import MPCController


class Counted(Closeable):
    def __init__(self) -> None:
        self.closed = 0

    def close(self) -> None:
        self.closed += 1


def test_with_returns_the_object_and_closes_it() -> None:
    with Counted() as c:
        assert isinstance(c, Counted) and c.closed == 0
    assert c.closed == 1


def test_with_closes_when_the_block_raises() -> None:
    c = Counted()
    with pytest.raises(RuntimeError), c:
        raise RuntimeError("boom")
    assert c.closed == 1


def test_resource_holders_are_closeable() -> None:
    assert issubclass(DatasetWriter, Closeable) and issubclass(MPCController, Closeable)
