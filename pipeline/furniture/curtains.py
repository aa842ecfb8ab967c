"""Curtains: a gathered fabric panel in soft folds, hanging from a rod beside a window.

Sizes (metres) from ready-made curtains: panels gathered (drawn open) to 0.3-0.5 wide,
folds 0.10-0.16 apart and 0.04-0.08 deep, hanging from a rod 0.1-0.25 above
the window to 1-2 cm above the floor.
"""

from __future__ import annotations

import math

import numpy as np

from pipeline.furniture.base import Template, draw
from pipeline.shapes import ribbon, rod

ROD_HEIGHT_M = 2.28  # above the windows' top (2.1 m) and frame, below every ceiling (>= 2.5 m)


def curtain(f, rng: np.random.Generator) -> Template:
    w = draw(rng, 0.3, 0.5)
    folds = max(3, int(round(w / draw(rng, 0.10, 0.16))))
    depth = draw(rng, 0.04, 0.08)
    fabric, metal = f.lib.new("fabric", rng), f.lib.new("metal", rng)
    x = np.linspace(0.0, w, 8 * folds + 1)
    y = 0.012 + depth * 0.5 * (1 - np.cos(2 * math.pi * x / (w / folds)))
    t = 0.008
    z_top = ROD_HEIGHT_M - 0.03
    panel = ribbon(np.stack([x, y], axis=1), t, 0.015, z_top)
    y_rod = depth + 0.04
    parts = [(panel, fabric), (rod((-0.02, y_rod, ROD_HEIGHT_M), (w + 0.02, y_rod, ROD_HEIGHT_M), 0.012, 8), metal)]
    return Template(f.key("curtain"), "curtain", parts)
