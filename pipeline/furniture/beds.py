"""Beds: legs, a frame, a headboard, a rounded mattress, a duvet over its foot end and pillows.

Sizes (metres) from European bed and mattress standards: mattresses 0.9 x 2.0
(single) or 1.4-1.8 x 2.0 (double), 0.18-0.25 thick; mattress top 0.45-0.60
above the floor; headboards 0.9-1.2 high; pillows 0.5 x 0.7 or 0.4 x 0.6,
0.10-0.15 thick.
"""

from __future__ import annotations

import math

import numpy as np

from pipeline.furniture.base import Template, draw
from pipeline.furniture.objects import pillow, upright_slab
from pipeline.shapes import cylinder, rounded_box


def bed(f, rng: np.random.Generator) -> Template:
    mattress_w = float(rng.choice([0.9, 1.4, 1.6, 1.8], p=[0.35, 0.25, 0.25, 0.15]))
    frame_t = draw(rng, 0.025, 0.05)
    w, d = mattress_w + 2 * frame_t, 2.0 + frame_t + draw(rng, 0.06, 0.09)
    wood, sheet, duvet_mat, pillow_mat = (f.lib.new("wood", rng), f.lib.new("fabric", rng),
                                          f.lib.new("fabric", rng), f.lib.new("fabric", rng))
    upholstered = rng.uniform() < 0.4
    head_mat = f.lib.new("fabric", rng) if upholstered else wood
    leg_h = draw(rng, 0.08, 0.18)
    frame_h = draw(rng, 0.16, 0.24)
    mat_t = draw(rng, 0.18, 0.25)
    head_t = draw(rng, 0.05, 0.09)
    head_h = draw(rng, 0.9, 1.2)
    y_head = d - head_t
    parts = []
    for x in (0.02, w - 0.07):
        for y in (0.02, y_head - 0.07):
            parts.append((cylinder(x + 0.025, y + 0.025, 0.0, 0.02, leg_h, 12, r_top=0.025), wood))
    parts.append((rounded_box(0.0, 0.0, leg_h, w, y_head, frame_h, 0.01, corner=0.015), wood))
    parts.append((upright_slab(0.0, y_head, 0.0, w, head_h, head_t, 0.02 if upholstered else 0.008, 0.06), head_mat))
    z_m = leg_h + frame_h - 0.05  # the mattress sits a little inside the frame
    top = z_m + mat_t
    parts.append((rounded_box(frame_t, 0.02, z_m, mattress_w, y_head - 0.03, mat_t, 0.07, corner=0.08, dome_top=0.01), sheet))
    # The duvet covers the foot end, hanging a little over the mattress edges.
    duvet_d = draw(rng, 0.55, 0.7) * (y_head - 0.03)
    parts.append((rounded_box(frame_t - 0.03, 0.0, top - 0.16, mattress_w + 0.06, duvet_d, 0.2, 0.09, corner=0.1,
                              r_bottom=0.01, dome_top=0.02), duvet_mat))  # soft, rounded where it drapes
    base = 1 if mattress_w < 1.2 else 2
    n = base + (int(rng.integers(1, 3)) if rng.uniform() < f.repetition else 0)
    pw = min(0.7, (mattress_w - 0.06) / n - 0.02)
    pd = draw(rng, 0.4, 0.5)
    lean = math.radians(draw(rng, 55.0, 75.0))  # from vertical: resting on the mattress, propped on the headboard
    pt = draw(rng, 0.10, 0.15)
    gap = (mattress_w - n * pw) / (n + 1)
    y_p = y_head - 0.02 - pd * math.sin(lean)
    for i in range(n):  # identical pillows in a row
        x = frame_t + gap + i * (pw + gap)
        parts.append((pillow(pw, pd, pt, lean, x, y_p, top + 0.02), pillow_mat))
    return Template(f.key("bed"), "bed", parts, {"pillow": n} if n > 1 else {})
