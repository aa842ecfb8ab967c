"""Bookcases: sides, boards and a back panel, filled with rows of books, leaning books, objects or storage boxes.

Sizes (metres) from bookcase catalogues: 1.7-2.0 high, 0.8-1.2 wide,
0.28-0.35 deep, boards 18-25 mm, 0.30-0.40 between boards; books 0.17-0.30
high, 15-50 mm thick, 0.11-0.22 deep.
"""

from __future__ import annotations

import math

import numpy as np

from pipeline.furniture.base import Template, draw
from pipeline.furniture.objects import book_stack, bowl, leaning_book, storage_box, upright_book, vase
from pipeline.shapes import about, merge, rot_z, rounded_box


def _book_row(f, rng: np.random.Generator, x0: float, x1: float, z: float, d: float, clear: float,
              covers: list[str]) -> list:
    """Books standing from x0 towards x1 on a board at height z; some rows end in a leaning book."""
    parts = []
    x = x0
    while True:
        t, h = draw(rng, 0.015, 0.05), min(draw(rng, 0.17, 0.30), clear - 0.01)
        depth = min(draw(rng, 0.11, 0.22), d - 0.03)
        if x + t > x1:
            break
        parts.append((upright_book(x, d - 0.015 - depth, z, t, depth, h), covers[int(rng.integers(0, len(covers)))]))
        x += t + (0.002 if rng.uniform() < 0.7 else draw(rng, 0.003, 0.01))
    if parts and rng.uniform() < 0.5:  # a leaning book against the last one
        t, h = draw(rng, 0.015, 0.035), min(draw(rng, 0.17, 0.28), clear - 0.02)
        angle = math.radians(draw(rng, 12.0, 25.0))
        room = x1 - x
        if room > t + h * math.sin(angle) + 0.01:
            depth = min(draw(rng, 0.11, 0.2), d - 0.03)
            parts.append((leaning_book(x + h * math.sin(angle), d - 0.015 - depth, z, t, depth, h, angle),
                          covers[int(rng.integers(0, len(covers)))]))
    return parts


def shelf(f, rng: np.random.Generator) -> Template:
    w, d, h = draw(rng, 0.8, 1.2), draw(rng, 0.28, 0.35), draw(rng, 1.7, 2.0)
    wood = f.lib.new("wood", rng)
    t = draw(rng, 0.018, 0.025)
    parts = [(rounded_box(0.0, 0.0, 0.0, t, d, h, 0.003, steps=2), wood),
             (rounded_box(w - t, 0.0, 0.0, t, d, h, 0.003, steps=2), wood),
             (rounded_box(t, d - 0.008, 0.0, w - 2 * t, 0.008, h - t, 0.002, steps=2), wood)]
    levels = max(3, int(round(h / draw(rng, 0.33, 0.40))))
    pitch = (h - t) / levels
    grid = rng.uniform() < f.repetition
    box_mat = f.lib.new("plastic", rng)
    covers = [f.lib.new("paper", rng) for _ in range(int(rng.integers(3, 7)))]
    cols = int((w - 2 * t) // 0.3)
    rep: dict[str, int] = {}
    inner = w - 2 * t
    for i in range(levels + 1):
        z = i * pitch
        parts.append((rounded_box(t, 0.0, z, inner, d - 0.008, t, 0.003, steps=2), wood))
        if i == levels:
            break
        z0, clear = z + t, pitch - t
        if grid and cols >= 1 and i % 2 == 1:  # a row of identical storage boxes
            bw = inner / cols - 0.02
            for c in range(cols):
                parts.append((storage_box(t + 0.01 + c * (bw + 0.02), 0.03, z0, bw, d - 0.06, clear * 0.8), box_mat))
            rep["storage-box"] = rep.get("storage-box", 0) + cols
            continue
        fill = draw(rng, 0.45, 0.95)
        split = t + 0.01 + inner * fill
        row = _book_row(f, rng, t + 0.005, split, z0, d, clear, covers)
        if row:
            parts.append((merge(row), covers[0]))  # one part per row: each book keeps its cover
        free = w - t - split
        if free > 0.2 and rng.uniform() < 0.4:  # a pile of books lying beside the row, turned a little
            fw, fd = min(free - 0.04, 0.24), d - 0.04
            yaw = draw(rng, 0.2, 0.35) * (1 if rng.uniform() < 0.5 else -1)
            c, sn = math.cos(yaw), abs(math.sin(yaw))
            k = min(fw / (fw * c + fd * sn), fd / (fw * sn + fd * c))  # the turned pile stays on the board
            px, py = split + (free - k * fw) / 2, 0.02 + (fd - k * fd) / 2
            pile, _ = book_stack(rng, px, py, z0, k * fw, k * fd, int(rng.integers(2, 5)))
            cx, cy = px + k * fw / 2, py + k * fd / 2
            parts.append((merge([(b.baked(about(rot_z(yaw), cx, cy)), covers[int(rng.integers(0, len(covers)))])
                                 for b in pile]), covers[0]))
        elif free > 0.14 and rng.uniform() < 0.6:  # an object beside the books
            r = min(free / 2 - 0.02, 0.09, d / 2 - 0.03)
            cx, cy = split + free / 2, d / 2
            if r > 0.04:
                obj = (vase(cx, cy, z0, min(clear - 0.03, draw(rng, 0.15, 0.3)), r) if rng.uniform() < 0.5
                       else bowl(cx, cy, z0, r, min(0.08, clear - 0.02)))
                parts.append((obj, f.lib.new("tiles" if rng.uniform() < 0.5 else "plastic", rng)))
    return Template(f.key("shelf"), "shelf", parts, rep)
