"""Sofas and armchairs: a frame on short legs, rounded arms, domed seat cushions, raked back cushions and pillows.

Sizes (metres) from upholstery catalogues and Neufert: seat height 0.40-0.45,
overall depth 0.85-0.98, back height 0.78-0.90, arm height 0.55-0.65, arms
0.15-0.25 wide, 0.55-0.65 per seat, cushions 0.12-0.16 thick, back cushions
raked 12-18 degrees, throw pillows 0.40-0.45 square.
"""

from __future__ import annotations

import math

import numpy as np

from pipeline.furniture.base import Template, draw
from pipeline.furniture.objects import pillow
from pipeline.shapes import about, cylinder, rot_x, rounded_box


def _upholstered(f, rng: np.random.Generator, seats: int, kind: str) -> Template:
    seat_w = draw(rng, 0.55, 0.65)
    arm_w = draw(rng, 0.15, 0.25)
    w = seats * seat_w + 2 * arm_w
    d = draw(rng, 0.85, 0.98)
    leg_h, seat_h = draw(rng, 0.06, 0.12), draw(rng, 0.40, 0.45)
    back_h, arm_h = draw(rng, 0.78, 0.90), draw(rng, 0.55, 0.65)
    cushion_t = draw(rng, 0.12, 0.16)
    cover, legs, pillow_mat = f.lib.new("fabric", rng), f.lib.new("wood", rng), f.lib.new("fabric", rng)
    parts = []
    for x in (0.04, w - 0.08):  # tapered legs, thinner at the foot
        for y in (0.04, d - 0.08):
            parts.append((cylinder(x + 0.02, y + 0.02, 0.0, 0.014, leg_h, 12, r_top=0.02), legs))
    z_base = seat_h - cushion_t
    back_t = draw(rng, 0.16, 0.22)
    parts.append((rounded_box(0.0, 0.0, leg_h, w, d, z_base - leg_h, 0.03, corner=0.04, r_bottom=0.01), cover))
    parts.append((rounded_box(arm_w - 0.02, d - back_t, z_base - 0.01, w - 2 * arm_w + 0.04, back_t,
                              back_h - 0.1 - z_base, 0.05, corner=0.05, r_bottom=0.0), cover))
    for x in (0.0, w - arm_w):  # rounded arms
        parts.append((rounded_box(x, 0.0, leg_h, arm_w, d, arm_h - leg_h, min(0.07, arm_w / 2 - 0.005),
                                  r_bottom=0.01), cover))
    back_cushion_t = draw(rng, 0.14, 0.18)
    seat_d = d - back_t - 0.02
    for i in range(seats):  # identical seat cushions, domed
        x = arm_w + i * seat_w + 0.005
        parts.append((rounded_box(x, 0.01, z_base, seat_w - 0.01, seat_d, cushion_t, 0.04, corner=0.05,
                                  dome_top=0.015), cover))
    rake = math.radians(draw(rng, 12.0, 18.0))
    y_back = d - back_t
    bh = back_h - seat_h + 0.02
    for i in range(seats):  # identical back cushions leaning on the frame
        x = arm_w + i * seat_w + 0.005
        c = rounded_box(x, y_back - back_cushion_t, seat_h, seat_w - 0.01, back_cushion_t, bh, 0.05, corner=0.05)
        parts.append((c.baked(about(rot_x(-rake), 0.0, y_back, seat_h)), cover))
    n = int(rng.integers(2, 5)) if rng.uniform() < f.repetition else int(rng.integers(0, 2))
    n = min(n, max(seats + 1, 1))
    ps = draw(rng, 0.40, 0.45)
    span = w - 2 * arm_w
    pitch = (span - ps) / max(n - 1, 1) if n > 1 else 0.0
    lean = rake + math.radians(draw(rng, 10.0, 18.0))
    y_p = y_back - back_cushion_t * math.cos(rake) - 0.01
    for i in range(n):  # identical throw pillows leaning on the back cushions
        x = arm_w + (span - ps) / 2 if n == 1 else arm_w + i * pitch
        parts.append((pillow(ps, ps, 0.14, lean, x, y_p - 0.09, seat_h + 0.03), pillow_mat))
    rep = {"seat-cushion": seats, "back-cushion": seats} if seats > 1 else {}
    if n > 1:
        rep["pillow"] = n
    return Template(f.key(kind), kind, parts, rep)


def sofa(f, rng: np.random.Generator) -> Template:
    return _upholstered(f, rng, 2 if rng.uniform() < 0.5 else 3, "sofa")


def armchair(f, rng: np.random.Generator) -> Template:
    return _upholstered(f, rng, 1, "armchair")
