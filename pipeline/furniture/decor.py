"""Pictures, rugs and pillars.

Sizes (metres): framed prints 0.4-0.9 x 0.3-0.7 with 25-45 mm mouldings;
rugs 1.2-2.2 x 0.9-1.6, 10 mm thick; pillars 0.30-0.42 across.
"""

from __future__ import annotations

import numpy as np

from pipeline.furniture.base import Template, box, draw
from pipeline.shapes import cylinder, rounded_box


def picture(f, rng: np.random.Generator) -> Template:
    """A framed poster; local z from its lower edge (the placer lifts it to hanging height)."""
    w, h = draw(rng, 0.4, 0.9), draw(rng, 0.3, 0.7)
    frame = f.lib.new("wood" if rng.uniform() < 0.5 else "metal", rng)
    poster = f.lib.new("poster", rng, scale_m=max(w, h))
    m, dep = draw(rng, 0.025, 0.045), 0.03
    r = 0.006
    parts = [(rounded_box(0.0, 0.0, 0.0, w, dep, m, r, steps=2), frame),
             (rounded_box(0.0, 0.0, h - m, w, dep, m, r, steps=2), frame),
             (rounded_box(0.0, 0.0, m, m, dep, h - 2 * m, r, steps=2), frame),
             (rounded_box(w - m, 0.0, m, m, dep, h - 2 * m, r, steps=2), frame),
             (box(m, 0.008, m, w - 2 * m, 0.006, h - 2 * m), poster),  # recessed behind the moulding's face
             (box(m, 0.014, m, w - 2 * m, dep - 0.014, h - 2 * m), frame)]
    return Template(f.key("picture"), "picture", parts)


def rug(f, rng: np.random.Generator) -> Template:
    w, d = draw(rng, 1.2, 2.2), draw(rng, 0.9, 1.6)
    return Template(f.key("rug"), "rug", [(rounded_box(0.0, 0.0, 0.0, w, d, 0.01, 0.003, corner=0.02, steps=2),
                                           f.lib.new("rug", rng))])


def pillar(f, rng: np.random.Generator, height: float) -> Template:
    s = draw(rng, 0.3, 0.42)
    mat = f.lib.new("paint" if rng.uniform() < 0.7 else "tiles", rng)
    if rng.uniform() < 0.5:  # a round column
        return Template(f.key("pillar"), "pillar", [(cylinder(s / 2, s / 2, 0.0, s / 2, height, 24), mat)])
    return Template(f.key("pillar"), "pillar", [(box(0, 0, 0, s, s, height), mat)])
