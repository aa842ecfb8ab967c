"""What every furniture module shares: the scene's material library, templates and small helpers.

Local frame of a template (as ``pipeline.geometry``): footprint [0, w] x [0, d],
front towards -y, back at y = d, z up from the floor (wall-hung items: from
their lower edge). Parts are ``pipeline.geometry.Box`` (plain boxes) or
``pipeline.shapes.Solid`` (bevelled, rounded and curved solids), each with a
material name.
"""

from __future__ import annotations

import colorsys
import itertools
from dataclasses import dataclass, field

import numpy as np

from pipeline.geometry import Box, union_box
from pipeline.materials import Material

# Mount types: against a wall on the floor, free-standing, hung on a wall, flat on the floor,
# at a window (beside it: curtains; below it: radiators).
MOUNTS = ("wall", "free", "hung", "flat", "window")


class MaterialLibrary:
    """The scene's materials by name; builders ask it for new random materials."""

    def __init__(self, paint_variation: float = 0.0) -> None:
        """``paint_variation``: the ``Material.variation`` of every new paint (``SceneParams.paint_variation``)."""
        self.materials: dict[str, Material] = {}
        self.paint_variation = paint_variation
        self._counter = itertools.count()

    def add(self, material: Material) -> str:
        if material.name in self.materials and self.materials[material.name] != material:
            raise ValueError(f"material {material.name!r} defined twice differently")
        self.materials[material.name] = material
        return material.name

    def new(self, kind: str, rng: np.random.Generator, scale_m: float | None = None) -> str:
        """A new material of ``kind`` with random (sRGB albedo) colours and pattern seed."""
        name = f"{kind}-{next(self._counter):03d}"
        base, accent, scale = _palette(kind, rng)
        return self.add(Material(name, kind, base, accent, scale if scale_m is None else scale_m,
                                 int(rng.integers(0, 2**31 - 1)),
                                 self.paint_variation if kind == "paint" else 0.0))


def _rgb(rng: np.random.Generator, lo: tuple[float, float, float], hi: tuple[float, float, float]) -> tuple[float, float, float]:
    return tuple(float(x) for x in rng.uniform(lo, hi))  # type: ignore[return-value]


def _palette(kind: str, rng: np.random.Generator) -> tuple[tuple, tuple, float]:
    """Base colour, accent colour and pattern scale (metres) for a new material of ``kind``."""
    if kind == "paint":  # pale, slightly tinted wall paint
        grey = rng.uniform(0.72, 0.93)
        return _rgb(rng, (grey - 0.06,) * 3, (grey + 0.04,) * 3), (0.0, 0.0, 0.0), 1.0
    if kind == "wood":
        base = _rgb(rng, (0.35, 0.20, 0.09), (0.62, 0.42, 0.24))
        return base, tuple(c * rng.uniform(0.45, 0.7) for c in base), float(rng.uniform(0.1, 0.2))
    if kind == "fabric":  # upholstery and curtain colours: muted, the pattern tone-on-tone or a soft contrast
        hue, sat, val = rng.uniform(), rng.uniform(0.12, 0.55), rng.uniform(0.25, 0.85)
        base = colorsys.hsv_to_rgb(hue, sat, val)
        ahue = (hue + rng.choice([0.0, 0.08, 0.5]) + rng.uniform(-0.03, 0.03)) % 1.0
        shift = rng.uniform(0.15, 0.35) * (1.0 if val < 0.55 else -1.0)  # enough contrast to read as a pattern
        accent = colorsys.hsv_to_rgb(ahue, sat * rng.uniform(0.5, 1.0), float(val + shift))
        return tuple(float(c) for c in base), tuple(float(c) for c in accent), float(rng.uniform(0.08, 0.2))
    if kind == "tiles":
        base, grout = _rgb(rng, (0.45, 0.45, 0.45), (0.95, 0.95, 0.95)), _rgb(rng, (0.15, 0.15, 0.15), (0.4, 0.4, 0.4))
        return base, grout, float(rng.uniform(0.2, 0.4))
    if kind == "rug":
        base, accent = _rgb(rng, (0.3, 0.05, 0.05), (0.9, 0.7, 0.5)), _rgb(rng, (0.05, 0.05, 0.2), (0.5, 0.5, 0.8))
        return base, accent, float(rng.uniform(0.25, 0.45))
    if kind == "poster":
        return _rgb(rng, (0.6, 0.6, 0.6), (0.98, 0.98, 0.98)), (0.0, 0.0, 0.0), 1.0
    if kind == "leaf":
        dark, light = _rgb(rng, (0.05, 0.25, 0.05), (0.2, 0.5, 0.15)), _rgb(rng, (0.15, 0.35, 0.05), (0.45, 0.65, 0.2))
        return dark, light, float(rng.uniform(0.04, 0.08))
    if kind == "books":
        return (0.5, 0.5, 0.5), _rgb(rng, (0.7, 0.6, 0.3), (0.95, 0.85, 0.5)), float(rng.uniform(0.03, 0.06))
    if kind == "plastic":  # painted and laminated surfaces: any hue, mostly muted (one draw, as before)
        hue, sat, val = (float(x) for x in rng.uniform((0.0, 0.0, 0.1), (1.0, 0.6, 0.95)))
        return tuple(float(c) for c in colorsys.hsv_to_rgb(hue, sat * sat, val)), (0.0, 0.0, 0.0), 1.0
    if kind == "paper":  # book covers: saturated but not glossy
        return _rgb(rng, (0.08, 0.08, 0.08), (0.85, 0.75, 0.7)), (0.0, 0.0, 0.0), 1.0
    if kind == "metal":
        grey = rng.uniform(0.3, 0.75)
        return (grey, grey, grey * 1.02), (0.0, 0.0, 0.0), 1.0
    if kind == "emitter":
        return (1.0, 1.0, 1.0), (0.0, 0.0, 0.0), 1.0
    raise ValueError(f"no palette for material kind {kind!r}")


@dataclass
class Template:
    """One piece of furniture in its local frame; ``key`` names identical copies."""

    key: str
    kind: str
    parts: list[tuple[Box, str]]  # (local box or solid, material name)
    repeated_parts: dict[str, int] = field(default_factory=dict)  # e.g. {"pillow": 3}: identical parts inside

    @property
    def bounds(self) -> Box:
        return union_box([b for b, _ in self.parts])


def box(x: float, y: float, z: float, sx: float, sy: float, sz: float) -> Box:
    """A plain box with its lower corner at (x, y, z) and size (sx, sy, sz)."""
    return Box.from_size(x, y, z, sx, sy, sz)


def draw(rng: np.random.Generator, lo: float, hi: float) -> float:
    """A size drawn uniformly from a real range [lo, hi] (metres)."""
    return float(rng.uniform(lo, hi))
