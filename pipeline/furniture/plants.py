"""Potted plants: a tapered pot with a rim, soil, stems splaying out and drooping leaves.

Sizes (metres) from nursery pots and house plants: pots 0.25-0.40 across and
0.22-0.38 high; plants 0.6-1.3 tall; leaves 0.15-0.30 long, 0.05-0.10 wide.
"""

from __future__ import annotations

import math

import numpy as np

from pipeline.furniture.base import Template, draw
from pipeline.shapes import cylinder, ellipsoid, lathe, merge, rod, rot_y, rot_z, translation


def plant(f, rng: np.random.Generator) -> Template:
    rt = draw(rng, 0.125, 0.2)  # pot radius at the rim
    ph = draw(rng, 0.22, 0.38)
    pot_mat = f.lib.new("plastic" if rng.uniform() < 0.5 else "tiles", rng)
    soil, leaf, stem_mat = f.lib.new("wood", rng), f.lib.new("leaf", rng), f.lib.new("leaf", rng)
    spread = draw(rng, 0.3, 0.45)  # how far leaves reach from the axis
    c = spread + 0.05  # the footprint is [0, 2c]^2
    rb, lip = draw(rng, 0.7, 0.85) * rt, 0.012
    pot = lathe(c, c, [(0.0, 0.0), (rb, 0.0), (rt, ph - 0.03), (rt + lip, ph - 0.03), (rt + lip, ph), (rt - 0.008, ph),
                       (rt - 0.01, ph - 0.05), (0.0, ph - 0.05)], 24)
    parts = [(pot, pot_mat), (cylinder(c, c, ph - 0.055, rt - 0.012, 0.02, 24), soil)]
    stalks, blades = [], []
    stems = int(rng.integers(5, 10))
    height = draw(rng, 0.6, 1.3)
    for k in range(stems):
        a = 2 * math.pi * (k + rng.uniform(-0.3, 0.3)) / stems
        lean = math.radians(draw(rng, 5.0, 30.0))
        length = draw(rng, 0.5, 1.0) * (height - ph)
        r0 = draw(rng, 0.0, 0.4) * rt
        base = (c + r0 * math.cos(a), c + r0 * math.sin(a), ph - 0.04)
        tip = (base[0] + length * math.sin(lean) * math.cos(a), base[1] + length * math.sin(lean) * math.sin(a),
               base[2] + length * math.cos(lean))
        stalks.append((rod(base, tip, 0.006, 8, r1=0.003), stem_mat))
        for j in range(int(rng.integers(4, 8))):  # leaves along the stem's upper half, drooping outwards
            t = 1.0 - 0.09 * j
            at = tuple(base[i] + (tip[i] - base[i]) * t for i in range(3))
            ll, lw = draw(rng, 0.15, 0.30), draw(rng, 0.05, 0.10)
            yaw = a + draw(rng, -0.9, 0.9)
            droop = math.radians(draw(rng, -20.0, 45.0))  # leaf pitch below horizontal
            reach = min(ll, spread - math.hypot(at[0] - c, at[1] - c))
            if reach < 0.06:
                continue
            blade = ellipsoid(reach / 2, 0.0, 0.0, reach / 2, lw / 2, 0.004, 8, 4)
            m = translation(*at) @ rot_z(yaw) @ rot_y(droop)
            blades.append((blade.baked(m), leaf))
    parts += [(merge(stalks), stem_mat), (merge(blades), leaf)]  # the foliage as two parts
    return Template(f.key("plant"), "plant", parts, {})
