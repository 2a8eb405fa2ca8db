"""Wall-clock timing of one call for the benchmarks, synchronized on CUDA (asynchronous kernels finish first)."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import torch


def timed_ms(fn: Callable[..., Any], *args: Any, device: torch.device, **kwargs: Any) -> float:
    """Milliseconds of ``fn(*args, **kwargs)`` on ``device``: the device drained before and after the call."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    t = time.perf_counter()
    fn(*args, **kwargs)
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return (time.perf_counter() - t) * 1e3
