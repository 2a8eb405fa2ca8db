"""The gradients guidance follows: each guidance part of a reward, differentiated by the trajectory.

    grad = RewardGradient(layout, dt, trace=True)
    for share, g in grad(reward, tau):   # tau (B, L, D) physical, no grad needed
        ...                              # g (B, L, D): d part / d tau, share = |w_i| / sum_j |w_j|

A *part* is what the sampler normalizes on its own (``guidance_norm``): with ``per_term`` and a
reward that reports ``terms`` and ``weights``, every weighted term w_i R_i with w_i != 0 that depends
on the trajectory; otherwise the total. ``share`` is |w_i| / sum_j |w_j| over the terms with w_j != 0
(1 for the total); a part whose value does not reach the trajectory is left out.

Two paths, the same numbers:

    autograd  one reward evaluation and one ``torch.autograd.grad`` per part, every call (also the
              paper mode's gradient of the total, which tells the reward the noise level k)
    trace     the reward's forward and backward recorded once (``make_fx`` of ``torch.func.vjp``,
              then ``torch.jit.trace``) and replayed: no Python and no autograd engine between the
              ~60 operators. On the Go2 walk reward at B = 16 on one CPU thread 0.12 ms against
              0.33 ms (0.37x), for six gradients per warm plan (``python benchmarks/bench_reward_gradient.py``)

A graph is recorded per (reward, batch size, dtype, device, weights): a weight schedule records one per
distinct set of weights. Its first ``CHECKED_CALLS`` calls also run autograd and must agree within
``TOLERANCE`` (relative to 1 + max |autograd|); autograd's answer is returned until then. When a
reward cannot be recorded (a Python branch on a tensor's value, ``.item()``, an operator whose
arguments TorchScript cannot hold: the convolution backward of the shipped neural reward models) or a
check fails, one line on stderr says why and this object stays on autograd.
The recorded graph has no NaN check of its own: a non-finite gradient still fails the plan (the
sampler checks every direction), and the ranking's evaluation names the term.
"""

from __future__ import annotations

import sys
import warnings
from collections.abc import Callable
from typing import Any

import torch

from dmpc.errors import DmpcError
from dmpc.layout import Layout, Trajectory

TOLERANCE = 1e-5  # relative to 1 + max |reference|; also the recorded plan's (dmpc.recorded_plan)
CHECKED_CALLS = 2  # calls per signature also run the reference path and compared; also the recorded plan's
Parts = list[tuple[float, torch.Tensor]]
Key = tuple[Any, ...]
RewardFn = Callable[[Trajectory], Any]
Entry = tuple[list[str | None], list[float], Callable[..., torch.Tensor]]  # part names, shares, graph


def record_graph(fn: Callable[..., Any], inputs: tuple[torch.Tensor, ...]) -> Callable[..., Any]:
    """``fn`` recorded on ``inputs``: ``make_fx`` on fake tensors (a Python branch on a tensor's value fails
    here instead of being baked in), then ``torch.jit.trace`` of that graph, replayed without Python
    (:class:`Replay`)."""
    from torch.fx.experimental.proxy_tensor import make_fx

    with warnings.catch_warnings():  # the tracers' shape warnings and torch.jit's deprecation notice
        warnings.simplefilter("ignore")
        graph_module = make_fx(fn, tracing_mode="fake", _allow_non_fake_inputs=True)(*inputs)
        with torch.jit.optimized_execution(False):
            return Replay(torch.jit.trace(graph_module, inputs, check_trace=False))


class Replay:
    """A recorded TorchScript graph, run with TorchScript's graph optimizations off.

    The profiling executor rewrites a graph after its first runs, and its rewrites change the float
    rounding: a whole Go2 plan of tasks/energy.yaml came out 2.6e-5 (one env) to 1.2e-4 (four envs)
    from the eager plan, which failed the recorded plan's check, so that task always planned eagerly.
    Without them the graph runs the recorded operators as they are: the eager numbers bit for bit, at
    the same speed (that plan 14.2 ms against 14.4 ms optimized, eager 17.6 ms). The setting is
    consulted when a graph runs (per thread), hence on every call."""

    def __init__(self, graph: Callable[..., Any]) -> None:
        self.graph = graph

    def __call__(self, *args: torch.Tensor) -> Any:
        with torch.jit.optimized_execution(False):
            return self.graph(*args)


def failure_reason(exc: BaseException) -> str:
    """One line for a notice: the exception's type and first line (without torch.jit's bug-report plea)."""
    lines = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {lines[0].replace(' File a bug report.', '') if lines else ''}"


class RewardGradient:
    """d part / d tau for every guidance part of ``reward`` (see the module docstring)."""

    def __init__(self, layout: Layout, dt: float, *, trace: bool = False) -> None:
        self.layout = layout
        self.dt = float(dt)
        self.trace = bool(trace)
        self.failure: str | None = None
        self._graphs: dict[Key, Entry] = {}
        self._checks_left: dict[Key, int] = {}

    # -- the parts --------------------------------------------------------------------------------
    @staticmethod
    def _weights(out: Any, per_term: bool) -> dict[str, float] | None:
        weights = getattr(out, "weights", None)
        if per_term and isinstance(weights, dict) and getattr(out, "terms", None):
            return {n: float(w) for n, w in weights.items() if w != 0.0 and n in out.terms}
        return None

    def _values(self, reward: RewardFn, tau: torch.Tensor, per_term: bool, names: list[str | None] | None = None,
                k: torch.Tensor | None = None) -> tuple[list[str | None], list[float], list[torch.Tensor]]:
        """(names, shares, values (B,)) of the parts at ``tau`` (noise level ``k``); the names fixed when given.

        A reward with ``active()`` (a composite) is evaluated on its nonzero-weight terms only: a weight-0
        term adds nothing to any part, and a neural one would cost a model forward per call."""
        active = getattr(reward, "active", None)
        out = (active() if callable(active) else reward)(Trajectory(tau, self.layout, self.dt, k))
        weights = self._weights(out, per_term)
        if weights is None:
            return [None], [1.0], [out.total]
        total = sum(abs(w) for w in weights.values())
        names = list(weights) if names is None else names
        return names, [abs(weights[n]) / total for n in names], [weights[n] * out.terms[n] for n in names]  # type: ignore[index]

    def autograd(self, reward: RewardFn, tau: torch.Tensor, per_term: bool = True,
                 k: torch.Tensor | None = None) -> Parts:
        """The parts' gradients by autograd (the reference path). ``k`` (B,): the noise level the reward
        is told (``Trajectory.k``; the paper's update guides noisy trajectories), None for a clean estimate."""
        with torch.enable_grad():
            leaf = tau.detach().requires_grad_(True)
            _, shares, values = self._values(reward, leaf, per_term, k=k)
            live = [(s, v) for s, v in zip(shares, values, strict=True) if v.requires_grad]
            if not live:
                raise DmpcError("guidance is on but the reward does not depend differentiably on the trajectory")
            parts: Parts = []
            for i, (s, v) in enumerate(live):
                (g,) = torch.autograd.grad(v.sum(), leaf, retain_graph=i + 1 < len(live), allow_unused=True)
                if g is not None:
                    parts.append((s, g))
        return parts

    # -- the recorded path ------------------------------------------------------------------------
    @staticmethod
    def _key(reward: RewardFn, tau: torch.Tensor, per_term: bool) -> Key:
        weights = getattr(reward, "weights", None)
        w = tuple(sorted(weights.items())) if isinstance(weights, dict) else None
        return (id(reward), tuple(tau.shape), tau.dtype, tau.device, per_term, w)

    def __call__(self, reward: RewardFn, tau: torch.Tensor, per_term: bool = True) -> Parts:
        """[(share, d part / d tau (B, L, D))] at ``tau`` (B, L, D) physical; ``per_term``: one part per term."""
        if not self.trace:
            return self.autograd(reward, tau, per_term)
        key = self._key(reward, tau, per_term)
        entry = self._graphs.get(key)
        if entry is not None and self._checks_left[key] == 0:
            _, shares, graph = entry
            return list(zip(shares, graph(tau.detach()).unbind(0), strict=True))
        ref = self.autograd(reward, tau, per_term)
        try:
            if entry is None:
                entry = self._record(reward, tau, per_term)
                self._graphs[key], self._checks_left[key] = entry, CHECKED_CALLS
            self._check(entry, tau, ref)
        except Exception as exc:  # noqa: BLE001 - any failure to record or to agree means autograd, with a notice
            self.fall_back(failure_reason(exc))
            return ref
        self._checks_left[key] -= 1
        return ref

    def _record(self, reward: RewardFn, tau: torch.Tensor, per_term: bool) -> Entry:
        with torch.enable_grad():
            names, shares, values = self._values(reward, tau.detach().requires_grad_(True), per_term)
        keep = [i for i, v in enumerate(values) if v.requires_grad]
        names, shares = [names[i] for i in keep], [shares[i] for i in keep]
        if not names:
            raise DmpcError("the reward does not depend differentiably on the trajectory")

        def sums(t: torch.Tensor) -> torch.Tensor:
            return torch.stack([v.sum() for v in self._values(reward, t, per_term, names)[2]])

        def grads(t: torch.Tensor) -> torch.Tensor:  # (P, B, L, D)
            out, pull = torch.func.vjp(sums, t)
            eye = torch.eye(out.shape[0], dtype=out.dtype, device=out.device)
            return torch.stack([pull(eye[i])[0] for i in range(out.shape[0])])

        check = getattr(reward, "check_finite", None)
        try:
            if check is not None:
                reward.check_finite = False  # type: ignore[attr-defined]  # a host sync, not recordable
            graph = record_graph(grads, (tau.detach(),))
        finally:
            if check is not None:
                reward.check_finite = check  # type: ignore[attr-defined]
        return names, shares, graph

    @staticmethod
    def _check(entry: Entry, tau: torch.Tensor, ref: Parts) -> None:
        _, shares, graph = entry
        out = graph(tau.detach())
        if out.shape[0] != len(ref) or [s for s, _ in ref] != shares:
            raise DmpcError(f"recorded {out.shape[0]} part(s), autograd gives {len(ref)}")
        for g, (_, r) in zip(out.unbind(0), ref, strict=True):
            err = float((g - r).abs().max()) if r.numel() else 0.0
            if not err <= TOLERANCE * (1.0 + float(r.abs().max())):  # also catches NaN
                raise DmpcError(f"recorded gradient differs from autograd by {err:.1e}")

    def fall_back(self, reason: str) -> None:
        """Use autograd from now on, with a one-line notice on stderr."""
        print(f"dmpc: could not record the reward gradient, using autograd: {reason}", file=sys.stderr, flush=True)
        self.failure = reason
        self.trace = False
        self._graphs.clear()
        self._checks_left.clear()
