"""Compiled inference for a denoiser: the same forward, traced or compiled, with eager as the fallback.

    fast = compiled_denoiser(model, "auto")   # a Denoiser: forward(x_k (B, L, D), k (B,)) as before

Modes (``planner.compile``):

    eager    the module itself
    trace    ``torch.jit.trace`` of the eval-mode forward, not frozen, so it shares the module's
             parameters (finetuning's in-place weight updates reach it); about 0.2 s to build
    compile  ``torch.compile`` (Inductor, static shapes); about 60 s to build per batch size here
    auto     ``trace``: on this 2-core CPU (go2_walk, 1 thread, timed interleaved in one process) a
             traced forward took 0.90x the eager time at B = 16 and 0.66x at B = 1, ``torch.compile``
             0.92x and 0.69x after a 60 s build; the traced output equals the eager one bit for bit
             (``python benchmarks/bench_compile.py``, docs/runtime.md)

The compiled forward is built on the first call (one trace, shared by the batch sizes it passes the
checks on; traced again for a size it fails), and for each input signature (batch size, dtype,
device) its first ``CHECKED_CALLS`` calls on each signature are also run eagerly and compared
(in the sampler these are two different steps k and inputs): the eager output is returned until then,
and the graph is kept only when every compared output agrees within ``TOLERANCE`` (absolute, in
normalized units). When building, running or a check fails, one line names the mode and the reason
on stderr and the module stays eager from then on. The checks also catch a trace that baked in a
branch on the input's values (a forward with value-dependent control flow should use ``eager`` or
``compile``). The eager module runs whenever gradients are enabled or the module is in training
mode (the traced graph is the eval-mode forward, and nothing here is differentiated).
"""

from __future__ import annotations

import sys
import threading
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Literal, get_args

import torch

from dmpc.diffusion.denoiser import Denoiser
from dmpc.errors import DmpcError

CompileMode = Literal["auto", "eager", "trace", "compile"]
COMPILE_MODES: tuple[str, ...] = get_args(CompileMode)
AUTO: str = "trace"  # what "auto" means: the fastest to run and to build, measured on the CPU (see above)
TOLERANCE = 1e-5
CHECKED_CALLS = 2  # calls per signature also run eagerly and compared before the graph is trusted
# Rows per forward call on the CPU: at B = 2048 (E = 128 envs x 16 candidates) the go2_walk forward ran in
# 573 ms in one call and 306 / 310 / 351 ms in chunks of 64 / 128 / 256 rows (activations that stay in cache).
CPU_CHUNK = 128

Forward = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
Signature = tuple[int, torch.dtype, torch.device]


_recording = threading.local()  # .on: this thread is recording its callers' operations (see recording())


@contextmanager
def recording() -> Iterator[None]:
    """Within it, on this thread, every CompiledDenoiser runs its eager module (in the same CPU chunks) instead
    of its graph, so that a caller recording its own operations (:mod:`dmpc.recorded_plan`) sees the forward's."""
    before = getattr(_recording, "on", False)
    _recording.on = True
    try:
        yield
    finally:
        _recording.on = before


def resolve_mode(mode: str) -> str:
    """The mechanism a mode stands for ("auto" -> :data:`AUTO`); DmpcError listing the modes otherwise."""
    if mode not in COMPILE_MODES:
        raise DmpcError(f"planner.compile must be one of {', '.join(COMPILE_MODES)}, got {mode!r}")
    return AUTO if mode == "auto" else mode


class CompiledDenoiser(Denoiser):
    """A denoiser whose eval-mode, no-grad forward runs through a traced or compiled graph.

    ``eager`` is the wrapped module (its parameters are this module's); ``mode`` the mechanism in
    use ("trace" or "compile"), set to "eager" after a failure (``failure`` then says why).
    """

    def __init__(self, model: Denoiser, mode: str) -> None:
        super().__init__(model.length, model.dim)
        resolved = resolve_mode(mode)
        if resolved == "eager":
            raise DmpcError("CompiledDenoiser needs mode 'trace' or 'compile' (use the module itself for eager)")
        self.eager = model
        self.mode = resolved
        self.failure: str | None = None
        self._graphs: dict[Signature, Forward] = {}
        self._checks_left: dict[Signature, int] = {}
        self._compiled: Forward | None = None

    def forward(self, x_k: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        """(B, L, D), (B,) -> (B, L, D) x0 prediction; the compiled graph when it applies, else eager.

        On the CPU a batch larger than ``CPU_CHUNK`` rows runs in chunks of that many rows (their
        activations stay in cache; the rows are independent, so the output is the same).
        """
        if self.mode == "eager" or torch.is_grad_enabled() or self.eager.training:
            return self.eager(x_k, k)
        self.check_input(x_k, k)
        run = self.eager if getattr(_recording, "on", False) else self._forward  # the same operators, bit for bit
        B = x_k.shape[0]
        if x_k.device.type == "cpu" and B > CPU_CHUNK:
            out = torch.empty_like(x_k)
            for i in range(0, B, CPU_CHUNK):
                out[i:i + CPU_CHUNK] = run(x_k[i:i + CPU_CHUNK], k[i:i + CPU_CHUNK])
            return out
        return run(x_k, k)

    def _forward(self, x_k: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        sig = (int(x_k.shape[0]), x_k.dtype, x_k.device)
        graph = self._graphs.get(sig)
        if graph is not None and self._checks_left.get(sig, 0) == 0:
            return graph(x_k, k)
        return self._checked_call(sig, graph, x_k, k)

    def _checked_call(self, sig: Signature, graph: Forward | None, x_k: torch.Tensor,
                      k: torch.Tensor) -> torch.Tensor:
        """Build the graph for ``sig`` if needed, run it and eager, compare; fall back on any failure."""
        ref = self.eager(x_k, k)
        try:
            if graph is None:
                graph = self._build(x_k, k)
                try:
                    self._check(graph, x_k, k, ref)
                except Exception:
                    if graph is not self._compiled or self.mode != "trace" or len(self._graphs) == 0:
                        raise
                    graph = self._build(x_k, k, fresh=True)  # the shared trace does not fit this batch size
                    self._check(graph, x_k, k, ref)
                self._graphs[sig], self._checks_left[sig] = graph, CHECKED_CALLS
            else:
                self._check(graph, x_k, k, ref)
        except Exception as exc:  # noqa: BLE001 - any failure of the compiled path means eager, with a notice
            lines = str(exc).strip().splitlines()
            self.fall_back(f"{type(exc).__name__}: {lines[0] if lines else ''} (batch {sig[0]}, {sig[1]}, {sig[2]})")
            return ref
        self._checks_left[sig] -= 1
        return ref

    @staticmethod
    def _check(graph: Forward, x_k: torch.Tensor, k: torch.Tensor, ref: torch.Tensor) -> None:
        """Raise unless ``graph(x_k, k)`` matches the eager output ``ref`` within TOLERANCE."""
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            out = graph(x_k, k)
        if out.shape != ref.shape:
            raise DmpcError(f"output shape {tuple(out.shape)}, eager {tuple(ref.shape)}")
        err = float((out - ref).abs().max()) if ref.numel() else 0.0
        if not err <= TOLERANCE:  # also catches NaN
            raise DmpcError(f"output differs from eager by {err:.1e} (tolerance {TOLERANCE:.0e})")

    def _build(self, x_k: torch.Tensor, k: torch.Tensor, fresh: bool = False) -> Forward:
        """The graph for x_k's signature: one trace (or one torch.compile) shared by every batch size that
        it passes the checks on (a trace records the batch size symbolically); ``fresh``: trace anew."""
        with warnings.catch_warnings():  # the tracer's shape warnings and torch.jit's deprecation notice
            warnings.simplefilter("ignore")
            if self._compiled is None or fresh:
                if self.mode == "trace":
                    graph: Forward = torch.jit.trace(self.eager, (x_k, k), check_trace=False)
                else:
                    graph = torch.compile(self.eager, dynamic=False)  # type: ignore[assignment]
                if fresh:
                    return graph
                self._compiled = graph
            return self._compiled

    def prepare(self, batch_sizes: tuple[int, ...], device: torch.device, dtype: torch.dtype) -> None:
        """Build and check the graphs for these batch sizes now (on seeded noise at steps 1, 2, ...), so
        that the first plans do not pay for it; other sizes are still built on first use."""
        g = torch.Generator(device=device).manual_seed(0)
        with torch.no_grad():
            for batch in dict.fromkeys(batch_sizes):
                for i in range(CHECKED_CALLS):
                    if self.mode == "eager":
                        return
                    x = torch.randn((batch, self.length, self.dim), generator=g, device=device, dtype=dtype)
                    self(x, torch.full((batch,), i + 1, dtype=torch.long, device=device))

    def fall_back(self, reason: str) -> None:
        """Use the eager forward from now on, with a one-line notice on stderr."""
        print(f"dmpc: planner.compile={self.mode} failed, using the eager forward: {reason}", file=sys.stderr,
              flush=True)
        self.failure = reason
        self.mode = "eager"
        self._graphs.clear()
        self._checks_left.clear()
        self._compiled = None


def compiled_denoiser(model: Denoiser, mode: str) -> Denoiser:
    """``model`` itself for "eager", else a :class:`CompiledDenoiser` around it (built on first use)."""
    return model if resolve_mode(mode) == "eager" else CompiledDenoiser(model, mode)
