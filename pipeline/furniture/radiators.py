"""Column radiators: identical rounded sections between two headers, on wall brackets.

Sizes (metres) from heating catalogues: 0.3-0.6 high, sections at 45-60 mm
pitch, 0.06-0.10 deep, hung 0.10-0.15 above the floor and 30-50 mm off the
wall, under a window where there is one.
"""

from __future__ import annotations

import numpy as np

from pipeline.furniture.base import Template, draw
from pipeline.shapes import cylinder, rod, rounded_box


def radiator(f, rng: np.random.Generator) -> Template:
    sections = int(rng.integers(10, 24))
    pitch = draw(rng, 0.045, 0.06)
    h = draw(rng, 0.3, 0.55)
    depth = draw(rng, 0.06, 0.10)
    z0 = draw(rng, 0.10, 0.15)
    wall_gap = draw(rng, 0.03, 0.05)
    paint = f.lib.new("paint", rng)
    w = sections * pitch
    y0 = 0.0  # front; the back bracket touches the wall at y = depth + wall_gap
    parts = []
    for i in range(sections):  # identical sections
        parts.append((rounded_box(i * pitch + 0.004, y0, z0, pitch - 0.008, depth, h, min(0.012, (pitch - 0.008) / 2 - 1e-3),
                                  steps=2), paint))
    for z in (z0 + 0.04, z0 + h - 0.04):  # headers joining the sections
        parts.append((rod((0.0, y0 + depth / 2, z), (w, y0 + depth / 2, z), 0.014, 8), paint))
    for x in (0.12 * w, 0.88 * w):  # brackets to the wall
        parts.append((rounded_box(x - 0.015, y0 + depth, z0 + h - 0.1, 0.03, wall_gap, 0.04, 0.003, steps=2), paint))
    parts.append((cylinder(w - 0.01, y0 + depth / 2, z0 - 0.06, 0.012, 0.06, 12), f.lib.new("metal", rng)))  # valve
    return Template(f.key("radiator"), "radiator", parts, {"section": sections})
