"""Chairs, stools and office chairs.

Sizes (metres) from ergonomic guidance for dining and work seating (EN 1729,
ANSI/BIFMA X5.1, Neufert): seat height 0.43-0.48, seat width 0.42-0.48,
seat depth 0.40-0.46, overall back height 0.80-0.92 with a 6-12 degree rake;
stools 0.45-0.48 (table) or 0.62-0.66 (counter) high, seats 0.30-0.38 across;
office chairs: five-star base about 0.62 across, seat 0.46-0.50 wide.
"""

from __future__ import annotations

import math

import numpy as np

from pipeline.furniture.base import Template, draw
from pipeline.furniture.objects import upright_slab
from pipeline.shapes import about, cylinder, ellipsoid, lathe, ribbon, rod, rot_x, rounded_box


def _arc(x0: float, x1: float, y: float, sag: float, n: int = 8) -> np.ndarray:
    """A shallow arc from (x0, y) to (x1, y) bulging ``sag`` towards +y (a chair back's curve)."""
    x = np.linspace(x0, x1, n + 1)
    t = (x - x0) / (x1 - x0)
    return np.stack([x, y + sag * 4 * t * (1 - t)], axis=1)


def chair(f, rng: np.random.Generator) -> Template:
    w, d = draw(rng, 0.42, 0.48), draw(rng, 0.42, 0.47)
    seat_h, top = draw(rng, 0.43, 0.48), draw(rng, 0.80, 0.92)
    rake = math.radians(draw(rng, 6.0, 12.0))
    frame = f.lib.new("wood" if rng.uniform() < 0.65 else "metal", rng)
    upholstered = rng.uniform() < 0.5
    seat_mat = f.lib.new("fabric", rng) if upholstered else frame
    t = draw(rng, 0.032, 0.042)  # leg section
    seat_t = 0.05 if upholstered else 0.03
    z_seat = seat_h - seat_t
    round_legs = rng.uniform() < 0.5
    parts = []
    for x in (0.0, w - t):
        for y in (0.0, d - t):
            if round_legs:  # turned legs, thinner at the foot
                parts.append((cylinder(x + t / 2, y + t / 2, 0.0, 0.38 * t, z_seat, 12, r_top=t / 2), frame))
            else:
                parts.append((rounded_box(x, y, 0.0, t, t, z_seat, 0.004, steps=2), frame))
    # Aprons under the seat, between the legs.
    ah, at = 0.06, 0.018
    for y in (0.004, d - 0.004 - at):
        parts.append((rounded_box(t, y, z_seat - ah, w - 2 * t, at, ah, 0.003, steps=2), frame))
    for x in (0.004, w - 0.004 - at):
        parts.append((rounded_box(x, t, z_seat - ah, at, d - 2 * t, ah, 0.003, steps=2), frame))
    seat = rounded_box(0.0, 0.0, z_seat, w, d, seat_t, 0.02 if upholstered else 0.008, corner=0.03,
                       dome_top=0.012 if upholstered else 0.0)
    parts.append((seat, seat_mat))
    # The back: two posts raked backwards from the seat, a curved top rail and a lower rail.
    tilt = about(rot_x(-rake), 0.0, d - t / 2, seat_h)
    back = []
    for x in (t / 2, w - t / 2):
        back.append((rod((x, d - t / 2, seat_h), (x, d - t / 2, top), t / 2 * 0.9, 8), frame))
    rail_h = draw(rng, 0.08, 0.14)
    back.append((ribbon(_arc(0.0, w, d - t / 2, 0.025), 0.02, top - rail_h, top), frame))
    back.append((ribbon(_arc(t / 2, w - t / 2, d - t / 2, 0.02), 0.016, seat_h + 0.14, seat_h + 0.19), frame))
    parts += [(p.baked(tilt), m) for p, m in back]
    return Template(f.key("chair"), "chair", parts)


def stool(f, rng: np.random.Generator) -> Template:
    counter = rng.uniform() < 0.35
    seat_h = draw(rng, 0.62, 0.66) if counter else draw(rng, 0.45, 0.48)
    r_seat = draw(rng, 0.15, 0.19)
    splay = draw(rng, 0.03, 0.06) + (0.03 if counter else 0.0)
    wood, seat_mat = f.lib.new("wood", rng), f.lib.new("wood" if rng.uniform() < 0.6 else "fabric", rng)
    c = r_seat + splay  # the footprint is [0, 2c]^2
    seat_t = 0.035
    seat = lathe(c, c, [(0.0, seat_h - seat_t), (r_seat - 0.012, seat_h - seat_t), (r_seat, seat_h - seat_t + 0.012),
                        (r_seat, seat_h - 0.01), (r_seat - 0.012, seat_h), (0.0, seat_h + 0.006)], 24)
    parts = [(seat, seat_mat)]
    legs = []
    for k in range(4):
        a = math.pi / 4 + k * math.pi / 2
        top = (c + 0.62 * r_seat * math.cos(a), c + 0.62 * r_seat * math.sin(a), seat_h - seat_t)
        # A splayed rod's rounded foot reaches up to 6.5 mm below its end point: it ends that high, on the floor.
        foot = (c + (r_seat + splay - 0.015) * math.cos(a), c + (r_seat + splay - 0.015) * math.sin(a), 0.0065)
        legs.append((top, foot))
        parts.append((rod(foot, top, 0.013, 8, r1=0.016), wood))
    zr = 0.3 * seat_h  # a ring of stretchers between the legs
    for k in range(4):
        (t0, f0), (t1, f1) = legs[k], legs[(k + 1) % 4]
        p0 = [f0[i] + (t0[i] - f0[i]) * zr / seat_h for i in range(3)]
        p1 = [f1[i] + (t1[i] - f1[i]) * zr / seat_h for i in range(3)]
        parts.append((rod(tuple(p0), tuple(p1), 0.009, 8), wood))
    return Template(f.key("stool"), "stool", parts)


def office_chair(f, rng: np.random.Generator) -> Template:
    w, d = draw(rng, 0.46, 0.50), draw(rng, 0.44, 0.48)
    seat_h = draw(rng, 0.44, 0.50)
    reach = 0.31  # the five-star base's radius
    plastic, cover, metal = f.lib.new("plastic", rng), f.lib.new("fabric", rng), f.lib.new("metal", rng)
    cx, cy = reach, reach
    parts = []
    spin = draw(rng, 0.0, 2 * math.pi / 5)
    for k in range(5):  # five arms with casters
        a = spin + 2 * math.pi * k / 5
        end = (cx + (reach - 0.03) * math.cos(a), cy + (reach - 0.03) * math.sin(a))
        parts.append((rod((cx, cy, 0.085), (end[0], end[1], 0.06), 0.016, 8), plastic))
        parts.append((ellipsoid(end[0], end[1], 0.026, 0.026, 0.014, 0.026, 8, 4), plastic))
    parts.append((cylinder(cx, cy, 0.06, 0.03, 0.05, 16), plastic))
    parts.append((cylinder(cx, cy, 0.1, 0.018, seat_h - 0.18, 12), metal))
    x0, y0 = cx - w / 2, cy - d / 2 - 0.02
    parts.append((rounded_box(cx - 0.11, cy - 0.11, seat_h - 0.1, 0.22, 0.22, 0.03, 0.008), plastic))
    parts.append((rounded_box(x0, y0, seat_h - 0.07, w, d, 0.07, 0.03, corner=0.06, dome_top=0.012), cover))
    rake = math.radians(draw(rng, 8.0, 16.0))
    back_h = draw(rng, 0.45, 0.6)
    yb = y0 + d + 0.015
    tilt = about(rot_x(-rake), 0.0, yb, seat_h)
    parts.append((rounded_box(cx - 0.025, yb - 0.012, seat_h - 0.08, 0.05, 0.024, 0.22, 0.008).baked(tilt), metal))
    parts.append((upright_slab(cx - 0.43 * w, yb, seat_h + 0.1, 0.86 * w, back_h, 0.06, 0.025, 0.08).baked(tilt), cover))
    return Template(f.key("office-chair"), "chair", parts)
