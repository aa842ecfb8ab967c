"""Sideboards and wardrobes: a carcass on a recessed plinth, a top, doors with gaps and handles.

Sizes (metres) from kitchen and storage furniture norms (EN 1116, catalogues):
sideboards 0.75-0.90 high, 0.40-0.50 deep, doors 0.40-0.50 wide; wardrobes
1.9-2.2 high, 0.55-0.62 deep; door gaps 2-3 mm; bar handles 96-160 mm, knobs
25-35 mm across.
"""

from __future__ import annotations

import numpy as np

from pipeline.furniture.base import Template, draw
from pipeline.furniture.objects import table_lamp, top_objects
from pipeline.shapes import lathe, rod, rot_x, rounded_box, translation


def _handle(style: str, x: float, z: float, vertical: bool, length: float) -> list:
    """A bar handle on two posts, or a knob, in front of a door face at y = 0."""
    if style == "knob":
        return [lathe(x, 0.0, [(0.0, 0.0), (0.006, 0.0), (0.006, 0.012), (0.016, 0.02), (0.016, 0.026), (0.0, 0.028)], 16)
                .baked(translation(0.0, 0.0, z) @ rot_x(np.pi / 2))]  # turned to stick out along -y
    a = (x, -0.028, z - length / 2) if vertical else (x - length / 2, -0.028, z)
    b = (x, -0.028, z + length / 2) if vertical else (x + length / 2, -0.028, z)
    posts = [rod((p[0], 0.0, p[2]), (p[0], -0.028, p[2]), 0.004, 8) for p in (a, b)]
    return [rod(a, b, 0.006, 8)] + posts


def cabinet(f, rng: np.random.Generator, tall: bool = False) -> Template:
    doors = int(rng.integers(2, 4)) if tall else int(rng.integers(2, 5))
    dw = draw(rng, 0.40, 0.50)
    w = doors * dw
    d = draw(rng, 0.55, 0.62) if tall else draw(rng, 0.40, 0.50)
    h = draw(rng, 1.9, 2.2) if tall else draw(rng, 0.75, 0.90)
    body = f.lib.new("wood" if rng.uniform() < 0.5 else "plastic", rng)
    front = f.lib.new("plastic" if rng.uniform() < 0.5 else "wood", rng)
    metal = f.lib.new("metal", rng)
    style = "knob" if rng.uniform() < 0.35 else "bar"
    plinth = draw(rng, 0.06, 0.1)
    top_t = draw(rng, 0.02, 0.03)
    y_front = 0.034  # doors are 2 cm thick in front of the carcass, their handles (28 mm + 6 mm) in front of them
    parts = [(rounded_box(0.03, y_front + 0.04, 0.0, w - 0.06, d - y_front - 0.06, plinth, 0.002, steps=2), body),
             (rounded_box(0.0, y_front + 0.02, plinth, w, d - y_front - 0.02, h - plinth - top_t, 0.004, steps=2), body),
             (rounded_box(0.0, y_front - 0.005, h - top_t, w, d - y_front + 0.005, top_t, 0.006, corner=0.008), body)]
    gap = 0.003
    length = draw(rng, 0.096, 0.16)
    for i in range(doors):  # identical doors, handles towards the middle of each pair
        x0 = i * dw + gap / 2
        parts.append((rounded_box(x0, y_front, plinth + gap, dw - gap, 0.02, h - plinth - top_t - 2 * gap, 0.004,
                                  steps=2), front))
        hx = x0 + (dw - gap - 0.05 if i % 2 == 0 else 0.05)
        if style == "bar" and not tall:
            hx = x0 + (dw - gap) / 2  # a horizontal bar centred near the top edge
        hz = h * 0.5 if tall else h - top_t - 0.09
        for p in _handle(style, hx, hz, tall, length):
            parts.append((p.baked(translation(0.0, y_front, 0.0)), metal))
    if not tall:
        parts += top_objects(rng, f.lib, w, d, h, int(rng.binomial(4, f.clutter)))
    kind = "wardrobe" if tall else "cabinet"
    return Template(f.key(kind), kind, parts, {"door": doors})


def nightstand(f, rng: np.random.Generator) -> Template:
    """A bedside table: a drawer with a knob over an open shelf, a table lamp on top.

    Sizes: 0.40-0.50 wide, 0.35-0.42 deep, 0.45-0.60 high (about the mattress top).
    """
    w, d, h = draw(rng, 0.40, 0.50), draw(rng, 0.35, 0.42), draw(rng, 0.45, 0.60)
    body, metal = f.lib.new("wood", rng), f.lib.new("metal", rng)
    t = 0.018
    parts = [(rounded_box(0.0, 0.0, 0.0, t, d, h - t, 0.003, steps=2), body),
             (rounded_box(w - t, 0.0, 0.0, t, d, h - t, 0.003, steps=2), body),
             (rounded_box(t, d - 0.01, 0.0, w - 2 * t, 0.01, h - t, 0.002, steps=2), body),
             (rounded_box(t, 0.0, 0.04, w - 2 * t, d - 0.01, t, 0.002, steps=2), body),
             (rounded_box(-0.005, 0.0, h - t, w + 0.01, d + 0.005, t, 0.005, corner=0.01), body)]
    dh = draw(rng, 0.12, 0.16)
    z_d = h - t - dh - 0.005
    parts.append((rounded_box(t, 0.0, z_d, w - 2 * t, d - 0.01, t, 0.002, steps=2), body))
    parts.append((rounded_box(t + 0.002, -0.002, z_d + 0.003, w - 2 * t - 0.004, 0.02, dh, 0.004, steps=2), body))
    for p in _handle("knob", w / 2, z_d + dh / 2 + 0.003, False, 0.0):
        parts.append((p.baked(translation(0.0, -0.002, 0.0)), metal))
    mats = {"base": f.lib.new("plastic", rng), "shade": f.lib.new("fabric", rng)}
    sr = min(draw(rng, 0.1, 0.14), w / 2 - 0.02, d / 2 - 0.02)
    parts += [(p, mats[m]) for p, m in table_lamp(w / 2, d / 2 + 0.02, h, draw(rng, 0.35, 0.5), sr)]
    return Template(f.key("nightstand"), "nightstand", parts)
