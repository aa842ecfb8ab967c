"""Small objects: books, vases, bowls, boxes and table lamps, for tops and shelves.

Sizes (metres) from common products: paperbacks 18 x 11 cm, hardcovers up to
30 x 22 cm, 1.5-5 cm thick; vases 15-35 cm tall; bowls 15-25 cm across,
5-9 cm deep; table lamps 35-55 cm tall with 20-30 cm shades.
"""

from __future__ import annotations

import math

import numpy as np

from pipeline.furniture.base import box, draw
from pipeline.geometry import Box
from pipeline.shapes import about, lathe, merge, rod, rot_x, rot_y, rot_z, rounded_box, translation


def upright_book(x: float, y: float, z: float, thickness: float, depth: float, height: float) -> Box:
    """A book standing on a shelf, its rounded spine to the front (-y) (the fore-edge at the back is rounded too)."""
    return rounded_box(x, y, z, thickness, depth, height, 0.0, corner=0.45 * thickness, steps=2)


def leaning_book(x: float, y: float, z: float, thickness: float, depth: float, height: float, angle: float) -> Box:
    """A book leaning sideways by ``angle`` (radians, towards -x) about its lower left edge."""
    return upright_book(x, y, z, thickness, depth, height).baked(about(rot_y(-angle), x, 0.0, z))


def book_stack(rng: np.random.Generator, x: float, y: float, z: float, w: float, d: float, n: int) -> tuple[list[Box], float]:
    """``n`` books lying in a pile inside [x, x + w] x [y, y + d], each a little turned; returns parts and top height."""
    parts: list[Box] = []
    for _ in range(n):
        t = draw(rng, 0.015, 0.045)
        bw, bd = draw(rng, 0.7, 0.88) * w, draw(rng, 0.7, 0.88) * d
        b = rounded_box(x + (w - bw) / 2, y + (d - bd) / 2, z, bw, bd, t, 0.002, steps=2)
        parts.append(b.baked(about(rot_z(draw(rng, -0.1, 0.1)), x + w / 2, y + d / 2)))
        z += t
    return parts, z


def vase(cx: float, cy: float, z: float, height: float, radius: float) -> Box:
    """A vase: foot, belly, neck and lip (a surface of revolution, closed at the top)."""
    h, r = height, radius
    prof = [(0.0, z), (0.6 * r, z), (0.62 * r, z + 0.01), (r, z + 0.35 * h), (0.85 * r, z + 0.65 * h),
            (0.42 * r, z + 0.88 * h), (0.5 * r, z + h), (0.0, z + h)]
    return lathe(cx, cy, prof, 16)


def bowl(cx: float, cy: float, z: float, radius: float, depth: float) -> Box:
    """An open bowl: outer wall, rim and inner wall (a closed shell)."""
    r, h, t = radius, depth, 0.005
    prof = [(0.0, z), (0.45 * r, z), (0.85 * r, z + 0.5 * h), (r, z + h), (r - t, z + h),
            (0.85 * r - t, z + 0.5 * h), (0.45 * r - t, z + t), (0.0, z + t)]
    return lathe(cx, cy, prof, 16)


def storage_box(x: float, y: float, z: float, sx: float, sy: float, sz: float) -> Box:
    return rounded_box(x, y, z, sx, sy, sz, min(0.008, sz / 3), steps=2)


def table_lamp(cx: float, cy: float, z: float, height: float, shade_r: float) -> list[tuple[Box, str]]:
    """Base, stem and shade of a table lamp; materials "base" and "shade" are filled in by the caller."""
    base_r = 0.45 * shade_r
    base = lathe(cx, cy, [(0.0, z), (base_r, z), (base_r, z + 0.015), (0.6 * base_r, z + 0.03), (0.0, z + 0.035)], 16)
    shade_h = 0.45 * height
    z_shade = z + height - shade_h
    stem = rod((cx, cy, z + 0.03), (cx, cy, z_shade + 0.3 * shade_h), 0.008, 8)
    t = 0.004
    shade = lathe(cx, cy, [(shade_r, z_shade), (0.7 * shade_r, z + height), (0.7 * shade_r - t, z + height),
                           (shade_r - t, z_shade), (shade_r, z_shade)], 24, closed_profile=True)
    return [(base, "base"), (stem, "base"), (shade, "shade")]


def top_objects(rng: np.random.Generator, lib, w: float, d: float, z: float, count: int,
                margin: float = 0.05) -> list[tuple[Box, str]]:
    """Up to ``count`` small objects standing on a top at height z inside [margin, w - margin] x [margin, d - margin]."""
    parts: list[tuple[Box, str]] = []
    taken: list[Box] = []
    placed = 0
    for _ in range(count * 4):
        if placed >= count:
            break
        kind = ("books", "vase", "bowl", "box", "lamp")[int(rng.integers(0, 5))]
        size = {"books": (draw(rng, 0.14, 0.24), draw(rng, 0.18, 0.3)), "vase": (draw(rng, 0.1, 0.2),) * 2,
                "bowl": (draw(rng, 0.15, 0.25),) * 2, "box": (draw(rng, 0.1, 0.3), draw(rng, 0.08, 0.25)),
                "lamp": (draw(rng, 0.2, 0.3),) * 2}[kind]
        sx, sy = size
        if sx > w - 2 * margin or sy > d - 2 * margin:
            continue
        x, y = draw(rng, margin, w - margin - sx), draw(rng, margin, d - margin - sy)
        foot = box(x, y, z, sx, sy, 0.01)
        if any(foot.overlaps_xy(t, margin=0.01) for t in taken):
            continue
        taken.append(foot)
        placed += 1
        if kind == "books":
            cover = lib.new("paper", rng)
            stack, _ = book_stack(rng, x, y, z, sx, sy, int(rng.integers(1, 4)))
            parts.append((merge([(b, cover if i % 2 == 0 else lib.new("paper", rng)) for i, b in enumerate(stack)]), cover))
        elif kind == "vase":
            parts.append((vase(x + sx / 2, y + sy / 2, z, draw(rng, 0.15, 0.35), sx / 2), lib.new("tiles", rng)))
        elif kind == "bowl":
            parts.append((bowl(x + sx / 2, y + sy / 2, z, sx / 2, draw(rng, 0.05, 0.09)), lib.new("plastic", rng)))
        elif kind == "box":
            angle = draw(rng, -0.5, 0.5)
            c, s = abs(math.cos(angle)), abs(math.sin(angle))
            k = min(sx / (sx * c + sy * s), sy / (sx * s + sy * c))  # the turned box stays inside its spot
            bx, by = k * sx, k * sy
            b = storage_box(x + (sx - bx) / 2, y + (sy - by) / 2, z, bx, by, draw(rng, 0.05, 0.25))
            parts.append((b.baked(about(rot_z(angle), x + sx / 2, y + sy / 2)), lib.new("plastic", rng)))
        else:
            mats = {"base": lib.new("metal", rng), "shade": lib.new("fabric", rng)}
            parts += [(p, mats[m]) for p, m in table_lamp(x + sx / 2, y + sy / 2, z, draw(rng, 0.35, 0.55), sx / 2)]
    return parts


def pillow(sx: float, sy: float, thickness: float, lean: float, x: float, y: float, z: float) -> Box:
    """A puffy pillow (both faces domed) of sx x sy, stood up and leaning back by ``lean`` from vertical.

    Lying flat it spans [0, sx] x [0, sy]; standing, its lower edge runs along x at (y, z) and its top
    leans towards +y (``lean`` = pi / 2: lying flat again, its top towards +y).
    """
    r = min(0.45 * thickness, 0.06)
    dome = 0.3 * thickness
    core = thickness - 2 * dome
    flat = rounded_box(0.0, 0.0, -core / 2, sx, sy, core, min(r, core / 2 - 1e-4), corner=min(0.06, sx / 3),
                       dome_top=dome, dome_bottom=dome)
    a = math.pi / 2 - lean
    return flat.baked(translation(x, y, z) @ rot_x(a))


def upright_slab(x: float, y: float, z: float, w: float, h: float, t: float, r: float, corner: float) -> Box:
    """A slab standing in the x-z plane, [x, x + w] x [y, y + t] x [z, z + h], its face corners rounded by ``corner``.

    (A headboard or a chair back: the rounding a ``rounded_box`` gives vertical edges, on the face.)
    """
    flat = rounded_box(0.0, 0.0, 0.0, w, h, t, r, corner=corner)
    return flat.baked(translation(x, y + t, z) @ rot_x(math.pi / 2))
