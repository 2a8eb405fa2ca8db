"""Timing helpers for the benchmarks: one call's wall clock (synchronized on CUDA), the GEMM rate, model FLOPs."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch


def timed_ms(fn: Callable[..., Any], *args: Any, device: torch.device, **kwargs: Any) -> float:
    """Milliseconds of ``fn(*args, **kwargs)`` on ``device``: the device drained before and after the call."""
    sync(device)
    t = time.perf_counter()
    fn(*args, **kwargs)
    sync(device)
    return (time.perf_counter() - t) * 1e3


def sync(device: torch.device) -> None:
    """Wait for the device's queued work (a no-op on the CPU)."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


GEMM_N = 256


def gemm_gflops(device: torch.device, repeats: int = 200) -> float:
    """This machine's float32 GEMM rate now: one GEMM_N^3 matmul, median of ``repeats``; GFLOP/s."""
    a = torch.randn(GEMM_N, GEMM_N, device=device)
    b = torch.randn(GEMM_N, GEMM_N, device=device)
    times = []
    for i in range(repeats + 10):
        sync(device)
        t = time.perf_counter()
        a @ b
        sync(device)
        if i >= 10:
            times.append(time.perf_counter() - t)
    return 2 * GEMM_N**3 / float(np.median(times)) / 1e9


def forward_flops(model: torch.nn.Module, batch: int, length: int, dim: int, device: torch.device) -> int:
    """FLOPs of one model forward at ``batch`` (torch's FlopCounterMode: matmuls, convolutions, attention)."""
    from torch.utils.flop_counter import FlopCounterMode

    eager = getattr(model, "eager", model)
    x = torch.randn(batch, length, dim, device=device)
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        eager(x, torch.ones(batch, dtype=torch.long, device=device))
    return int(counter.get_total_flops())
