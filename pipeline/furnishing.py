"""Furnishing rooms: which furniture a room gets, and placing it without intersections.

Furniture goes by function: a bed with its head against a wall and nightstands beside it, a desk against
a wall with its chair in front facing it, a sofa against a wall facing a coffee table, a kitchen run along
a wall of an open-plan room's kitchen part with the dining table there; a corridor gets only what leaves it
passable (pictures, a runner). Each piece stands in one cell of its room (an L-shaped or open-plan room
has two); the room's main piece goes in its largest cell.

Placement rules (all boxes world frame, metres):

* wall groups stand with their back against a wall, clear of the skirting;
  hung groups (pictures) hang flat on a wall at eye height; window groups
  hang beside a window (curtains) or stand below its sill (radiators), in
  the room's windows only;
* free-standing groups (tables with chairs, pillars) keep
  ``furniture_clearance_m`` from walls and from every other piece, so the
  agent can walk around them; they are placed right after the room's main
  piece (bed, sofa, desk), as they need the most room; a group with a
  ``yaw_deg`` is turned by up to that angle (an armchair angled into the room);
* flat groups (rugs) may lie anywhere their footprint touches no other part;
* nothing enters a doorway's keep-out box (the opening, its casings and
  ``doorway_clearance_m`` into each room) nor stands or hangs in front of a
  window; wall pieces stand only where there is wall (never across the open
  join of a room's two cells), and the middle ``JOIN_PASSAGE_M`` of a join
  stays free ``doorway_clearance_m`` deep on both sides;
* no part of one object overlaps a part of another (touching is allowed).

Parts are boxes or curved solids; every test uses their axis-aligned bounding
boxes, which for turned pieces is conservative. The traversable map is
computed from the meshed triangles, so it sees turned footprints exactly.

A group that finds no valid spot in its tries gives way to its fallback (a
bed without its nightstands, a sofa without its table), placed anywhere in the
room, or is left out; the plan records only what was placed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from aclkit.recipe import SceneParams
from pipeline.floorplan import SIDES, SKIRTING_DEPTH_M, WINDOW_FRAME_M, FloorPlan, Join, Room
from pipeline.furniture import (Group, TemplateFactory, bed_set, desk_set, dining_set, kitchen_set, lounge_set,
                                picture_row, pillar_row, single)
from pipeline.geometry import Box, union_box
from pipeline.shapes import as_solid, rotate_part, turn_part

# The quarter turns that put a template's back (local +y) against each wall.
TURNS_FOR_SIDE = {"N": 0, "W": 1, "S": 2, "E": 3}
WALL_GAP_M = SKIRTING_DEPTH_M + 0.005  # wall furniture stands just clear of the skirting
PLACEMENT_TRIES = 40
ROOM_PROGRAMS = ("bedroom", "living", "dining", "office")  # what a one-function room is
JOIN_PASSAGE_M = 1.0  # the middle of a join kept free for walking between a room's two cells
KITCHEN_UNITS = (3, 6)  # base units of a kitchen run (about 0.55 m each)


@dataclass
class PlacedObject:
    """One placed template instance; ``template`` is shared by identical copies."""

    name: str
    kind: str
    template: str
    room: int
    mount: str
    parts: list[tuple[Box, str]]  # world boxes and material names
    repeated_parts: dict[str, int] = field(default_factory=dict)
    cell: int = 0  # the cell of its room it stands in
    front: tuple[float, float] = (0.0, -1.0)  # world xy unit vector the piece faces (its template's -y)
    group: str = ""  # the placed group it belongs to ("<kind>-<n>"): pieces placed together by function

    @cached_property
    def bounds(self) -> Box:
        return union_box([b for b, _ in self.parts])


def _group_in_frame(group: Group, turns: int, yaw: float = 0.0) -> list[list[tuple[Box, str]]]:
    """Member parts of ``group`` turned by ``turns`` (and ``yaw`` radians about its centre), anchored at the origin."""
    members = group.member_parts()
    if yaw:
        b = union_box([p for parts in members for p, _ in parts])
        cx, cy = (b.lo[0] + b.hi[0]) / 2, (b.lo[1] + b.hi[1]) / 2
        members = [[(rotate_part(as_solid(p), yaw, cx, cy), m) for p, m in parts] for parts in members]
    b = union_box([p for parts in members for p, _ in parts])
    w, d = b.size[0], b.size[1]
    return [[(turn_part(box.translated(-b.lo[0], -b.lo[1]), turns, w, d), m) for box, m in parts]
            for parts in members]


def _fronts(group: Group, turns: int, yaw: float = 0.0) -> list[tuple[float, float]]:
    """World xy direction each member faces once the group is turned by ``turns`` quarter turns and ``yaw``
    (a template faces -y; every turn is counter-clockwise from above)."""
    out = []
    for m in group.members:
        a = (m.turns + turns) * math.pi / 2 + m.yaw + yaw
        out.append((round(math.sin(a), 12) + 0.0, round(-math.cos(a), 12) + 0.0))
    return out


def join_keep_out(join: Join, depth: float, height: float) -> Box:
    """The middle JOIN_PASSAGE_M of a room's join, extended ``depth`` into both cells: the way between them."""
    mid = (join.lo + join.hi) / 2
    lo, hi = mid - min(JOIN_PASSAGE_M, join.hi - join.lo) / 2, mid + min(JOIN_PASSAGE_M, join.hi - join.lo) / 2
    if join.axis == "x":
        return Box((join.wall_lo - depth, lo, 0.0), (join.wall_hi + depth, hi, height))
    return Box((lo, join.wall_lo - depth, 0.0), (hi, join.wall_hi + depth, height))


def _overlaps_any(s0: float, s1: float, intervals: list[tuple[float, float]], margin: float = 0.02) -> bool:
    return any(s0 < hi + margin and s1 > lo - margin for lo, hi in intervals)


class RoomFurnisher:
    """Places groups into one room of a floor plan, checking every rule of the module docstring."""

    def __init__(self, plan: FloorPlan, params: SceneParams, placed: list[PlacedObject]) -> None:
        self.plan = plan
        self.params = params
        self.placed = placed  # shared across rooms: every placed object of the scene
        top = max(r.height for r in plan.rooms)
        self.keep_out = [d.keep_out_box(params.doorway_clearance_m, top) for d in plan.doorways]
        self.keep_out += [wd.keep_out_box(plan.rooms[wd.room]) for wd in plan.windows]
        self.keep_out += [join_keep_out(j, params.doorway_clearance_m, top) for r in plan.rooms for j in r.joins]
        self._frames: dict[tuple[int, int], tuple[Group, list]] = {}  # (group id, turns) -> (group, parts)
        self._groups = 0

    def _frame(self, group: Group, turns: int) -> list[list[tuple[Box, str]]]:
        """``_group_in_frame(group, turns)``, computed once per group and turn."""
        hit = self._frames.get((id(group), turns))
        if hit is None or hit[0] is not group:
            hit = (group, _group_in_frame(group, turns))
            self._frames[(id(group), turns)] = hit
        return hit[1]

    def _ok(self, room: Room, cell: int, parts: list[tuple[Box, str]] | None, mount: str,
            bounds: Box | None = None) -> bool:
        """Every rule of the module docstring; with ``parts`` None, only those the group's ``bounds`` can decide."""
        # Floor-standing pieces stay clear of the skirting; hung ones sit above it, flat on the wall.
        mount = "wall" if mount == "window" else mount
        inset = 0.0 if mount == "hung" else SKIRTING_DEPTH_M
        c0 = room.cells[cell]
        inner = Box((c0.x0 + inset, c0.y0 + inset, 0.0), (c0.x1 - inset, c0.y1 - inset, room.height))
        bounds = union_box([b for b, _ in parts]) if bounds is None else bounds
        if not inner.contains(bounds):
            return False
        if any(bounds.overlaps(k) for k in self.keep_out):
            return False
        if mount == "free":
            c = self.params.furniture_clearance_m
            if not (c0.x0 + c <= bounds.lo[0] and bounds.hi[0] <= c0.x1 - c
                    and c0.y0 + c <= bounds.lo[1] and bounds.hi[1] <= c0.y1 - c):
                return False
            if any(bounds.overlaps_xy(o.bounds, c) for o in self.placed if o.mount != "flat"):
                return False
        elif mount in ("wall", "hung"):
            c = self.params.furniture_clearance_m
            if any(bounds.overlaps_xy(o.bounds, c) for o in self.placed if o.mount == "free"):
                return False
        if parts is None:
            return True
        for o in self.placed:
            if not bounds.overlaps(o.bounds):
                continue
            if any(b.overlaps(ob) for b, _ in parts for ob, _ in o.parts):
                return False
        return True

    def _window_spot(self, room: Room, group: Group, rng: np.random.Generator) -> tuple[int, str, float] | None:
        """(cell, side, along-wall start) of a window group beside or below one of the room's windows, or None."""
        windows = [wd for wd in self.plan.windows if wd.room == room.index]
        if not windows:
            return None
        wd = windows[int(rng.integers(0, len(windows)))]
        along = union_box([b for parts in self._frame(group, 0) for b, _ in parts]).size[0]
        reach = WINDOW_FRAME_M + 0.05 + 0.005  # the window's keep-out box, and a little more
        if group.window_spot == "below":
            return wd.cell, wd.side, (wd.s_lo + wd.s_hi) / 2 - along / 2
        left = rng.uniform() < 0.5
        return wd.cell, wd.side, (wd.s_hi + reach if left else wd.s_lo - reach - along)

    def _cell(self, room: Room, rng: np.random.Generator) -> int:
        """A cell of the room, drawn by floor area (no draw for a one-cell room)."""
        if len(room.cells) == 1:
            return 0
        areas = np.array([c.area for c in room.cells])
        return int(rng.choice(len(areas), p=areas / areas.sum()))

    def place(self, room: Room, group: Group, rng: np.random.Generator, hang_z: float = 0.0,
              cell: int | None = None) -> list[PlacedObject]:
        """Try to place ``group`` in ``room`` (in cell ``cell``, else in a cell drawn by area); returns the
        placed objects (empty when no spot is valid)."""
        for _ in range(PLACEMENT_TRIES):
            yaw = 0.0
            if group.mount == "window":
                spot = self._window_spot(room, group, rng)
                if spot is None:
                    return []
                ci, side, s = spot
                c0 = room.cells[ci]
                turns = TURNS_FOR_SIDE[side]
                members = self._frame(group, turns)
                gb = union_box([b for parts in members for b, _ in parts])
                along = gb.size[0] if turns % 2 == 0 else gb.size[1]
                depth = gb.size[1] if turns % 2 == 0 else gb.size[0]
                if _overlaps_any(s, s + along, room.open_intervals(ci, side)):
                    continue
                o, u, n = c0.wall_frame(side)
                p0, p1 = o + u * s + n * WALL_GAP_M, o + u * (s + along) + n * (WALL_GAP_M + depth)
                lo = np.minimum(p0, p1)
                offset = (float(lo[0]), float(lo[1]), 0.0)
            elif group.mount in ("wall", "hung"):
                ci = self._cell(room, rng) if cell is None else cell
                c0 = room.cells[ci]
                side = SIDES[int(rng.integers(0, 4))]
                turns = TURNS_FOR_SIDE[side]
                members = self._frame(group, turns)
                gb = union_box([b for parts in members for b, _ in parts])
                along = gb.size[0] if turns % 2 == 0 else gb.size[1]
                length = c0.side_length(side)
                if along > length - 0.1:
                    continue
                s = float(rng.uniform(0.05, length - along - 0.05))
                if _overlaps_any(s, s + along, room.open_intervals(ci, side)):
                    continue  # no wall to stand against there
                o, u, n = c0.wall_frame(side)
                gap = WALL_GAP_M if group.mount == "wall" else 0.0
                depth = gb.size[1] if turns % 2 == 0 else gb.size[0]
                p0, p1 = o + u * s + n * gap, o + u * (s + along) + n * (gap + depth)
                lo = np.minimum(p0, p1)
                dz = hang_z if group.mount == "hung" else 0.0
                offset = (float(lo[0]), float(lo[1]), dz)
            else:
                ci = self._cell(room, rng) if cell is None else cell
                c0 = room.cells[ci]
                turns = int(rng.integers(0, 4))
                yaw = float(np.radians(rng.uniform(-group.yaw_deg, group.yaw_deg))) if group.yaw_deg else 0.0
                members = _group_in_frame(group, turns, yaw) if yaw else self._frame(group, turns)
                gb = union_box([b for parts in members for b, _ in parts])
                sx, sy = gb.size[0], gb.size[1]
                if sx > c0.x1 - c0.x0 - 0.1 or sy > c0.y1 - c0.y0 - 0.1:
                    continue
                offset = (float(rng.uniform(c0.x0, c0.x1 - sx)), float(rng.uniform(c0.y0, c0.y1 - sy)), 0.0)
            if not self._ok(room, ci, None, group.mount, gb.translated(*offset)):  # cheap: the group's box first
                continue
            world = [[(b.translated(*offset), m) for b, m in parts] for parts in members]
            flat = [p for parts in world for p in parts]
            if not self._ok(room, ci, flat, group.mount):
                continue
            out = []
            tag = f"{group.kind}-{self._groups}"
            self._groups += 1
            for member, parts, front in zip(group.members, world, _fronts(group, turns, yaw)):
                t = member.template
                count = sum(o.template == t.key for o in self.placed)
                obj = PlacedObject(f"{t.key}-{count}", t.kind, t.key, room.index, group.mount, parts,
                                   dict(t.repeated_parts), ci, front, tag)
                self.placed.append(obj)
                out.append(obj)
            return out
        if group.fallback is not None:  # the smaller stand-in may go anywhere in the room
            return self.place(room, group.fallback, rng, hang_z, None)
        return []


@dataclass
class RoomRequest:
    """What one room should get: its program and the groups, in placement order."""

    program: str
    groups: list[tuple[Group, float, int | None]]  # (group, hanging height of a hung group's lower edge, cell or any)


def _decor(p: TemplateFactory, room: Room, rng: np.random.Generator, big: bool) -> tuple[list, list, list, list]:
    """Window pieces, storage and clutter along the walls, pictures and a rug: what any lived-in room gets."""
    window: list[Group] = []
    if rng.uniform() < 0.8:  # curtains beside the room's windows (an identical pair), a radiator below one
        curtain = p.curtain(rng)
        window += [single(curtain, "window"), single(curtain, "window")]
    if rng.uniform() < 0.6:
        window.append(single(p.radiator(rng), "window", window_spot="below"))
    wall: list[Group] = []
    for _ in range(int(rng.binomial(int(room.area // 6), 0.5))):  # more storage along longer walls
        wall.append(single(p.shelf(rng) if rng.uniform() < 0.5 else p.cabinet(rng), "wall"))
    for _ in range(int(rng.binomial(2 + int(big), p.clutter))):  # plants and lamps with clutter
        wall.append(single(p.plant(rng) if rng.uniform() < 0.5 else p.lamp(rng), "wall"))
    hung: list[tuple[Group, float]] = []
    g = picture_row(p, rng, int(rng.integers(3, 5))) if rng.uniform() < p.repetition else picture_row(p, rng, 1)
    hung.append((g, float(rng.uniform(1.25, 1.45))))
    for _ in range(int(rng.integers(0, 2))):
        hung.append((picture_row(p, rng, 1), float(rng.uniform(1.2, 1.5))))
    flat = [single(p.rug(rng), "flat")] if rng.uniform() < 0.6 else []
    return window, wall, hung, flat


def _corridor_request(p: TemplateFactory, room: Room, rng: np.random.Generator) -> RoomRequest:
    """A corridor stays passable: pictures on its walls (a row of identical ones with repetition), a runner."""
    n = int(rng.integers(3, 6)) if rng.uniform() < p.repetition else 1
    groups = [(picture_row(p, rng, n), float(rng.uniform(1.25, 1.45)), None)]
    groups += [(picture_row(p, rng, 1), float(rng.uniform(1.2, 1.5)), None) for _ in range(int(rng.integers(0, 3)))]
    if rng.uniform() < 0.7:
        groups.append((single(p.rug(rng), "flat"), 0.0, None))
    return RoomRequest("corridor", groups)


def _open_plan_request(p: TemplateFactory, room: Room, rng: np.random.Generator) -> RoomRequest:
    """An open-plan living/kitchen room: a lounge (sofa facing its coffee table) and storage in its larger
    part, a kitchen run along a wall of the other with the dining table there when it fits."""
    living = int(np.argmax([c.area for c in room.cells]))
    kitchen = 1 - living
    kc = room.cells[kitchen]
    short = min(kc.x1 - kc.x0, kc.y1 - kc.y0)
    units = int(rng.integers(KITCHEN_UNITS[0], KITCHEN_UNITS[1] + 1))
    units = max(2, min(units, int((max(kc.x1 - kc.x0, kc.y1 - kc.y0) - 0.4) // 0.6)))
    # The kitchen first: it needs the longest free wall (no window, no door in front of it).
    groups: list[tuple[Group, float, int | None]] = [(kitchen_set(p, rng, units), 0.0, kitchen),
                                                     (lounge_set(p, rng), 0.0, living)]
    if short >= 3.3:
        groups.append((dining_set(p, rng), 0.0, kitchen))
    if rng.uniform() < 0.7:
        groups.append((single(p.shelf(rng), "wall"), 0.0, living))
    if rng.uniform() < 0.5:  # a reading chair angled into the room
        groups.append((single(p.armchair(rng), "free", yaw_deg=40.0), 0.0, living))
    window, wall, hung, flat = _decor(p, room, rng, True)
    groups += [(g, 0.0, None) for g in window + wall] + [(g, z, None) for g, z in hung]
    groups += [(g, 0.0, living) for g in flat]
    return RoomRequest("living-kitchen", groups)


def request_furniture(factory: TemplateFactory, room: Room, rng: np.random.Generator) -> RoomRequest:
    """Choose a room program and build its furniture groups, in placement order."""
    if room.kind == "corridor":
        return _corridor_request(factory, room, rng)
    if room.kind == "open-plan":
        return _open_plan_request(factory, room, rng)
    p = factory
    main_cell = int(np.argmax([c.area for c in room.cells]))
    mc = room.cells[main_cell]
    short_side = min(mc.x1 - mc.x0, mc.y1 - mc.y0)
    # A dining set needs about 2 m plus walking space around it.
    programs = ROOM_PROGRAMS if short_side >= 3.3 else tuple(q for q in ROOM_PROGRAMS if q != "dining")
    program = programs[int(rng.integers(0, len(programs)))]
    big = room.area > 14.0
    wall: list[Group] = []
    free: list[Group] = []
    if program == "bedroom":
        wall.append(bed_set(p, rng) if rng.uniform() < 0.75 else single(p.bed(rng), "wall"))
        wall.append(single(p.cabinet(rng, tall=True), "wall"))
        if big:
            wall.append(desk_set(p, rng))
        if rng.uniform() < 0.4:  # a reading chair angled into the room
            free.append(single(p.armchair(rng), "free", yaw_deg=40.0))
    elif program == "living":
        wall.append(lounge_set(p, rng))
        wall.append(single(p.shelf(rng), "wall"))
        if rng.uniform() < 0.5:  # an armchair angled into the room
            free.append(single(p.armchair(rng), "free", yaw_deg=40.0))
        if big:
            wall.append(single(p.cabinet(rng), "wall"))
    elif program == "dining":
        free.append(dining_set(p, rng))
        wall.append(single(p.cabinet(rng), "wall"))
    else:  # office: identical desks (with their chairs) and shelves when repetition is high
        desk = desk_set(p, rng)
        shelf = p.shelf(rng)
        identical = rng.uniform() < p.repetition
        wall += [desk, desk if identical else desk_set(p, rng), single(shelf, "wall")]
        if big:
            wall.append(single(shelf if identical else p.shelf(rng), "wall"))
    # A row of identical pillars in a large room (placed before the other free-standing pieces).
    if big and rng.uniform() < p.repetition * 0.6:
        free.insert(0, pillar_row(p, rng, int(rng.integers(2, 4)), room.height - 1e-3))
    # Large rooms get a free-standing table as well.
    if big and program in ("living", "office") and rng.uniform() < 0.6:
        free.append(dining_set(p, rng) if short_side >= 3.3 and rng.uniform() < 0.5 else single(p.coffee_table(rng), "free"))
    window, rest, hung, flat = _decor(p, room, rng, big)
    # The room's main piece (bed, sofa, desk) first, in the largest cell, then the big free-standing groups
    # (they need the most room), the window pieces, then the other wall pieces, pictures, and rugs in what is left.
    main, others = (wall[:1], wall[1:]) if program != "dining" else ([], wall)
    if program == "dining":
        free_cells = [main_cell] + [None] * (len(free) - 1)  # the dining table in the largest cell
    else:
        free_cells = [None] * len(free)
    groups = [(g, 0.0, main_cell) for g in main] + [(g, 0.0, c) for g, c in zip(free, free_cells)]
    groups += [(g, 0.0, None) for g in window + others + rest] + [(g, z, None) for g, z in hung]
    groups += [(g, 0.0, None) for g in flat]
    return RoomRequest(program, groups)
