"""Dining tables, coffee tables and desks.

Sizes (metres) from furniture standards and catalogues (EN 1730, Neufert):
dining tables 0.72-0.76 high, 1.0-1.8 long for four to six, 0.75-1.0 deep,
tops 25-40 mm thick with aprons 8-12 cm deep set 3-5 cm in; coffee tables
0.40-0.45 high, 0.8-1.2 x 0.5-0.7 or 0.7-0.9 round; desks 0.72-0.76 high,
1.2-1.6 x 0.6-0.75, with a 24" monitor (0.54 x 0.32 screen) on a stand.
"""

from __future__ import annotations

import math

import numpy as np

from pipeline.furniture.base import Template, draw
from pipeline.furniture.objects import top_objects
from pipeline.shapes import about, cylinder, ellipsoid, lathe, rod, rot_x, rot_z, rounded_box, scaling, translation


def _legs(rng: np.random.Generator, w: float, d: float, h: float, inset: float, mat: str) -> list:
    """Four legs under a top of w x d whose underside is at height h: tapered round or square."""
    t = draw(rng, 0.045, 0.07)
    parts = []
    round_legs = rng.uniform() < 0.5
    for x in (inset, w - inset - t):
        for y in (inset, d - inset - t):
            if round_legs:
                parts.append((cylinder(x + t / 2, y + t / 2, 0.0, 0.36 * t, h, 16, r_top=t / 2), mat))
            else:
                parts.append((rounded_box(x, y, 0.0, t, t, h, 0.005, steps=2), mat))
    return parts, t


def _aprons(w: float, d: float, z_top: float, inset: float, t: float, depth: float, mat: str) -> list:
    a = 0.022
    parts = []
    for y in (inset + (t - a) / 2, d - inset - (t + a) / 2):
        parts.append((rounded_box(inset + t, y, z_top - depth, w - 2 * (inset + t), a, depth, 0.004, steps=2), mat))
    for x in (inset + (t - a) / 2, w - inset - (t + a) / 2):
        parts.append((rounded_box(x, inset + t, z_top - depth, a, d - 2 * (inset + t), depth, 0.004, steps=2), mat))
    return parts


def table(f, rng: np.random.Generator, w: float | None = None, d: float | None = None, h: float | None = None) -> Template:
    w = draw(rng, 1.0, 1.8) if w is None else w
    d = draw(rng, 0.75, 1.0) if d is None else d
    h = draw(rng, 0.72, 0.76) if h is None else h
    top_mat = f.lib.new("wood", rng)
    leg_mat = f.lib.new("metal" if rng.uniform() < 0.35 else "wood", rng)
    top_t = draw(rng, 0.025, 0.04)
    corner = draw(rng, 0.0, 0.12) if rng.uniform() < 0.6 else 0.0
    parts = [(rounded_box(0.0, 0.0, h - top_t, w, d, top_t, 0.008, corner=max(corner, 0.008), steps=3), top_mat)]
    inset = draw(rng, 0.03, 0.06) + corner * 0.3
    legs, t = _legs(rng, w, d, h - top_t, inset, leg_mat)
    parts += legs + _aprons(w, d, h - top_t, inset, t, draw(rng, 0.08, 0.12), leg_mat)
    parts += top_objects(rng, f.lib, w, d, h, int(rng.binomial(4, f.clutter)), margin=0.15)
    return Template(f.key("table"), "table", parts)


def coffee_table(f, rng: np.random.Generator) -> Template:
    h = draw(rng, 0.40, 0.45)
    if rng.uniform() >= 0.35:
        t = table(f, rng, draw(rng, 0.8, 1.2), draw(rng, 0.5, 0.7), h)
        return Template(t.key.replace("table", "coffee-table"), "table", t.parts)
    # A round or oval top on a pedestal of three splayed legs.
    dia = draw(rng, 0.7, 0.9)
    stretch = 1.0 if rng.uniform() < 0.5 else draw(rng, 1.2, 1.5)  # oval along x
    top_mat, leg_mat = f.lib.new("wood", rng), f.lib.new("wood" if rng.uniform() < 0.6 else "metal", rng)
    r, tt = dia / 2, draw(rng, 0.025, 0.04)
    top = lathe(0.0, 0.0, [(0.0, h - tt), (r - 0.01, h - tt), (r, h - tt + 0.01), (r, h - 0.008), (r - 0.008, h),
                           (0.0, h)], 32)
    top = top.baked(translation(r * stretch, r, 0.0) @ scaling(stretch, 1.0, 1.0))
    parts = [(top, top_mat)]
    cx, cy = r * stretch, r
    for k in range(3):
        a = math.pi / 2 + 2 * math.pi * k / 3
        # The splayed rod's rounded foot reaches 2 cm below its end point: it ends that high, on the floor.
        foot = (cx + 0.8 * r * math.cos(a) * min(stretch, 1.1), cy + 0.8 * r * math.sin(a), 0.02)
        parts.append((rod(foot, (cx + 0.3 * r * math.cos(a), cy + 0.3 * r * math.sin(a), h - tt), 0.014, 8, r1=0.02), leg_mat))
    parts += top_objects(rng, f.lib, 2 * r * stretch, 2 * r, h, int(rng.binomial(3, f.clutter)), margin=0.2 * r + 0.05)
    return Template(f.key("coffee-table"), "table", parts)


def _monitor(rng: np.random.Generator, cx: float, y_back: float, z: float, mat: str) -> list:
    sw, sh = draw(rng, 0.5, 0.62), draw(rng, 0.3, 0.37)
    foot = rounded_box(cx - 0.11, y_back - 0.2, z, 0.22, 0.16, 0.012, 0.005, corner=0.03, steps=2)
    neck = rounded_box(cx - 0.025, y_back - 0.1, z + 0.01, 0.05, 0.025, 0.2, 0.006, steps=2)
    tilt = about(rot_x(-math.radians(draw(rng, 2.0, 8.0))), 0.0, y_back - 0.11, z + 0.18)
    screen = rounded_box(cx - sw / 2, y_back - 0.13, z + 0.09, sw, 0.025, sh, 0.006, corner=0.008, steps=2).baked(tilt)
    return [(foot, mat), (neck, mat), (screen, mat)]


def desk(f, rng: np.random.Generator) -> Template:
    w, d, h = draw(rng, 1.2, 1.6), draw(rng, 0.6, 0.75), draw(rng, 0.72, 0.76)
    top_mat, body = f.lib.new("wood", rng), f.lib.new("plastic", rng)
    tt = draw(rng, 0.022, 0.03)
    parts = [(rounded_box(0.0, 0.0, h - tt, w, d, tt, 0.005, corner=0.02, steps=2), top_mat)]
    side = 0.025
    drawers = rng.uniform() < 0.6
    if drawers:  # a drawer pedestal on one side, a panel leg on the other
        pw = draw(rng, 0.38, 0.45)
        handle = f.lib.new("metal", rng)
        parts.append((rounded_box(w - pw - 0.01, 0.04, 0.0, pw, d - 0.06, h - tt, 0.004, steps=2), body))
        n = 3
        fh = (h - tt - 0.06) / n
        for i in range(n):  # identical drawer fronts with bar handles
            z0 = 0.04 + i * fh
            parts.append((rounded_box(w - pw - 0.005, 0.02, z0 + 0.003, pw - 0.01, 0.02, fh - 0.006, 0.004, steps=2), body))
            hz = z0 + fh * 0.7
            hx = w - pw / 2 - 0.06
            parts.append((rod((hx, 0.018, hz), (hx + 0.12, 0.018, hz), 0.006, 8), handle))
        parts.append((rounded_box(0.01, 0.0, 0.0, side, d, h - tt, 0.004, steps=2), body))
    else:
        parts.append((rounded_box(0.01, 0.0, 0.0, side, d, h - tt, 0.004, steps=2), body))
        parts.append((rounded_box(w - 0.01 - side, 0.0, 0.0, side, d, h - tt, 0.004, steps=2), body))
    parts.append((rounded_box(0.035, d - 0.04, 0.3, w - 0.07 - (0.45 if drawers else 0.0), 0.018, h - tt - 0.32, 0.004,
                              steps=2), body))  # modesty panel
    screen = f.lib.new("plastic", rng)
    parts += _monitor(rng, w / 2, d - 0.05, h, screen)
    kb = rounded_box(w / 2 - 0.22, 0.12, h, 0.44, 0.14, 0.02, 0.006, steps=2)
    parts.append((kb.baked(about(rot_z(draw(rng, -0.12, 0.12)), w / 2, 0.19)), screen))
    parts.append((ellipsoid(w / 2 + 0.32, 0.2, h + 0.012, 0.03, 0.05, 0.016, 8, 4), screen))
    parts += top_objects(rng, f.lib, w / 2 - 0.3, d, h, int(rng.binomial(4, f.clutter)))
    return Template(f.key("desk"), "desk", parts)
