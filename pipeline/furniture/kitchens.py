"""Kitchen runs: identical base units under one worktop with a sink and a hob, wall units above.

Sizes (metres) from kitchen norms (EN 1116, DIN 68881): base units 0.60 wide
(0.40-0.60), 0.58-0.60 deep, worktop at 0.88-0.92 and 30-40 mm thick with a
20 mm overhang, plinth 0.10-0.15; wall units 0.32-0.37 deep, their underside
0.50-0.60 above the worktop, 0.60-0.72 high; hobs 0.58 x 0.51; sinks about
0.50 x 0.40.
"""

from __future__ import annotations

import numpy as np

from pipeline.furniture.base import Template, draw
from pipeline.furniture.cabinets import _handle
from pipeline.shapes import cylinder, rod, rounded_box, translation


def kitchen_run(f, rng: np.random.Generator, units: int) -> Template:
    """``units`` identical base units (the repeated-fronts challenge of a real kitchen) with wall units above."""
    uw = draw(rng, 0.5, 0.6)
    w, d = units * uw, draw(rng, 0.58, 0.62)
    plinth, top_z, top_t = draw(rng, 0.1, 0.15), draw(rng, 0.88, 0.92), draw(rng, 0.03, 0.04)
    body, front = f.lib.new("plastic", rng), f.lib.new("plastic" if rng.uniform() < 0.6 else "wood", rng)
    worktop = f.lib.new("wood" if rng.uniform() < 0.5 else "tiles", rng)
    metal, dark = f.lib.new("metal", rng), f.lib.new("plastic", rng)
    style = "knob" if rng.uniform() < 0.3 else "bar"
    y_front = 0.034  # fronts 20 mm thick in front of the carcasses, handles in front of them
    parts = [(rounded_box(0.0, y_front + 0.05, 0.0, w, d - y_front - 0.07, plinth, 0.002, steps=2), dark),
             (rounded_box(0.0, y_front + 0.02, plinth, w, d - y_front - 0.02, top_z - top_t - plinth, 0.003,
                          steps=2), body),
             (rounded_box(0.0, y_front - 0.02, top_z - top_t, w, d - y_front + 0.02, top_t, 0.004, corner=0.004,
                          steps=2), worktop)]
    gap = 0.003
    for i in range(units):  # identical doors, one per unit, handles near the top edge
        x0 = i * uw + gap / 2
        parts.append((rounded_box(x0, y_front, plinth + gap, uw - gap, 0.02, top_z - top_t - plinth - 2 * gap, 0.003,
                                  steps=2), front))
        for p in _handle(style, x0 + (uw - gap) / 2, top_z - top_t - 0.07, False, 0.128):
            parts.append((p.baked(translation(0.0, y_front, 0.0)), metal))
    sink, hob = (0, units - 1) if rng.uniform() < 0.5 else (units - 1, 0)
    sx = sink * uw + uw / 2
    parts.append((rounded_box(sx - 0.24, 0.08, top_z, 0.48, 0.4, 0.006, 0.003, corner=0.03, steps=2), metal))
    parts.append((rod((sx, d - 0.1, top_z), (sx, d - 0.1, top_z + 0.3), 0.014, 12), metal))  # the tap
    parts.append((rod((sx, d - 0.1, top_z + 0.3), (sx, d - 0.3, top_z + 0.26), 0.01, 12), metal))
    if units > 1:
        hx = hob * uw + uw / 2
        parts.append((rounded_box(hx - 0.28, 0.06, top_z, 0.56, 0.48, 0.006, 0.003, corner=0.01, steps=2), dark))
        for dx, dy, r in ((-0.13, 0.14, 0.09), (0.13, 0.14, 0.07), (-0.13, 0.38, 0.07), (0.13, 0.38, 0.09)):
            parts.append((cylinder(hx + dx, 0.06 + dy, top_z + 0.006, r, 0.003, 24), metal))
    # Wall units over the run, their underside 0.50-0.60 above the worktop.
    wd, z0 = draw(rng, 0.32, 0.37), top_z + draw(rng, 0.5, 0.6)
    wh = min(draw(rng, 0.6, 0.72), 2.2 - z0)
    parts.append((rounded_box(0.0, d - wd + 0.02, z0, w, wd - 0.02, wh, 0.003, steps=2), body))
    for i in range(units):
        x0 = i * uw + gap / 2
        parts.append((rounded_box(x0, d - wd, z0 + gap, uw - gap, 0.02, wh - 2 * gap, 0.003, steps=2), front))
        for p in _handle(style, x0 + (uw - gap) / 2, z0 + 0.07, False, 0.128):
            parts.append((p.baked(translation(0.0, d - wd, 0.0)), metal))
    return Template(f.key("kitchen"), "kitchen", parts, {"kitchen-door": 2 * units})
