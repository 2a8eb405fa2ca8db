"""Replaying hot projection programmes as traces: the fast paths' shared speed-up (the chain DP, the polytope QP).

A programme with no branch on values (the same operators whatever the numbers) is run eagerly until an
argument signature (its name, and the arguments' shapes, dtypes and devices) has come :data:`HOT_CALLS`
times, as the sampler's every-step projection does; from then on a ``torch.jit.trace`` of it runs: the
same operators without Python between them, the same output bit for bit. One-off shapes stay eager, and
at most :data:`MAX_TRACES` signatures are kept.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import torch

HOT_CALLS = 3  # calls with one argument signature before the programme is traced for it
MAX_TRACES = 64  # traced signatures kept (beyond: eager)
_seen: dict[tuple[object, ...], int] = {}
_traces: dict[tuple[object, ...], Callable[..., Any]] = {}


def replay(fn: Callable[..., Any], *args: torch.Tensor) -> Any:
    """``fn(*args)``, through a trace of ``fn`` once the arguments' signature is hot (see the module docstring).

    ``fn.__name__`` is part of the signature: two programmes must not share a name."""
    key = (fn.__name__,) + tuple((tuple(a.shape), a.dtype, a.device) for a in args)
    graph = _traces.get(key)
    if graph is not None:
        return graph(*args)
    _seen[key] = n = _seen.get(key, 0) + 1
    if n < HOT_CALLS or len(_traces) >= MAX_TRACES or torch.is_grad_enabled() and any(a.requires_grad for a in args):
        return fn(*args)
    with warnings.catch_warnings():  # the tracer's notes on Python ints taken from shapes
        warnings.simplefilter("ignore")
        graph = torch.jit.trace(fn, args, check_trace=False)
    _traces[key] = graph
    return graph(*args)
