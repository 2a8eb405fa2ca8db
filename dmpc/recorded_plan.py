"""A whole plan recorded as one graph and replayed: the sampler's operators without Python between them.

    recorder = PlanRecorder()
    outputs = recorder.run(key, traced, eager, inputs)   # eager(*inputs), from the graph once it is checked

:class:`~dmpc.sampler.DiffusionSampler` with a recorder (``planner.compile`` other than ``eager``)
records each kind of plan it makes -- cold, or warm-started with its prior tail -- once per
signature (batch, steps, dtype, device, reward weights, guidance settings): the whole Algorithm 1
loop of ``DiffusionSampler._denoise`` (the model's forwards, the guidance gradients with their
backward passes, the scheduler steps, the projection, the re-imposed initial state and the ranking's
reward) is recorded as the reward gradient is (:func:`dmpc.rewards.gradient.record_graph`: ``make_fx``
on fake tensors, then ``torch.jit.trace``), with the same checks, then replayed. The plan's random
numbers are drawn before it, in the order the eager loop uses them, and are inputs of the graph, so
a replayed plan is the eager plan bit for bit (the tests check plans and closed-loop runs). The graph
holds the model's parameters, not copies: in-place updates (finetuning) reach it.

Why: a warm config-E plan on the Go2 is about 1,600 small operators, and on a CPU the interpreter and
the dispatcher between them cost about a quarter of the plan (docs/runtime.md, "The recorded plan").

Which: plans of at most :data:`MAX_ROWS` rows (E x N). ``torch.jit.trace`` keeps every intermediate
tensor of the run it records alive until it ends: about 4.7 MB per row for the Go2's 10-step cold
plan (0.3 GB at 64 rows, 0.6 GB at 128, 14 GB at 2,048), while the gain shrinks as the batch grows
(a warm plan 0.80x at 16 rows, 0.90x at 128 to 512); the real-time planner (one env, N = 16) is
what it is for.

When: a signature is recorded at its :data:`RECORD_AFTER`-th plan (recording the Go2's warm plan takes
about 1.2 s, the 10-step cold plan about 3.6 s, so a short run or a one-off plan stays eager);
``DiffusionSampler.prepare_plans`` records ahead of a run (the realtime clock does, so that recording
never costs a deadline).

What is recorded: the projection must be :attr:`~dmpc.constraints.base.ConstraintSet.recordable` (boxes
as their clamps, every other built-in set as one opaque operator that calls its projection at replay
time, :mod:`dmpc.constraints.opaque`), and the reward's operators must be traceable (a term
that branches on a tensor's value or whose backward TorchScript cannot hold -- the shipped neural
reward models' convolutions -- is not). The first :data:`CHECKED_CALLS` plans of each signature also
run eagerly and must agree within :data:`TOLERANCE` (the eager outputs are returned until then);
any failure to record or to agree prints one line on stderr, and every plan is eager from then on.
A replayed plan has no host-side checks inside it: the sampler reads its NaN flags afterwards and
plans again eagerly when one is set, so a failing plan raises the eager plan's own error.
"""

from __future__ import annotations

import sys
import time
import warnings
from collections.abc import Callable, Hashable

import torch

from dmpc.errors import DmpcError
from dmpc.rewards.gradient import CHECKED_CALLS, TOLERANCE, failure_reason, record_graph

__all__ = ["CHECKED_CALLS", "MAX_ROWS", "RECORD_AFTER", "TOLERANCE", "PlanRecorder"]
RECORD_AFTER = 3  # plans of a signature run eagerly before it is recorded (1: record on first use)
MAX_ROWS = 64  # plans of more rows (E x N) stay eager: recording keeps every intermediate tensor alive
Outputs = tuple[torch.Tensor, ...]
Plan = Callable[..., Outputs]


class PlanRecorder:
    """Graphs of whole plans by signature (see the module docstring)."""

    def __init__(self) -> None:
        self.failure: str | None = None
        self.last_overhead_s = 0.0  # what the last run() spent recording and checking, beyond the eager plan
        self._graphs: dict[Hashable, Plan] = {}
        self._checks_left: dict[Hashable, int] = {}
        self._uses: dict[Hashable, int] = {}

    @property
    def graphs(self) -> int:
        """How many signatures have a recorded graph."""
        return len(self._graphs)

    def run(self, key: Hashable, traced: Plan, eager: Plan, inputs: tuple[torch.Tensor, ...],
            record_after: int = RECORD_AFTER) -> Outputs:
        """``eager(*inputs)``: from the recorded graph of ``traced`` once checked for ``key``, else eagerly.

        ``traced`` computes what ``eager`` does with operators make_fx can record (no host sync); both
        return a tuple of tensors. ``key`` is recorded at its ``record_after``-th call. An exception
        raised by ``eager`` propagates (it is the plan's error)."""
        self.last_overhead_s = 0.0
        graph = None if self.failure is not None else self._graphs.get(key)
        if graph is not None and self._checks_left[key] == 0:
            return graph(*inputs)
        ref = eager(*inputs)
        uses = self._uses[key] = self._uses.get(key, 0) + 1
        if self.failure is not None or uses < record_after or not all(_finite(t) for t in ref):
            return ref  # not yet hot, or a failed plan (which checks nothing)
        start = time.perf_counter()
        try:
            if graph is None:
                graph = record_graph(traced, inputs)
                self._graphs[key], self._checks_left[key] = graph, CHECKED_CALLS
            self._check(graph, inputs, ref)
        except Exception as exc:  # noqa: BLE001 - any failure to record or to agree means eager, with a notice
            self.fall_back(failure_reason(exc))
            return ref
        finally:
            self.last_overhead_s = time.perf_counter() - start
        self._checks_left[key] -= 1
        return ref

    @staticmethod
    def _check(graph: Plan, inputs: tuple[torch.Tensor, ...], ref: Outputs) -> None:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            out = graph(*inputs)
        if len(out) != len(ref):
            raise DmpcError(f"recorded plan returns {len(out)} tensors, eager {len(ref)}")
        for o, r in zip(out, ref, strict=True):
            if o.shape != r.shape or o.dtype != r.dtype:
                raise DmpcError(f"recorded plan output {tuple(o.shape)} {o.dtype}, eager {tuple(r.shape)} {r.dtype}")
            if r.dtype == torch.bool or not r.dtype.is_floating_point:
                if not torch.equal(o, r):
                    raise DmpcError("recorded plan's flags differ from eager")
                continue
            err = float((o - r).abs().max()) if r.numel() else 0.0
            if not err <= TOLERANCE * (1.0 + float(r.abs().max())):  # also catches NaN
                raise DmpcError(f"recorded plan differs from eager by {err:.1e}")

    def fall_back(self, reason: str) -> None:
        """Plan eagerly from now on, with a one-line notice on stderr."""
        print(f"dmpc: could not record the plan as one graph, planning operator by operator: {reason}",
              file=sys.stderr, flush=True)
        self.failure = reason
        self._graphs.clear()
        self._checks_left.clear()
        self._uses.clear()


def _finite(t: torch.Tensor) -> bool:
    if t.dtype == torch.bool:
        return bool(t.all())
    return not t.dtype.is_floating_point or bool(torch.isfinite(t).all())
