"""What each field of the point mass's layout means (``dmpc layout --robot point_mass``)."""

from __future__ import annotations

from dmpc.robots import FieldDoc

FIELD_DOCS: dict[str, FieldDoc] = {
    "pos": FieldDoc("m", "world", "position in the plane"),
    "vel": FieldDoc("m/s", "world", "velocity"),
    "force": FieldDoc("N", "world", "applied force, clipped to +-3 N per axis"),
}
