"""Data-parallel training under ``torchrun``: one process per device, exactly the single-process run.

    torchrun --standalone --nproc_per_node=2 -m dmpc train --dataset D --out OUT --batch-size 256

``dmpc train``, ``dmpc train-reward`` and the update step of ``dmpc finetune`` read torchrun's
environment (``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``, ``MASTER_ADDR``/``MASTER_PORT``); without it
(or with ``WORLD_SIZE=1``) they run as one plain process and nothing here does anything.

The contract, W processes and a global batch of B windows (``batch_size`` keeps meaning the whole
minibatch; B must be divisible by W):

1. every rank holds the whole dataset and draws the SAME global minibatch from the same seeded
   generator, in the same order as one process does: window indices (B,), diffusion steps k (B,),
   noise (B, L, D);
2. rank r computes the loss and its gradient on its shard only, rows ``[r B/W, (r+1) B/W)``
   (:meth:`Dist.shard`): the compute is divided by W, the memory is not (each rank keeps the data
   set and a (B, L, D) noise draw; the activations are those of B/W windows);
3. the gradients are averaged over the ranks in one ``all_reduce`` (:meth:`Dist.average_gradients`,
   which carries the step's loss and a stop request in the same message), then every rank clips
   and takes the same AdamW step and the same EMA update, so the weights never diverge.

Hence a W-process run equals the one-process run with the same config up to the order of float
summation in the gradient. Rank 0 alone writes files and shows progress (:meth:`Dist.on_main`: the
others wait for it and learn whether it failed); a saved run resumes under any world size.

Bad input (one line, exit 2, before any file is written): an unavailable backend
(``DMPC_DIST_BACKEND``: ``auto`` = gloo on CPU, nccl on CUDA), a batch not divisible by the world
size, more processes than training windows (or envs, for finetuning).
"""

from __future__ import annotations

import atexit
import hashlib
import os
import sys
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from typing import Any, TypeVar

import torch
import torch.distributed as tdist

from dmpc.device import resolve_device
from dmpc.diffusion.training import optimizer_step
from dmpc.errors import DmpcError

T = TypeVar("T")

BACKEND_VAR = "DMPC_DIST_BACKEND"
BACKENDS = ("auto", "gloo", "nccl")


def _env_int(name: str, default: int) -> int:
    text = os.environ.get(name)
    if text is None or text == "":
        return default
    try:
        return int(text)
    except ValueError:
        raise DmpcError(f"{name}: expected an integer (torchrun sets it), got {text!r}") from None


def launch_rank() -> int:
    """This process's rank from torchrun's ``RANK`` (0 outside torchrun); needs no process group."""
    return _env_int("RANK", 0)


def is_main_process() -> bool:
    """True on rank 0 and outside torchrun: the process that writes files and prints."""
    return launch_rank() == 0


def _backend(device: torch.device) -> str:
    name = os.environ.get(BACKEND_VAR, "auto") or "auto"
    if name not in BACKENDS:
        raise DmpcError(f"{BACKEND_VAR}: unknown backend '{name}'; valid: {', '.join(BACKENDS)}")
    if name == "auto":
        name = "nccl" if device.type == "cuda" else "gloo"
    available = [b for b, ok in (("gloo", tdist.is_gloo_available()), ("nccl", tdist.is_nccl_available())) if ok]
    if name not in available:
        raise DmpcError(f"{BACKEND_VAR}: backend '{name}' is not available in this torch build "
                        f"(available: {', '.join(available) or 'none'})")
    if name == "nccl" and device.type != "cuda":
        raise DmpcError(f"{BACKEND_VAR}: backend 'nccl' needs CUDA tensors, but the device is {device}; "
                        "use gloo on CPU")
    return name


@dataclass
class Dist:
    """This process's place in a data-parallel run; with ``world_size == 1`` every method is a no-op."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    backend: str | None = None
    device: torch.device = torch.device("cpu")

    @property
    def active(self) -> bool:
        """More than one process: collectives are needed."""
        return self.world_size > 1

    def is_main(self) -> bool:
        return self.rank == 0

    # -- checks (before any file is written or any connection made) -------------------------
    def check_batch(self, batch_size: int, n_items: int, items: str, key: str = "batch_size") -> None:
        """Refuse a batch the ranks cannot share evenly, or more ranks than ``n_items`` ``items``."""
        if not self.active:
            return
        if n_items < self.world_size:
            raise DmpcError(f"world size {self.world_size} is larger than the {n_items} {items}; launch at most "
                            f"{n_items} processes")
        if batch_size % self.world_size:
            raise DmpcError(f"{key}: {batch_size} is not divisible by the world size {self.world_size} (every "
                            "rank computes an equal shard of each minibatch)")

    def shard(self, n: int) -> slice:
        """This rank's rows of a global batch of ``n`` (``n`` divisible by the world size)."""
        per = n // self.world_size
        return slice(self.rank * per, (self.rank + 1) * per)

    def split(self, n: int) -> range:
        """This rank's share of ``n`` items (envs) in contiguous blocks; the first ranks take the remainder."""
        per, extra = divmod(n, self.world_size)
        start = self.rank * per + min(self.rank, extra)
        return range(start, start + per + (self.rank < extra))

    # -- collectives ---------------------------------------------------------------------------
    def average_gradients(self, params: Sequence[torch.nn.Parameter], extras: Sequence[torch.Tensor | float]
                          ) -> torch.Tensor:
        """Average ``params``' gradients over the ranks, in place, in one all_reduce; returns ``extras``
        (scalars: the step's loss, a stop flag) averaged the same way, as a (len(extras),) tensor."""
        grads = [p.grad for p in params if p.grad is not None]
        dev = grads[0].device if grads else self.device
        tail = torch.stack([torch.as_tensor(e, dtype=torch.float32, device=dev).detach().reshape(()).float()
                            for e in extras]) if extras else torch.zeros(0, device=dev)
        if not self.active:
            return tail
        flat = torch.cat([*(g.reshape(-1).float() for g in grads), tail])
        _collective(tdist.all_reduce, flat)
        flat.div_(self.world_size)
        offset = 0
        for g in grads:
            n = g.numel()
            g.copy_(flat[offset:offset + n].view_as(g))
            offset += n
        return flat[offset:]

    def optimizer_step(self, opt: torch.optim.Optimizer, loss: torch.Tensor, params: Sequence[torch.nn.Parameter],
                       grad_clip: float | None, extras: Sequence[torch.Tensor | float] = ()) -> torch.Tensor:
        """:func:`~dmpc.diffusion.training.optimizer_step` (zero, backward, clip, step) with the gradients
        averaged over the ranks between backward and clip; returns ``(loss, *extras)`` averaged over the
        ranks (in one process: as given, and the step is exactly ``optimizer_step``)."""
        if not self.active:
            optimizer_step(opt, loss, params, grad_clip)
            return torch.stack([torch.as_tensor(e, dtype=torch.float32, device=loss.device).detach().reshape(())
                                for e in (loss, *extras)])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        reduced = self.average_gradients(params, [loss, *extras])
        if grad_clip is not None:
            torch.nn.utils.clip_grad_norm_(params, grad_clip)
        opt.step()
        return reduced

    def barrier(self) -> None:
        if self.active:
            _collective(tdist.barrier)

    def gather(self, obj: T) -> list[T]:
        """Every rank's ``obj``, in rank order (``[obj]`` in one process)."""
        if not self.active:
            return [obj]
        out: list[Any] = [None] * self.world_size
        _collective(tdist.all_gather_object, out, obj)
        return out

    def check_same(self, what: str, value: str) -> None:
        """Refuse to go on when the ranks disagree about ``value`` (a digest of weights, RNG state, a file)."""
        values = self.gather(value)
        if any(v != values[0] for v in values):
            bad = [r for r, v in enumerate(values) if v != values[0]]
            raise DmpcError(f"distributed run: the ranks disagree about {what} (ranks {bad} differ from rank 0)")

    def on_main(self, fn: Callable[[], T]) -> T | None:
        """Run ``fn`` on rank 0 only (a write); the other ranks wait, and raise when it failed."""
        if not self.active:
            return fn()
        result: T | None = None
        failure: BaseException | None = None
        if self.is_main():
            try:
                result = fn()
            except Exception as exc:  # noqa: BLE001 - re-raised below, after the others heard of it
                failure = exc
        box = [None if failure is None else (str(failure) or type(failure).__name__)]
        _collective(tdist.broadcast_object_list, box, src=0)
        if failure is not None:
            raise failure
        if box[0] is not None:
            raise DmpcError(f"rank 0 failed: {box[0]}")
        return result

    def say(self, text: str) -> None:
        """A status line on stderr from rank 0."""
        if self.is_main():
            print(text, file=sys.stderr, flush=True)

    @contextmanager
    def connect(self, what: str) -> Iterator[Dist]:
        """Be in the process group for the block (a no-op in one process); rank 0 prints the start line.

        The group is joined once per process and kept until the process exits: a second run in the same
        process (train, then train-reward) reuses it. Leaving and re-joining is not safe: a new default
        group reuses the old one's keys in torchrun's store, and a rank that re-joins before its peer has
        left would read the old addresses and hang.
        """
        if not self.active:
            yield self
            return
        if not tdist.is_initialized():
            try:
                tdist.init_process_group(self.backend, rank=self.rank, world_size=self.world_size,
                                         device_id=self.device if self.device.type == "cuda" else None)
            except (ValueError, RuntimeError) as exc:
                first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
                raise DmpcError(f"distributed run: cannot join the {self.backend} process group of {self.world_size} "
                                f"(MASTER_ADDR / MASTER_PORT from torchrun?): {first}") from None
            atexit.register(_leave)
        elif (tdist.get_world_size(), tdist.get_backend()) != (self.world_size, self.backend):
            raise DmpcError(f"distributed run: this process is already in a {tdist.get_backend()} group of "
                            f"{tdist.get_world_size()}; {what} needs {self.backend} over {self.world_size}")
        self.say(f"{what}: data-parallel over {self.world_size} processes (backend {self.backend}, "
                 f"device {self.device.type})")
        yield self


def _leave() -> None:
    """Leave the process group at exit (atexit); a group whose peer died is dropped without a word."""
    if tdist.is_initialized():
        with suppress(Exception):  # exiting anyway
            tdist.destroy_process_group()


def _collective(fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
    """A collective call; a peer that died or hung (gloo / NCCL raise RuntimeError) is a one-line DmpcError."""
    try:
        return fn(*args, **kwargs)
    except RuntimeError as exc:
        text = str(exc).strip()
        first = text.splitlines()[0] if text else type(exc).__name__
        raise DmpcError(f"distributed run: rank {launch_rank()} lost contact with the other processes (did one "
                        f"die?): {first[:160]}") from None


def context(device: str | torch.device = "auto") -> Dist:
    """This process's :class:`Dist` from torchrun's environment, its device resolved and its backend
    checked (no connection yet: bad input is refused before anything is written or joined).

    Under torchrun, ``device`` 'auto' or 'cuda' means ``cuda:LOCAL_RANK``; an explicit ``cuda:N``
    for several processes on one node is refused (they would share one GPU).
    """
    world = _env_int("WORLD_SIZE", 1)
    rank, local = _env_int("RANK", 0), _env_int("LOCAL_RANK", 0)
    if world < 1 or not 0 <= rank < world:
        raise DmpcError(f"RANK / WORLD_SIZE: rank {rank} of world size {world} is not a valid pair")
    dev = resolve_device(device)
    if world == 1:
        return Dist(device=dev)
    if dev.type == "cuda":
        local_world = _env_int("LOCAL_WORLD_SIZE", world)
        if dev.index is not None and local_world > 1:
            raise DmpcError(f"device: '{device}' names one GPU for all {local_world} processes of this node; "
                            "use 'auto' or 'cuda' (each process takes cuda:LOCAL_RANK)")
        dev = resolve_device(f"cuda:{local}")
        torch.cuda.set_device(dev)
    return Dist(rank=rank, world_size=world, local_rank=local, backend=_backend(dev), device=dev)


def tensors_digest(tensors: dict[str, torch.Tensor] | Sequence[torch.Tensor]) -> str:
    """sha256 over tensors' bytes (a dict in key order): to check that the ranks hold the same state."""
    h = hashlib.sha256()
    items = sorted(tensors.items()) if isinstance(tensors, dict) else enumerate(tensors)
    for name, t in items:
        h.update(str(name).encode())
        h.update(t.detach().to("cpu").contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


@contextmanager
def quiet_errors_off_main() -> Iterator[None]:
    """For a CLI handler: on ranks other than 0 a DmpcError or Ctrl-C exits quietly (2 / 130), so a bad input
    that every rank detects is printed once, by rank 0, through the CLI's usual one-line error."""
    try:
        yield
    except DmpcError:
        if is_main_process():
            raise
        raise SystemExit(2) from None
    except KeyboardInterrupt:
        if is_main_process():
            raise
        raise SystemExit(130) from None


__all__ = ["BACKENDS", "BACKEND_VAR", "Dist", "context", "is_main_process", "launch_rank", "quiet_errors_off_main",
           "tensors_digest"]
