"""The one progress display of every long-running app (collect, train, train-reward, finetune).

    with ProgressView(enabled=True) as view:
        bar = view.add("train", total=20_000, completed=0)
        view.update(bar, completed=step, info="loss 0.0421  val 0.0389")

A disabled view does nothing (for tests, pipes and workers); updates are rate-limited to 10 per
second except the last, so a fast loop does not spend its time redrawing.
"""

from __future__ import annotations

import math
import time
from typing import Any

_SPARK = "▁▂▃▄▅▆▇█"


class ProgressView:
    """Rich progress bars: description, bar, done/total, a free ``info`` text, elapsed, remaining."""

    def __init__(self, enabled: bool = True) -> None:
        self.enabled = bool(enabled)
        self._last: dict[int, float] = {}
        self._totals: dict[int, float] = {}
        self.progress: Any = None
        if self.enabled:
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )

            self.progress = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                                     TextColumn("{task.fields[info]}"), TimeElapsedColumn(), TimeRemainingColumn())

    def __enter__(self) -> ProgressView:
        if self.progress is not None:
            self.progress.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        if self.progress is not None:
            self.progress.__exit__(*exc)

    def add(self, description: str, total: float, completed: float = 0, info: str = "") -> int:
        """A new bar; returns its id (0 when disabled)."""
        if self.progress is None:
            return 0
        task = int(self.progress.add_task(description, total=total, completed=completed, info=info))
        self._totals[task] = total
        return task

    def update(self, task: int, *, completed: float | None = None, advance: float | None = None,
               info: str | None = None, force: bool = False) -> None:
        """Move bar ``task``; text-only or sub-0.1 s updates are dropped unless ``force`` or at the end."""
        if self.progress is None:
            return
        now = time.monotonic()
        final = completed is not None and completed >= self._totals.get(task, math.inf)
        if not (force or final or info is not None or now - self._last.get(task, 0.0) > 0.1):
            return
        self._last[task] = now
        fields = {} if info is None else {"info": info}
        self.progress.update(task, completed=completed, advance=advance, **fields)

    def reset(self, task: int, *, total: float, description: str) -> None:
        """Restart bar ``task`` at 0 of ``total`` under a new description (a new phase)."""
        if self.progress is not None:
            self._totals[task] = total
            self.progress.reset(task, total=total, description=description, info="")

    def print(self, text: str) -> None:
        """A line above the bars (or nothing when disabled)."""
        if self.progress is not None:
            self.progress.console.print(text)


def sparkline(values: list[float | None]) -> str:
    """A one-line unicode curve of ``values`` (None or non-finite shown as a space)."""
    vals = [v for v in values if v is not None and math.isfinite(v)]
    if not vals:
        return ""
    lo, hi = min(vals), max(vals)
    out = []
    for v in values:
        if v is None or not math.isfinite(v):
            out.append(" ")
        else:
            out.append(_SPARK[int(round((v - lo) / (hi - lo) * (len(_SPARK) - 1))) if hi > lo else 3])
    return "".join(out)
