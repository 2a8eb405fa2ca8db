"""The live terminal view of `dmpc run`: progress, reward terms and plan latency, refreshed a few times a second."""

from __future__ import annotations

import time
from typing import Any

from rich.console import Group
from rich.live import Live
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table


class LiveView:
    """Context manager; ``update(tick_info)`` is the closed loop's per-tick callback."""

    def __init__(self, task: str, episodes: int, refresh_s: float = 0.25) -> None:
        self.progress = Progress(TextColumn("[bold]{task.description}"), BarColumn(),
                                 TextColumn("{task.completed}/{task.total} steps"), TimeRemainingColumn())
        self.bar = self.progress.add_task(f"{task}: episode 1/{episodes}", total=1)
        self.episodes = episodes
        self.refresh_s = refresh_s
        self._last = 0.0
        self._table = Table()
        self.live = Live(Group(self.progress, self._table), refresh_per_second=4, transient=True)

    def __enter__(self) -> LiveView:
        self.live.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        self.live.__exit__(None, None, None)

    def update(self, info: dict[str, Any]) -> None:
        now = time.perf_counter()
        if now - self._last < self.refresh_s and info["step"] + 1 < info["steps"]:
            return
        self._last = now
        self.progress.update(self.bar, total=info["steps"], completed=info["step"] + 1,
                             description=f"episode {info['episode'] + 1}/{self.episodes}")
        stats = info["stats"]
        table = Table(show_header=True, header_style="bold")
        table.add_column("measure")
        table.add_column("value", justify="right")
        table.add_row("envs alive", str(info["alive"]))
        table.add_row("plans (cold)", f"{stats.get('plans', 0)} ({stats.get('cold_plans', 0)})")
        table.add_row("plan latency p50 / p99 ms",
                      f"{stats.get('latency_p50_ms', 0.0):.1f} / {stats.get('latency_p99_ms', 0.0):.1f}")
        for name, value in info["terms"].items():
            table.add_row(f"reward {name}", f"{value:.4g}")
        self.live.update(Group(self.progress, table))
