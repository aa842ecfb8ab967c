"""Floor lamps: a weighted round base, a pole and a fabric shade (a thin conical shell).

Sizes (metres) from lighting catalogues: 1.4-1.8 high, bases 0.25-0.32
across, shades 0.35-0.45 across at the bottom and 0.25-0.35 high.
"""

from __future__ import annotations

import numpy as np

from pipeline.furniture.base import Template, draw
from pipeline.shapes import cylinder, ellipsoid, lathe


def lamp(f, rng: np.random.Generator) -> Template:
    metal, shade_mat = f.lib.new("metal", rng), f.lib.new("fabric", rng)
    h = draw(rng, 1.4, 1.8)
    rb = draw(rng, 0.125, 0.16)
    rs = draw(rng, 0.175, 0.225)
    sh = draw(rng, 0.25, 0.35)
    c = rs  # the footprint is the shade's: [0, 2 rs]^2
    base = lathe(c, c, [(0.0, 0.0), (rb, 0.0), (rb, 0.012), (rb - 0.015, 0.03), (0.03, 0.04), (0.0, 0.042)], 24)
    z_shade = h - sh
    pole = cylinder(c, c, 0.04, 0.011, z_shade + 0.4 * sh - 0.04, 12)
    bulb = ellipsoid(c, c, z_shade + 0.45 * sh, 0.03, 0.03, 0.04, 8, 4)
    t = 0.004
    top_r = rs * draw(rng, 0.6, 0.85)
    shade = lathe(c, c, [(rs, z_shade), (top_r, h), (top_r - t, h), (rs - t, z_shade), (rs, z_shade)], 32,
                  closed_profile=True)
    return Template(f.key("lamp"), "lamp", [(base, metal), (pole, metal), (bulb, shade_mat), (shade, shade_mat)])
