"""Axis-aligned boxes and textured rectangles: the primitives scene plans are made of.

World frame: z up, metres, floor at z = 0. Furniture templates are built in a
local frame whose footprint is [0, w] x [0, d] with the front facing -y and
the back at y = d; quarter turns (``quarter_turns`` k, counter-clockwise seen
from above) keep boxes axis-aligned.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class Box:
    """Axis-aligned box from corner ``lo`` to corner ``hi`` (metres)."""

    lo: Vec3
    hi: Vec3

    def __post_init__(self) -> None:
        if not all(h > l for l, h in zip(self.lo, self.hi)):
            raise ValueError(f"degenerate box {self.lo} -> {self.hi}")

    @staticmethod
    def from_size(x: float, y: float, z: float, sx: float, sy: float, sz: float) -> "Box":
        """Box with its lower corner at (x, y, z) and size (sx, sy, sz)."""
        return Box((x, y, z), (x + sx, y + sy, z + sz))

    @property
    def size(self) -> Vec3:
        return tuple(h - l for l, h in zip(self.lo, self.hi))  # type: ignore[return-value]

    def translated(self, dx: float, dy: float, dz: float = 0.0) -> "Box":
        return Box((self.lo[0] + dx, self.lo[1] + dy, self.lo[2] + dz), (self.hi[0] + dx, self.hi[1] + dy, self.hi[2] + dz))

    def overlaps(self, other: "Box", tol: float = 1e-6) -> bool:
        """True when the interiors overlap by more than ``tol`` on every axis (touching is not overlap)."""
        return all(min(h1, h2) - max(l1, l2) > tol for l1, h1, l2, h2 in zip(self.lo, self.hi, other.lo, other.hi))

    def overlaps_xy(self, other: "Box", margin: float = 0.0) -> bool:
        """Footprints overlap after growing ``self`` by ``margin`` on each side."""
        return (min(self.hi[0] + margin, other.hi[0]) > max(self.lo[0] - margin, other.lo[0])
                and min(self.hi[1] + margin, other.hi[1]) > max(self.lo[1] - margin, other.lo[1]))

    def contains(self, other: "Box", tol: float = 1e-6) -> bool:
        return all(l1 - tol <= l2 and h2 <= h1 + tol for l1, h1, l2, h2 in zip(self.lo, self.hi, other.lo, other.hi))


def union_box(boxes: list[Box]) -> Box:
    lo = tuple(min(b.lo[i] for b in boxes) for i in range(3))
    hi = tuple(max(b.hi[i] for b in boxes) for i in range(3))
    return Box(lo, hi)  # type: ignore[arg-type]


def quarter_turn_box(box: Box, k: int, width: float, depth: float) -> Box:
    """Rotate a local box by k * 90 deg (CCW from above) about the footprint [0, w] x [0, d].

    The rotated footprint is again anchored at the origin: [0, w] x [0, d] for
    even k and [0, d] x [0, w] for odd k.
    """
    k %= 4
    (x0, y0, z0), (x1, y1, z1) = box.lo, box.hi
    if k == 0:
        return box
    if k == 1:  # (x, y) -> (d - y, x)
        return Box((depth - y1, x0, z0), (depth - y0, x1, z1))
    if k == 2:  # (x, y) -> (w - x, d - y)
        return Box((width - x1, depth - y1, z0), (width - x0, depth - y0, z1))
    return Box((y0, width - x1, z0), (y1, width - x0, z1))  # (x, y) -> (y, w - x)


@dataclass(frozen=True)
class Panel:
    """A textured rectangle ``origin + s * u_axis + t * v_axis`` for s in [0, u_len], t in [0, v_len].

    The visible side faces ``u_axis x v_axis``. Texture coordinates (metres)
    are (uv_offset[0] + s, uv_offset[1] + t), so panels of one wall share a
    continuous pattern and translated copies of an object look identical.
    """

    origin: Vec3
    u_axis: Vec3
    v_axis: Vec3
    u_len: float
    v_len: float
    material: str
    uv_offset: tuple[float, float] = (0.0, 0.0)

    @property
    def normal(self) -> np.ndarray:
        return np.cross(self.u_axis, self.v_axis)

    @property
    def area(self) -> float:
        return self.u_len * self.v_len


_X, _Y, _Z = (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)
_NX, _NY = (-1.0, 0.0, 0.0), (0.0, -1.0, 0.0)


def box_panels(box: Box, material: str, skip_bottom: bool = False) -> list[Panel]:
    """The six outward-facing faces of ``box``; ``skip_bottom`` drops the face resting on the floor."""
    (x0, y0, z0), (x1, y1, z1) = box.lo, box.hi
    sx, sy, sz = box.size
    panels = [
        Panel((x0, y0, z1), _X, _Y, sx, sy, material),  # +z
        Panel((x1, y0, z0), _Y, _Z, sy, sz, material),  # +x
        Panel((x0, y1, z0), _NY, _Z, sy, sz, material),  # -x
        Panel((x1, y1, z0), _NX, _Z, sx, sz, material),  # +y
        Panel((x0, y0, z0), _X, _Z, sx, sz, material),  # -y
    ]
    if not skip_bottom:
        panels.append(Panel((x0, y1, z0), _X, _NY, sx, sy, material))  # -z
    return panels
