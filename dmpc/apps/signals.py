"""Stopping long runs cleanly: Ctrl-C or SIGTERM asks the loop to stop at its next safe point.

    with StopFlag() as stop:
        while working:
            if stop():            # the signal arrived: save, then stop
                save(); raise KeyboardInterrupt
            one_step()

A second Ctrl-C raises :class:`KeyboardInterrupt` at once. Outside the main thread (where signal
handlers cannot be set) the flag simply never turns true.
"""

from __future__ import annotations

import signal
import threading
from typing import Any


class StopFlag:
    """SIGINT/SIGTERM -> request a stop; a second SIGINT raises KeyboardInterrupt at once."""

    def __init__(self) -> None:
        self.requested = False
        self.signal: int | None = None
        self._old: dict[int, Any] = {}

    def __call__(self) -> bool:
        return self.requested

    def _handle(self, signum: int, frame: Any) -> None:
        if self.requested and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.requested, self.signal = True, signum

    def __enter__(self) -> StopFlag:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)
