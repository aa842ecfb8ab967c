"""Procedural furniture library, built in code from boxes (no downloaded assets).

Every builder takes an explicit numpy Generator and the scene's
``MaterialLibrary`` and returns a ``Template``: parts in the local frame of
``pipeline.geometry`` (footprint [0, w] x [0, d], front towards -y, back at
y = d, z up from the floor or, for wall-hung items, from their lower edge).
Templates that are placed several times are identical copies: that is how
the scenes get repetitive objects. ``Group`` bundles templates placed
together (a table with its chairs, a row of identical pictures).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np

from pipeline.geometry import Box, quarter_turn_box, union_box
from pipeline.materials import Material

# Mount types: against a wall on the floor, free-standing, hung on a wall, flat on the floor.
MOUNTS = ("wall", "free", "hung", "flat")


# ------------------------------------------------------------------ materials


class MaterialLibrary:
    """The scene's materials by name; builders ask it for new random materials."""

    def __init__(self) -> None:
        self.materials: dict[str, Material] = {}
        self._counter = itertools.count()

    def add(self, material: Material) -> str:
        if material.name in self.materials and self.materials[material.name] != material:
            raise ValueError(f"material {material.name!r} defined twice differently")
        self.materials[material.name] = material
        return material.name

    def new(self, kind: str, rng: np.random.Generator, scale_m: float | None = None) -> str:
        """A new material of ``kind`` with random (sRGB albedo) colours and pattern seed."""
        name = f"{kind}-{next(self._counter):03d}"
        base, accent, scale = _palette(kind, rng)
        return self.add(Material(name, kind, base, accent, scale if scale_m is None else scale_m,
                                 int(rng.integers(0, 2**31 - 1))))


def _rgb(rng: np.random.Generator, lo: tuple[float, float, float], hi: tuple[float, float, float]) -> tuple[float, float, float]:
    return tuple(float(x) for x in rng.uniform(lo, hi))  # type: ignore[return-value]


def _palette(kind: str, rng: np.random.Generator) -> tuple[tuple, tuple, float]:
    """Base colour, accent colour and pattern scale (metres) for a new material of ``kind``."""
    if kind == "paint":  # pale, slightly tinted wall paint
        grey = rng.uniform(0.72, 0.93)
        return _rgb(rng, (grey - 0.06,) * 3, (grey + 0.04,) * 3), (0.0, 0.0, 0.0), 1.0
    if kind == "wood":
        base = _rgb(rng, (0.35, 0.20, 0.09), (0.62, 0.42, 0.24))
        return base, tuple(c * rng.uniform(0.45, 0.7) for c in base), float(rng.uniform(0.1, 0.2))
    if kind == "fabric":
        base, accent = _rgb(rng, (0.1, 0.1, 0.1), (0.9, 0.9, 0.9)), _rgb(rng, (0.1, 0.1, 0.1), (0.9, 0.9, 0.9))
        return base, accent, float(rng.uniform(0.08, 0.2))
    if kind == "tiles":
        base, grout = _rgb(rng, (0.45, 0.45, 0.45), (0.95, 0.95, 0.95)), _rgb(rng, (0.15, 0.15, 0.15), (0.4, 0.4, 0.4))
        return base, grout, float(rng.uniform(0.2, 0.4))
    if kind == "rug":
        base, accent = _rgb(rng, (0.3, 0.05, 0.05), (0.9, 0.7, 0.5)), _rgb(rng, (0.05, 0.05, 0.2), (0.5, 0.5, 0.8))
        return base, accent, float(rng.uniform(0.25, 0.45))
    if kind == "poster":
        return _rgb(rng, (0.6, 0.6, 0.6), (0.98, 0.98, 0.98)), (0.0, 0.0, 0.0), 1.0
    if kind == "leaf":
        dark, light = _rgb(rng, (0.05, 0.25, 0.05), (0.2, 0.5, 0.15)), _rgb(rng, (0.15, 0.35, 0.05), (0.45, 0.65, 0.2))
        return dark, light, float(rng.uniform(0.04, 0.08))
    if kind == "books":
        return (0.5, 0.5, 0.5), _rgb(rng, (0.7, 0.6, 0.3), (0.95, 0.85, 0.5)), float(rng.uniform(0.03, 0.06))
    if kind == "plastic":
        return _rgb(rng, (0.05, 0.05, 0.05), (0.95, 0.95, 0.95)), (0.0, 0.0, 0.0), 1.0
    if kind == "metal":
        grey = rng.uniform(0.3, 0.75)
        return (grey, grey, grey * 1.02), (0.0, 0.0, 0.0), 1.0
    if kind == "emitter":
        return (1.0, 1.0, 1.0), (0.0, 0.0, 0.0), 1.0
    raise ValueError(f"no palette for material kind {kind!r}")


# ------------------------------------------------------------------ templates


@dataclass
class Template:
    """One piece of furniture in its local frame; ``key`` names identical copies."""

    key: str
    kind: str
    parts: list[tuple[Box, str]]  # (local box, material name)
    repeated_parts: dict[str, int] = field(default_factory=dict)  # e.g. {"pillow": 3}: identical parts inside

    @property
    def bounds(self) -> Box:
        return union_box([b for b, _ in self.parts])


def _b(x: float, y: float, z: float, sx: float, sy: float, sz: float) -> Box:
    return Box.from_size(x, y, z, sx, sy, sz)


class TemplateFactory:
    """Builds templates with unique keys; every random draw comes from the passed Generator."""

    def __init__(self, lib: MaterialLibrary, repetition: float, clutter: float) -> None:
        self.lib = lib
        self.repetition = repetition
        self.clutter = clutter
        self._ids = itertools.count()

    def _key(self, kind: str) -> str:
        return f"{kind}-{next(self._ids):03d}"

    def _top_clutter(self, rng: np.random.Generator, w: float, d: float, z: float, margin: float = 0.05) -> list[tuple[Box, str]]:
        """Small objects (books, boxes, vases) standing on a top at height z, inside [0, w] x [0, d]."""
        parts: list[tuple[Box, str]] = []
        n = int(rng.binomial(4, self.clutter))
        taken: list[Box] = []
        for _ in range(n * 4):
            if len(parts) >= n:
                break
            sx, sy, sz = rng.uniform(0.08, 0.3), rng.uniform(0.08, 0.25), rng.uniform(0.05, 0.3)
            if sx > w - 2 * margin or sy > d - 2 * margin:
                continue
            box = _b(rng.uniform(margin, w - margin - sx), rng.uniform(margin, d - margin - sy), z, sx, sy, sz)
            if any(box.overlaps(t, tol=-0.01) for t in taken):
                continue
            taken.append(box)
            kind = ("books", "plastic", "tiles")[int(rng.integers(0, 3))]
            parts.append((box, self.lib.new(kind, rng)))
        return parts

    # -- beds and seating

    def bed(self, rng: np.random.Generator) -> Template:
        w = float(rng.choice([0.9, rng.uniform(1.4, 1.8)]))
        d = float(rng.uniform(2.0, 2.1))
        wood, sheet, blanket, pillow_mat = (self.lib.new("wood", rng), self.lib.new("fabric", rng),
                                            self.lib.new("fabric", rng), self.lib.new("fabric", rng))
        parts = [(_b(0, 0, 0, w, d - 0.08, 0.3), wood), (_b(0, d - 0.08, 0, w, 0.08, 1.05), wood),
                 (_b(0.03, 0.03, 0.3, w - 0.06, d - 0.14, 0.22), sheet),
                 (_b(0.02, 0.02, 0.52, w - 0.04, 0.6 * d, 0.04), blanket)]
        base = 1 if w < 1.2 else 2
        n = base + (int(rng.integers(1, 3)) if rng.uniform() < self.repetition else 0)
        pw = (w - 0.1) / n - 0.03
        for i in range(n):  # identical pillows in a row
            parts.append((_b(0.05 + i * (pw + 0.03), d - 0.55, 0.52, pw, 0.42, 0.13), pillow_mat))
        return Template(self._key("bed"), "bed", parts, {"pillow": n} if n > 1 else {})

    def sofa(self, rng: np.random.Generator) -> Template:
        w, d = float(rng.uniform(1.8, 2.4)), 0.9
        cover, legs, pillow_mat = self.lib.new("fabric", rng), self.lib.new("wood", rng), self.lib.new("fabric", rng)
        parts = [(_b(x, y, 0, 0.06, 0.06, 0.1), legs) for x in (0.05, w - 0.11) for y in (0.05, d - 0.11)]
        parts += [(_b(0, 0, 0.1, w, d, 0.32), cover), (_b(0, d - 0.2, 0.42, w, 0.2, 0.43), cover),
                  (_b(0, 0, 0.42, 0.18, d - 0.2, 0.2), cover), (_b(w - 0.18, 0, 0.42, 0.18, d - 0.2, 0.2), cover)]
        seats = 2 if w < 2.1 else 3
        sw = (w - 0.36) / seats
        for i in range(seats):  # identical seat cushions
            parts.append((_b(0.18 + i * sw + 0.01, 0.02, 0.42, sw - 0.02, d - 0.24, 0.1), cover))
        n = int(rng.integers(2, 5)) if rng.uniform() < self.repetition else int(rng.integers(0, 2))
        pw = 0.4
        gap = (w - 0.36 - n * pw) / (n + 1) if n else 0.0
        for i in range(n):  # identical cushions leaning on the back
            parts.append((_b(0.18 + gap + i * (pw + gap), d - 0.36, 0.52, pw, 0.15, 0.38), pillow_mat))
        rep = {"seat-cushion": seats}
        if n > 1:
            rep["pillow"] = n
        return Template(self._key("sofa"), "sofa", parts, rep)

    def chair(self, rng: np.random.Generator) -> Template:
        w, d = 0.45, 0.47
        frame = self.lib.new("wood" if rng.uniform() < 0.6 else "metal", rng)
        seat = self.lib.new("fabric" if rng.uniform() < 0.5 else "plastic", rng)
        parts = [(_b(x, y, 0, 0.04, 0.04, 0.43), frame) for x in (0.0, w - 0.04) for y in (0.0, d - 0.04)]
        parts += [(_b(0, 0, 0.43, w, d, 0.04), seat), (_b(0, d - 0.04, 0.47, w, 0.04, 0.45), frame)]
        return Template(self._key("chair"), "chair", parts)

    # -- tables and storage

    def table(self, rng: np.random.Generator, w: float | None = None, d: float | None = None, h: float = 0.74) -> Template:
        w = float(rng.uniform(1.0, 1.8)) if w is None else w
        d = float(rng.uniform(0.75, 1.0)) if d is None else d
        top = self.lib.new("wood", rng)
        legs = self.lib.new("metal" if rng.uniform() < 0.4 else "wood", rng)
        parts = [(_b(x, y, 0, 0.06, 0.06, h - 0.04), legs) for x in (0.04, w - 0.1) for y in (0.04, d - 0.1)]
        parts.append((_b(0, 0, h - 0.04, w, d, 0.04), top))
        parts += self._top_clutter(rng, w, d, h, margin=0.15)
        return Template(self._key("table"), "table", parts)

    def coffee_table(self, rng: np.random.Generator) -> Template:
        t = self.table(rng, float(rng.uniform(0.8, 1.2)), float(rng.uniform(0.5, 0.7)), h=0.42)
        return Template(t.key.replace("table", "coffee-table"), "table", t.parts)

    def desk(self, rng: np.random.Generator) -> Template:
        w, d, h = float(rng.uniform(1.2, 1.5)), 0.65, 0.75
        top, body = self.lib.new("wood", rng), self.lib.new("plastic", rng)
        parts = [(_b(0, 0, 0, 0.03, d, h - 0.03), body), (_b(w - 0.03, 0, 0, 0.03, d, h - 0.03), body),
                 (_b(0.03, d - 0.03, 0.3, w - 0.06, 0.03, h - 0.33), body), (_b(0, 0, h - 0.03, w, d, 0.03), top)]
        screen = self.lib.new("plastic", rng)
        parts += [(_b(w / 2 - 0.1, d - 0.25, h, 0.2, 0.15, 0.02), screen),  # monitor foot, neck, screen
                  (_b(w / 2 - 0.03, d - 0.18, h + 0.02, 0.06, 0.03, 0.15), screen),
                  (_b(w / 2 - 0.3, d - 0.2, h + 0.15, 0.6, 0.03, 0.35), screen)]
        parts += self._top_clutter(rng, w / 2 - 0.32, d, h)
        return Template(self._key("desk"), "desk", parts)

    def shelf(self, rng: np.random.Generator) -> Template:
        w, d, h = float(rng.uniform(0.8, 1.2)), 0.32, float(rng.uniform(1.7, 2.0))
        wood = self.lib.new("wood", rng)
        t = 0.025
        parts = [(_b(0, 0, 0, t, d, h), wood), (_b(w - t, 0, 0, t, d, h), wood), (_b(t, d - 0.01, 0, w - 2 * t, 0.01, h), wood)]
        levels = int(round(h / 0.38))
        pitch = (h - t) / levels
        grid = rng.uniform() < self.repetition
        box_mat = self.lib.new("plastic", rng)
        cols = int((w - 2 * t) // 0.3)
        rep: dict[str, int] = {}
        for i in range(levels + 1):
            parts.append((_b(t, 0, i * pitch, w - 2 * t, d - 0.01, t), wood))
            if i == levels:
                break
            z0, room_h = i * pitch + t, pitch - t - 0.04
            if grid and cols >= 1:  # a grid of identical storage boxes
                bw = (w - 2 * t) / cols - 0.02
                for c in range(cols):
                    parts.append((_b(t + 0.01 + c * (bw + 0.02), 0.03, z0, bw, d - 0.06, room_h * 0.8), box_mat))
                rep["storage-box"] = rep.get("storage-box", 0) + cols
            else:
                fill = float(rng.uniform(0.4, 0.95))
                parts.append((_b(t + 0.01, 0.05, z0, (w - 2 * t - 0.02) * fill, d - 0.08, room_h * rng.uniform(0.6, 0.9)),
                              self.lib.new("books", rng)))
        return Template(self._key("shelf"), "shelf", parts, rep)

    def cabinet(self, rng: np.random.Generator, tall: bool = False) -> Template:
        doors = int(rng.integers(2, 5)) if not tall else int(rng.integers(2, 4))
        dw = float(rng.uniform(0.4, 0.5))
        w, d, h = doors * dw, (0.6 if tall else 0.45), (float(rng.uniform(1.9, 2.1)) if tall else float(rng.uniform(0.75, 0.9)))
        body = self.lib.new("wood" if rng.uniform() < 0.5 else "plastic", rng)
        front, knob = self.lib.new("plastic" if rng.uniform() < 0.5 else "wood", rng), self.lib.new("metal", rng)
        parts = [(_b(0, 0.04, 0, w, d - 0.04, h), body)]
        for i in range(doors):  # identical door fronts with knobs in front of them
            parts.append((_b(i * dw + 0.005, 0.02, 0.05, dw - 0.01, 0.02, h - 0.07), front))
            kx = i * dw + (dw - 0.06 if i % 2 == 0 else 0.03)
            parts.append((_b(kx, 0.0, h * (0.5 if tall else 0.75), 0.03, 0.02, 0.03), knob))
        if not tall:
            parts += self._top_clutter(rng, w, d, h)
        kind = "wardrobe" if tall else "cabinet"
        return Template(self._key(kind), kind, parts, {"door": doors})

    # -- architecture-like and decoration

    def pillar(self, rng: np.random.Generator, height: float) -> Template:
        s = float(rng.uniform(0.3, 0.42))
        mat = self.lib.new("paint" if rng.uniform() < 0.7 else "tiles", rng)
        return Template(self._key("pillar"), "pillar", [(_b(0, 0, 0, s, s, height), mat)])

    def lamp(self, rng: np.random.Generator) -> Template:
        metal, shade = self.lib.new("metal", rng), self.lib.new("fabric", rng)
        h = float(rng.uniform(1.4, 1.7))
        return Template(self._key("lamp"), "lamp", [(_b(0.05, 0.05, 0, 0.3, 0.3, 0.03), metal),
                                                    (_b(0.185, 0.185, 0.03, 0.03, 0.03, h - 0.33), metal),
                                                    (_b(0.0, 0.0, h - 0.3, 0.4, 0.4, 0.3), shade)])

    def plant(self, rng: np.random.Generator) -> Template:
        s = float(rng.uniform(0.3, 0.45))
        pot, leaf = self.lib.new("plastic" if rng.uniform() < 0.5 else "tiles", rng), self.lib.new("leaf", rng)
        parts = [(_b(0, 0, 0, s, s, 0.35), pot)]
        for _ in range(int(rng.integers(5, 10))):  # foliage: random leafy blocks inside the pot's footprint
            sx, sy, sz = rng.uniform(0.1, s), rng.uniform(0.1, s), rng.uniform(0.15, 0.5)
            parts.append((_b(rng.uniform(0, s - sx), rng.uniform(0, s - sy), rng.uniform(0.35, 0.9), sx, sy, sz), leaf))
        return Template(self._key("plant"), "plant", parts)

    def picture(self, rng: np.random.Generator) -> Template:
        """A framed poster; local z from its lower edge (the placer lifts it to hanging height)."""
        w, h = float(rng.uniform(0.4, 0.9)), float(rng.uniform(0.3, 0.7))
        frame = self.lib.new("wood" if rng.uniform() < 0.5 else "metal", rng)
        poster = self.lib.new("poster", rng, scale_m=max(w, h))
        return Template(self._key("picture"), "picture", [(_b(0, 0.006, 0, w, 0.03, h), frame),
                                                          (_b(0.04, 0, 0.04, w - 0.08, 0.006, h - 0.08), poster)])

    def rug(self, rng: np.random.Generator) -> Template:
        w, d = float(rng.uniform(1.2, 2.2)), float(rng.uniform(0.9, 1.6))
        return Template(self._key("rug"), "rug", [(_b(0, 0, 0, w, d, 0.01), self.lib.new("rug", rng))])


# ------------------------------------------------------------------ groups


@dataclass
class Member:
    template: Template
    offset: tuple[float, float, float]  # of the template's (turned) footprint corner in the group frame
    turns: int = 0  # quarter turns of the template inside the group


@dataclass
class Group:
    """Templates placed together; ``mount`` says how the group is placed (see MOUNTS)."""

    kind: str
    mount: str
    members: list[Member]

    def __post_init__(self) -> None:
        if self.mount not in MOUNTS:
            raise ValueError(f"group {self.kind!r}: unknown mount {self.mount!r}")

    def member_parts(self) -> list[list[tuple[Box, str]]]:
        """Each member's parts in the group frame."""
        out = []
        for m in self.members:
            b = m.template.bounds
            w, d = b.size[0], b.size[1]
            # Anchor the template's footprint at the origin before turning it.
            parts = [(quarter_turn_box(box.translated(-b.lo[0], -b.lo[1]), m.turns, w, d).translated(*m.offset), mat)
                     for box, mat in m.template.parts]
            out.append(parts)
        return out

    @property
    def bounds(self) -> Box:
        return union_box([b for parts in self.member_parts() for b, _ in parts])


def single(template: Template, mount: str) -> Group:
    return Group(template.kind, mount, [Member(template, (0.0, 0.0, 0.0))])


def dining_set(factory: TemplateFactory, rng: np.random.Generator) -> Group:
    """A table with identical chairs along its long sides, facing it."""
    table = factory.table(rng)
    chair = factory.chair(rng)
    tw, td = table.bounds.hi[0], table.bounds.hi[1]
    per_side = max(1, int(tw // 0.6))
    gap = 0.08  # chairs stand clear of the table top
    cw, cd = chair.bounds.hi[0], chair.bounds.hi[1]
    y_front = cd + gap  # table's offset so chairs fit in front
    members = [Member(table, (0.0, y_front, 0.0))]
    pitch = tw / per_side
    for i in range(per_side):
        x = i * pitch + (pitch - cw) / 2
        members.append(Member(chair, (x, 0.0, 0.0), turns=2))  # faces +y, towards the table
        members.append(Member(chair, (x, y_front + td + gap, 0.0), turns=0))  # faces -y
    return Group("dining-set", "free", members)


def picture_row(factory: TemplateFactory, rng: np.random.Generator, count: int) -> Group:
    """``count`` identical pictures side by side (the repeated-drawings challenge)."""
    pic = factory.picture(rng)
    w = pic.bounds.hi[0]
    spacing = float(rng.uniform(0.15, 0.4))
    return Group("picture", "hung", [Member(pic, (i * (w + spacing), 0.0, 0.0)) for i in range(count)])


def pillar_row(factory: TemplateFactory, rng: np.random.Generator, count: int, height: float) -> Group:
    """``count`` identical pillars in a straight row, 1.4-2.0 m apart (the repeated-pillars challenge)."""
    pillar = factory.pillar(rng, height)
    pitch = float(rng.uniform(1.4, 2.0))
    return Group("pillar", "free", [Member(pillar, (i * pitch, 0.0, 0.0)) for i in range(count)])
