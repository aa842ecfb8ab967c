"""Groups: templates placed together by function (a bed with its nightstands, a desk with its chair, a sofa
facing its coffee table, a table with its chairs, a kitchen run; rows of pictures or pillars).

A member sits at ``offset`` (its quarter-turned footprint's corner in the
group frame) and may be turned by ``yaw`` about its footprint's centre:
chairs pulled out at natural angles. A group's own ``yaw_deg`` lets the
placer turn the whole group (an armchair angled into the room).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pipeline.furniture.base import MOUNTS, Template, draw
from pipeline.geometry import Box, union_box
from pipeline.shapes import as_solid, rotate_part, turn_part

WINDOW_SPOTS = ("beside", "below")  # where a window-mounted group goes


@dataclass
class Member:
    template: Template
    offset: tuple[float, float, float]  # of the template's (turned) footprint corner in the group frame
    turns: int = 0  # quarter turns of the template inside the group
    yaw: float = 0.0  # then a turn (radians, counter-clockwise from above) about the footprint's centre


@dataclass
class Group:
    """Templates placed together; ``mount`` says how the group is placed (see MOUNTS)."""

    kind: str
    mount: str
    members: list[Member]
    yaw_deg: float = 0.0  # free groups: the placer turns the group by up to this much either way
    window_spot: str = "beside"  # window groups: beside the window (curtains) or below it (radiators)
    fallback: "Group | None" = None  # placed instead when this group finds no spot (a bed without its nightstands)

    def __post_init__(self) -> None:
        if self.mount not in MOUNTS:
            raise ValueError(f"group {self.kind!r}: unknown mount {self.mount!r}")
        if self.window_spot not in WINDOW_SPOTS:
            raise ValueError(f"group {self.kind!r}: unknown window spot {self.window_spot!r}")

    def member_parts(self) -> list[list[tuple[Box, str]]]:
        """Each member's parts in the group frame (computed once for the members' current placement)."""
        key = tuple((id(m.template), m.offset, m.turns, m.yaw) for m in self.members)
        cached = self.__dict__.get("_parts")
        if cached is None or cached[0] != key:
            cached = (key, [_member_parts(m) for m in self.members])
            self.__dict__["_parts"] = cached
        return cached[1]

    @property
    def bounds(self) -> Box:
        return union_box([b for parts in self.member_parts() for b, _ in parts])


def _member_parts(m: Member) -> list[tuple[Box, str]]:
    b = m.template.bounds
    w, d = b.size[0], b.size[1]
    src = m.template.parts
    if m.yaw:
        src = [(as_solid(p), mat) for p, mat in src]  # in the template frame: every copy shares the points
    # Anchor the template's footprint at the origin before turning it.
    parts = [(turn_part(p.translated(-b.lo[0], -b.lo[1]), m.turns, w, d).translated(*m.offset), mat) for p, mat in src]
    if m.yaw:
        tw, td = (w, d) if m.turns % 2 == 0 else (d, w)
        cx, cy = m.offset[0] + tw / 2, m.offset[1] + td / 2
        parts = [(rotate_part(p, m.yaw, cx, cy), mat) for p, mat in parts]
    return parts


def _clear(members: list[Member], i: int, parts: dict[int, list]) -> bool:
    """Member i's parts touch no part of another member (the placer checks objects against each other).

    ``parts`` caches the other members' parts by index.
    """
    mine = _member_parts(members[i])
    mb = union_box([p for p, _ in mine])
    for j, other in enumerate(members):
        if j == i:
            continue
        if j not in parts:
            parts[j] = _member_parts(other)
        theirs = parts[j]
        if not mb.overlaps(union_box([p for p, _ in theirs])):
            continue
        if any(a.overlaps(o) for a, _ in mine for o, _ in theirs):
            return False
    return True


def single(template: Template, mount: str, yaw_deg: float = 0.0, window_spot: str = "beside") -> Group:
    return Group(template.kind, mount, [Member(template, (0.0, 0.0, 0.0))], yaw_deg, window_spot)


def _turned_out(members: list[Member], i: int, rng: np.random.Generator, max_deg: float, parts: dict[int, list]) -> None:
    """Give member i a natural angle, straightening it again where it would touch a neighbour."""
    angle = math.radians(draw(rng, 0.3 * max_deg, max_deg)) * (1.0 if rng.uniform() < 0.5 else -1.0)
    for scale in (1.0, 0.5, 0.0):
        members[i].yaw = scale * angle
        if scale == 0.0 or _clear(members, i, parts):
            break
    parts.pop(i, None)


def dining_set(factory, rng: np.random.Generator) -> Group:
    """A table with identical chairs along its long sides, facing it, pulled out and turned a little."""
    table = factory.table(rng)
    chair = factory.chair(rng) if rng.uniform() < 0.85 else factory.stool(rng)
    tw, td = table.bounds.size[0], table.bounds.size[1]
    per_side = max(1, int(tw // 0.6))
    gap = 0.08  # chairs stand clear of the table top
    cw, cd = chair.bounds.size[0], chair.bounds.size[1]
    pull = 0.12  # room for the chairs to be pulled out
    y_front = cd + gap + pull  # table's offset so chairs fit in front
    members = [Member(table, (0.0, y_front, 0.0))]
    pitch = tw / per_side
    for i in range(per_side):
        x = i * pitch + (pitch - cw) / 2
        members.append(Member(chair, (x, draw(rng, 0.0, pull), 0.0), turns=2))  # faces +y, towards the table
        members.append(Member(chair, (x, y_front + td + gap + draw(rng, 0.0, pull), 0.0), turns=0))  # faces -y
    parts: dict[int, list] = {}
    for i in range(1, len(members)):
        _turned_out(members, i, rng, 20.0, parts)
    return Group("dining-set", "free", members)


def desk_set(factory, rng: np.random.Generator, desk: Template | None = None) -> Group:
    """A desk against the wall with its chair in front, pulled out and turned."""
    desk = factory.desk(rng) if desk is None else desk
    chair = factory.office_chair(rng) if rng.uniform() < 0.6 else factory.chair(rng)
    dw = desk.bounds.size[0]
    cw, cd = chair.bounds.size[0], chair.bounds.size[1]
    y_desk = cd + draw(rng, 0.08, 0.25)
    members = [Member(desk, (0.0, y_desk, 0.0)),
               Member(chair, (dw / 2 - cw / 2 + draw(rng, -0.15, 0.15), 0.0, 0.0), turns=2)]
    _turned_out(members, 1, rng, 35.0, {})
    return Group("desk", "wall", members)


def bed_set(factory, rng: np.random.Generator) -> Group:
    """A bed with identical nightstands beside its head end (one or both sides)."""
    bed = factory.bed(rng)
    stand = factory.nightstand(rng)
    bw, bd = bed.bounds.size[0], bed.bounds.size[1]
    sw, sd = stand.bounds.size[0], stand.bounds.size[1]
    gap = draw(rng, 0.02, 0.08)
    both = rng.uniform() < 0.7
    x_bed = sw + gap
    members = [Member(bed, (x_bed, 0.0, 0.0)), Member(stand, (0.0, bd - sd, 0.0))]
    if both:
        members.append(Member(stand, (x_bed + bw + gap, bd - sd, 0.0)))
    return Group("bed", "wall", members, fallback=single(bed, "wall"))


def lounge_set(factory, rng: np.random.Generator) -> Group:
    """A sofa against the wall facing a coffee table 0.35-0.50 m in front of it (the knee space people
    leave), centred on it; half the time an armchair beside the sofa's end faces the table too. Where that
    finds no spot, the sofa and table alone, then the sofa alone."""
    sofa, table = factory.sofa(rng), factory.coffee_table(rng)
    gap = draw(rng, 0.35, 0.5)
    arm = factory.armchair(rng) if rng.uniform() < 0.5 else None
    plain = _lounge(sofa, table, gap, None, 0.0)
    plain.fallback = single(sofa, "wall")
    if arm is None:
        return plain
    g = _lounge(sofa, table, gap, arm, draw(rng, 0.1, 0.2))
    _turned_out(g.members, 0, rng, 20.0, {})
    g.fallback = plain
    return g


def _lounge(sofa: Template, table: Template, gap: float, arm: Template | None, arm_gap: float) -> Group:
    sw = sofa.bounds.size[0]
    tw, td = table.bounds.size[0], table.bounds.size[1]
    x_sofa = 0.0
    members = []
    if arm is not None:
        aw, ad = arm.bounds.size[0], arm.bounds.size[1]
        x_sofa = ad + arm_gap
        # A quarter turn faces it along +x, towards the table; centred on the table's depth.
        members.append(Member(arm, (0.0, td / 2 - aw / 2, 0.0), turns=1))
    members += [Member(table, (x_sofa + (sw - tw) / 2, 0.0, 0.0)), Member(sofa, (x_sofa, td + gap, 0.0))]
    return Group("lounge", "wall", members)


def kitchen_set(factory, rng: np.random.Generator, units: int) -> Group:
    """A kitchen run of ``units`` base units against a wall; a shorter run where the wall is too short."""
    short = single(factory.kitchen(rng, max(2, units - 2)), "wall") if units > 3 else None
    g = single(factory.kitchen(rng, units), "wall")
    g.fallback = short
    return g


def picture_row(factory, rng: np.random.Generator, count: int) -> Group:
    """``count`` identical pictures side by side (the repeated-drawings challenge)."""
    pic = factory.picture(rng)
    w = pic.bounds.hi[0]
    spacing = float(rng.uniform(0.15, 0.4))
    return Group("picture", "hung", [Member(pic, (i * (w + spacing), 0.0, 0.0)) for i in range(count)])


def pillar_row(factory, rng: np.random.Generator, count: int, height: float) -> Group:
    """``count`` identical pillars in a straight row, 1.4-2.0 m apart (the repeated-pillars challenge)."""
    pillar = factory.pillar(rng, height)
    pitch = float(rng.uniform(1.4, 2.0))
    return Group("pillar", "free", [Member(pillar, (i * pitch, 0.0, 0.0)) for i in range(count)])
