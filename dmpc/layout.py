"""The per-step vector layout and the trajectory view that rewards and constraints read.

Shapes, stated once for the whole package:

    B  batch (candidates x envs, flattened)
    L  trajectory length in rows: the current step plus the planner horizon H (L = H + 1)
    D  width of one step's vector = sum of all field widths (states first, then actions,
       in the order the layout declares them)

A trajectory tensor is always (B, L, D), in physical units. Rewards and constraints never index
it with raw numbers: they name a field (``"q"``) and optionally elements (``["RL_calf"]``), and
the :class:`Layout` turns the names into indices.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import torch

from dmpc.errors import DmpcError, unknown

Kind = Literal["state", "action"]


@dataclass(frozen=True)
class Field:
    """One named block of the per-step vector."""

    name: str
    width: int
    kind: Kind = "state"
    elements: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        if self.width <= 0:
            raise DmpcError(f"layout field '{self.name}': width must be positive, got {self.width}")
        if self.kind not in ("state", "action"):
            raise DmpcError(f"layout field '{self.name}': kind must be 'state' or 'action', got {self.kind!r}")
        if self.elements is not None:
            object.__setattr__(self, "elements", tuple(self.elements))
            if len(self.elements) != self.width:
                raise DmpcError(
                    f"layout field '{self.name}': {len(self.elements)} element names for width {self.width}"
                )
            if len(set(self.elements)) != self.width:
                raise DmpcError(f"layout field '{self.name}': element names are not unique")


@dataclass(frozen=True)
class Layout:
    """Ordered fields of the per-step vector; maps names to slices and index lists."""

    fields: tuple[Field, ...]
    _offsets: dict[str, int] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "fields", tuple(self.fields))
        names = [f.name for f in self.fields]
        if len(set(names)) != len(names):
            raise DmpcError(f"layout has duplicate field names: {names}")
        offsets, off = {}, 0
        for f in self.fields:
            offsets[f.name] = off
            off += f.width
        object.__setattr__(self, "_offsets", offsets)

    # -- sizes ---------------------------------------------------------------------------------
    @property
    def dim(self) -> int:
        """D, the width of one step's vector."""
        return sum(f.width for f in self.fields)

    @property
    def names(self) -> list[str]:
        return [f.name for f in self.fields]

    def field(self, name: str) -> Field:
        for f in self.fields:
            if f.name == name:
                return f
        raise unknown("layout field", name, self.names)

    def slice(self, name: str) -> slice:
        """Columns of field ``name`` in the per-step vector."""
        f = self.field(name)
        off = self._offsets[name]
        return slice(off, off + f.width)

    def index(self, name: str, elements: Sequence[str] | Sequence[int] | None = None) -> list[int]:
        """Column indices of ``elements`` of field ``name`` (all of them when ``elements`` is None).

        Elements are names from the field's element list; plain integers (positions inside the
        field) are accepted for fields that declare no names.
        """
        f = self.field(name)
        off = self._offsets[name]
        if elements is None:
            return list(range(off, off + f.width))
        out = []
        for e in elements:
            if isinstance(e, int) and not isinstance(e, bool):
                if not 0 <= e < f.width:
                    raise DmpcError(f"element index {e} out of range for field '{name}' (width {f.width})")
                out.append(off + e)
            elif f.elements is None:
                raise DmpcError(f"field '{name}' has no element names; use indices 0..{f.width - 1}")
            elif e not in f.elements:
                raise unknown(f"element of field '{name}'", str(e), f.elements)
            else:
                out.append(off + f.elements.index(e))
        return out

    def indices(self, kind: Kind) -> list[int]:
        """Columns of every state (or action) field."""
        return [i for f in self.fields if f.kind == kind for i in self.index(f.name)]

    @property
    def state_dim(self) -> int:
        return sum(f.width for f in self.fields if f.kind == "state")

    @property
    def action_dim(self) -> int:
        return sum(f.width for f in self.fields if f.kind == "action")

    # -- serialization -------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return {
            "fields": [
                {"name": f.name, "width": f.width, "kind": f.kind,
                 "elements": list(f.elements) if f.elements is not None else None}
                for f in self.fields
            ]
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Layout:
        try:
            return cls(tuple(Field(**f) for f in data["fields"]))
        except (KeyError, TypeError) as exc:
            raise DmpcError(f"malformed layout: {exc}") from None

    def to_json(self) -> str:
        return json.dumps(self.to_dict())

    @classmethod
    def from_json(cls, text: str) -> Layout:
        return cls.from_dict(json.loads(text))

    def describe(self) -> str:
        """One line per field: name, kind, columns."""
        return "\n".join(
            f"{f.name:<14} {f.kind:<6} [{self.slice(f.name).start}:{self.slice(f.name).stop}]"
            for f in self.fields
        )


@dataclass
class Trajectory:
    """A (B, L, D) tensor read through its layout.

    ``k`` is the diffusion step of each batch row when the tensor is still noisy (neural reward
    models use it); it is None for clean trajectories.
    """

    data: torch.Tensor
    layout: Layout
    dt: float
    k: torch.Tensor | None = None

    def __post_init__(self) -> None:
        if self.data.ndim != 3 or self.data.shape[-1] != self.layout.dim:
            raise ValueError(f"trajectory must be (B, L, {self.layout.dim}); got {tuple(self.data.shape)}")

    @property
    def batch(self) -> int:
        return self.data.shape[0]

    @property
    def length(self) -> int:
        """L: the rows of the trajectory (the current step plus the H planned ones)."""
        return self.data.shape[1]

    def get(self, name: str, elements: Sequence[str] | Sequence[int] | None = None) -> torch.Tensor:
        """(B, L, w): field ``name`` (or the chosen elements of it)."""
        if elements is None:
            return self.data[..., self.layout.slice(name)]
        return self.data[..., self.layout.index(name, elements)]
