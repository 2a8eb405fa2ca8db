"""A projection as one opaque operator, so that a recorded plan can hold any constraint set.

A recorded plan (:mod:`dmpc.recorded_plan`) is one graph of tensor operators. Boxes project by a
fixed sequence of clamps, which the graph holds as they are; every other set projects by solvers
that branch on values (the chain programme's compiled loops, the polytope's active sets, the ADMM's
convergence tests). :func:`project_opaque` wraps a set's own :meth:`~ConstraintSet.project` in one
custom operator, ``dmpc::project(Tensor tau, int key)``: recording sees only its output's shape, and
a replay calls the set's ``project`` at that point of the graph -- the same function the eager plan
calls, so the replayed plan equals the eager one bit for bit. ``key`` names the set in a registry
of live sets (weak references: a set that is gone is never called).

As every recordable projection, the operator does no host-side check that could raise mid-graph: a
trajectory with a NaN/inf entry comes back unchanged, NaN and all, for the plan's own check (the
eager plan then raises the set's :class:`~dmpc.errors.NonFiniteError`).
"""

from __future__ import annotations

import weakref
from typing import TYPE_CHECKING

import torch

from dmpc.constraints.base import finite_on_host

if TYPE_CHECKING:
    from dmpc.constraints.base import ConstraintSet

_SETS: weakref.WeakValueDictionary[int, ConstraintSet] = weakref.WeakValueDictionary()
AVAILABLE = hasattr(torch.library, "custom_op")  # torch >= 2.4; with an older torch such sets plan op by op


def _project(tau: torch.Tensor, key: int) -> torch.Tensor:
    """(B, L, D) -> (B, L, D): the set ``key``'s projection of tau (tau itself, copied, when not finite)."""
    if not finite_on_host(tau):
        return tau.clone()
    out = _SETS[key].project(tau)
    aliases = out.untyped_storage().data_ptr() == tau.untyped_storage().data_ptr()
    return out.clone() if aliases else out  # an operator may not return (a view of) its input


def _fake(tau: torch.Tensor, key: int) -> torch.Tensor:
    return torch.empty_like(tau)


if AVAILABLE:
    torch.library.custom_op("dmpc::project", _project, mutates_args=()).register_fake(_fake)


def project_opaque(constraint: ConstraintSet, tau: torch.Tensor) -> torch.Tensor:
    """``constraint.project(tau)`` as the one operator ``dmpc::project`` (see the module docstring)."""
    key = id(constraint)
    _SETS[key] = constraint
    return torch.ops.dmpc.project(tau, key)
