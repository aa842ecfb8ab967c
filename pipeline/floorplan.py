"""Floor plans: 1-4 rectangular rooms joined by doorways, and their architecture.

A plan is a guillotine partition of an outer rectangle [0, W] x [0, H]
(metres, world x/y, floor at z = 0). Split lines carry interior walls of
thickness ``t`` centred on them; a room's floor is its cell shrunk by t/2 on
every interior side. Doorways are cut through interior walls; the rooms and
the doorways form a connected graph (a random spanning tree of the room
adjacency, plus optional extra doors).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from aclkit.recipe import SceneParams
from pipeline.geometry import Box, Panel, box_panels

SIDES = ("S", "E", "N", "W")  # walls at y = y0, x = x1, y = y1, x = x0
WINDOW_MATERIAL = "window-sky"  # the bright panel filling a window (an emitter in both renderers)
DOOR_LINING_M = 0.02  # jamb and head boards inside the wall cut; the clear width stays the doorway width
DOOR_CASING_M = 0.07  # casing width around the cut on both wall faces
CASING_DEPTH_M = 0.015
SKIRTING_HEIGHT_M = 0.08
SKIRTING_DEPTH_M = 0.015
DOOR_END_MARGIN_M = 0.25  # from a doorway's casing to the wall's corner
MIN_ROOM_SIDE_M = 2.2
WINDOW_FRAME_M = 0.06  # frame width around a window
WINDOW_FRAME_DEPTH_M = 0.03
WINDOW_SILL_M = 0.9  # sill height above the floor
WINDOW_TOP_M = 2.1


@dataclass(frozen=True)
class Room:
    """A room's floor rectangle [x0, x1] x [y0, y1] (metres) and ceiling height."""

    index: int
    x0: float
    y0: float
    x1: float
    y1: float
    height: float

    @property
    def area(self) -> float:
        return (self.x1 - self.x0) * (self.y1 - self.y0)

    @property
    def footprint(self) -> Box:
        return Box((self.x0, self.y0, 0.0), (self.x1, self.y1, self.height))

    def side_length(self, side: str) -> float:
        return (self.x1 - self.x0) if side in ("S", "N") else (self.y1 - self.y0)

    def wall_frame(self, side: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(origin at floor level, unit along-wall axis, unit inward normal) of one wall.

        Along-wall coordinate s runs from the origin; u x z points into the room.
        """
        if side == "S":
            return np.array([self.x1, self.y0, 0.0]), np.array([-1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
        if side == "E":
            return np.array([self.x1, self.y1, 0.0]), np.array([0.0, -1.0, 0.0]), np.array([-1.0, 0.0, 0.0])
        if side == "N":
            return np.array([self.x0, self.y1, 0.0]), np.array([1.0, 0.0, 0.0]), np.array([0.0, -1.0, 0.0])
        if side == "W":
            return np.array([self.x0, self.y0, 0.0]), np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0])
        raise ValueError(f"unknown wall side {side!r}")


@dataclass(frozen=True)
class Doorway:
    """An opening of clear ``width`` x ``height`` through the wall between rooms a and b.

    ``axis`` is the wall's normal ("x": the wall is the line x = const between
    a on the low side and b on the high side); ``center`` is the along-wall
    position of the opening's centre (world y for axis "x", world x for "y");
    [wall_lo, wall_hi] is the wall's extent along its normal.
    """

    index: int
    room_a: int
    room_b: int
    axis: str
    center: float
    width: float
    height: float
    wall_lo: float
    wall_hi: float
    small_exit: bool = False

    def side_of(self, room: int) -> str:
        if room == self.room_a:
            return "E" if self.axis == "x" else "N"
        if room == self.room_b:
            return "W" if self.axis == "x" else "S"
        raise ValueError(f"doorway {self.index} does not open into room {room}")

    def span_box(self, s0: float, s1: float, z0: float, z1: float) -> Box:
        """A box through the wall's thickness, from along-wall s0 to s1 (world coordinates) and z0 to z1."""
        if self.axis == "x":
            return Box((self.wall_lo, s0, z0), (self.wall_hi, s1, z1))
        return Box((s0, self.wall_lo, z0), (s1, self.wall_hi, z1))

    def opening_box(self) -> Box:
        """The clear opening inside the wall (world frame)."""
        return self.span_box(self.center - self.width / 2, self.center + self.width / 2, 0.0, self.height)

    def keep_out_box(self, depth: float, room_height: float) -> Box:
        """Opening plus casings, extended ``depth`` into both rooms: furniture must stay out."""
        half = self.width / 2 + DOOR_LINING_M + DOOR_CASING_M + 0.05
        lo, hi = self.center - half, self.center + half
        if self.axis == "x":
            return Box((self.wall_lo - depth, lo, 0.0), (self.wall_hi + depth, hi, room_height))
        return Box((lo, self.wall_lo - depth, 0.0), (hi, self.wall_hi + depth, room_height))


@dataclass(frozen=True)
class Window:
    """A window in an exterior wall: along-wall [s_lo, s_hi] and [sill, top] (metres) on ``side`` of ``room``.

    There is no hole: the opening holds a bright panel, the daylight source.
    """

    index: int
    room: int
    side: str
    s_lo: float
    s_hi: float
    sill: float
    top: float

    def keep_out_box(self, room: Room, depth: float = 0.15) -> Box:
        """The window, its frame and ``depth`` in front of it: wall furniture and pictures stay out."""
        return _wall_box(room, self.side, self.s_lo - WINDOW_FRAME_M - 0.05, self.s_hi + WINDOW_FRAME_M + 0.05,
                         self.sill - 0.15, self.top + WINDOW_FRAME_M, depth)


@dataclass
class FloorPlan:
    rooms: list[Room]
    doorways: list[Doorway]
    outer: tuple[float, float]  # W, H of the outer rectangle (interior of the exterior walls)
    wall_thickness: float
    windows: list[Window] = field(default_factory=list)

    def exterior_sides(self, room: Room) -> list[str]:
        """The room's walls that lie on the building's outline."""
        w, h = self.outer
        eps = 1e-6
        on = {"S": room.y0 < eps, "N": room.y1 > h - eps, "W": room.x0 < eps, "E": room.x1 > w - eps}
        return [side for side in SIDES if on[side]]

    @property
    def floor_area(self) -> float:
        """Room floors plus doorway thresholds (square metres)."""
        return sum(r.area for r in self.rooms) + sum(d.width * (d.wall_hi - d.wall_lo) for d in self.doorways)


# ------------------------------------------------------------------ partition


def _partition(n: int, fractions: list[float], directions: list[bool], width: float, height: float
               ) -> list[tuple[float, float, float, float]]:
    """Guillotine cells (x0, y0, x1, y1): repeatedly split the largest cell across its longer side.

    ``fractions[i]`` is where split i falls; ``directions[i]`` breaks ties for square cells.
    """
    cells = [(0.0, 0.0, width, height)]
    for i in range(n - 1):
        k = max(range(len(cells)), key=lambda j: ((cells[j][2] - cells[j][0]) * (cells[j][3] - cells[j][1]), -j))
        x0, y0, x1, y1 = cells.pop(k)
        wide = (x1 - x0) > (y1 - y0) * 1.05 or ((x1 - x0) > (y1 - y0) / 1.05 and directions[i])
        if wide:
            xs = _split_at(x0, x1, fractions[i])
            cells[k:k] = [(x0, y0, xs, y1), (xs, y0, x1, y1)]
        else:
            ys = _split_at(y0, y1, fractions[i])
            cells[k:k] = [(x0, y0, x1, ys), (x0, ys, x1, y1)]
    return cells


def _split_at(lo: float, hi: float, fraction: float) -> float:
    """Split position of [lo, hi] at ``fraction``, moved so both parts keep MIN_ROOM_SIDE_M when they can."""
    s = lo + fraction * (hi - lo)
    margin = MIN_ROOM_SIDE_M + 0.1  # the room side plus half a wall on each side of the split
    if hi - lo >= 2 * margin:
        s = min(max(s, lo + margin), hi - margin)
    return s


def _rooms_from_cells(cells: list[tuple[float, float, float, float]], width: float, height: float,
                      t: float, room_height: float) -> list[Room]:
    eps = 1e-9
    rooms = []
    for i, (x0, y0, x1, y1) in enumerate(cells):
        rooms.append(Room(i, x0 + (t / 2 if x0 > eps else 0.0), y0 + (t / 2 if y0 > eps else 0.0),
                          x1 - (t / 2 if x1 < width - eps else 0.0), y1 - (t / 2 if y1 < height - eps else 0.0),
                          room_height))
    return rooms


def adjacency(rooms: list[Room], t: float, min_overlap: float) -> dict[tuple[int, int], tuple[str, float, float, float, float]]:
    """Pairs (a, b) sharing a wall with at least ``min_overlap`` metres in common.

    Value: (axis, overlap_lo, overlap_hi, wall_lo, wall_hi), a on the low side.
    """
    out = {}
    for a in rooms:
        for b in rooms:
            if abs(b.x0 - a.x1 - t) < 1e-6:
                lo, hi = max(a.y0, b.y0), min(a.y1, b.y1)
                if hi - lo >= min_overlap:
                    out[(a.index, b.index)] = ("x", lo, hi, a.x1, b.x0)
            if abs(b.y0 - a.y1 - t) < 1e-6:
                lo, hi = max(a.x0, b.x0), min(a.x1, b.x1)
                if hi - lo >= min_overlap:
                    out[(a.index, b.index)] = ("y", lo, hi, a.y1, b.y0)
    return out


def plan_floor(params: SceneParams, area_m2: float, n_rooms: int, rng: np.random.Generator) -> FloorPlan:
    """A floor plan of ``n_rooms`` rooms whose floor area is ``area_m2`` (within rounding).

    Raises ValueError when the draw gives a room narrower than MIN_ROOM_SIDE_M
    or rooms that cannot all be joined by doorways (the caller regenerates).
    """
    t = params.wall_thickness_m
    aspect = float(rng.uniform(1.0, 1.7))
    fractions = [float(x) for x in rng.uniform(0.36, 0.64, max(n_rooms - 1, 0))]
    directions = [bool(x) for x in rng.uniform(size=max(n_rooms - 1, 0)) < 0.5]
    room_height = float(rng.uniform(params.wall_height_min, params.wall_height_max))
    width, height = float(np.sqrt(area_m2 * aspect)), float(np.sqrt(area_m2 / aspect))
    for _ in range(4):  # rescale until interior walls no longer eat into the target area
        cells = _partition(n_rooms, fractions, directions, width, height)
        rooms = _rooms_from_cells(cells, width, height, t, room_height)
        scale = float(np.sqrt(area_m2 / sum(r.area for r in rooms)))
        width, height = width * scale, height * scale
    cells = _partition(n_rooms, fractions, directions, width, height)
    rooms = _rooms_from_cells(cells, width, height, t, room_height)
    narrow = [r.index for r in rooms if min(r.x1 - r.x0, r.y1 - r.y0) < MIN_ROOM_SIDE_M]
    if narrow:
        raise ValueError(f"rooms {narrow} are narrower than {MIN_ROOM_SIDE_M} m")
    doorways = _doorways(params, rooms, t, room_height, rng)
    plan = FloorPlan(rooms, doorways, (float(width), float(height)), t)
    plan.windows = _windows(plan, params, rng)
    return plan


def _windows(plan: FloorPlan, params: SceneParams, rng: np.random.Generator) -> list[Window]:
    """At most one window per exterior wall, with probability ``window_probability``."""
    out: list[Window] = []
    for room in plan.rooms:
        for side in plan.exterior_sides(room):
            length = room.side_length(side)
            if rng.uniform() >= params.window_probability or length < 1.6:
                continue
            width = float(rng.uniform(0.8, min(1.6, length - 0.8)))
            s_lo = float(rng.uniform(0.4, length - 0.4 - width))
            top = min(WINDOW_TOP_M, room.height - 0.2)
            out.append(Window(len(out), room.index, side, s_lo, s_lo + width, WINDOW_SILL_M, top))
    return out


def _doorways(params: SceneParams, rooms: list[Room], t: float, room_height: float,
              rng: np.random.Generator) -> list[Doorway]:
    if len(rooms) == 1:
        return []
    margin = DOOR_LINING_M + DOOR_CASING_M + DOOR_END_MARGIN_M
    adj = adjacency(rooms, t, params.doorway_width_min + 2 * margin)
    # Random spanning tree (randomised Prim) over the adjacency graph.
    connected = {int(rng.integers(0, len(rooms)))}
    edges: list[tuple[int, int]] = []
    while len(connected) < len(rooms):
        frontier = sorted(e for e in adj if (e[0] in connected) != (e[1] in connected))
        if not frontier:
            raise ValueError("rooms cannot all be joined by doorways")
        e = frontier[int(rng.integers(0, len(frontier)))]
        edges.append(e)
        connected |= set(e)
    degree = {r.index: sum(r.index in e for e in edges) for r in rooms}
    small_exit_room = None
    if rng.uniform() < params.small_exit_probability:
        leaves = sorted(r for r, d in degree.items() if d == 1)
        small_exit_room = leaves[int(rng.integers(0, len(leaves)))]
    for e in sorted(adj):
        if e not in edges and small_exit_room not in e and rng.uniform() < params.extra_door_probability:
            edges.append(e)
    doorways = []
    for i, (a, b) in enumerate(edges):
        axis, lo, hi, wall_lo, wall_hi = adj[(a, b)]
        small = small_exit_room in (a, b)
        w = params.doorway_width_min if small else float(rng.uniform(params.doorway_width_min, params.doorway_width_max))
        w = min(w, hi - lo - 2 * margin)
        c = float(rng.uniform(lo + margin + w / 2, hi - margin - w / 2))
        doorways.append(Doorway(i, a, b, axis, c, w, params.doorway_height_m, wall_lo, wall_hi, small))
    return doorways


# -------------------------------------------------------------- architecture


@dataclass
class Architecture:
    """Panels and boxes of the building, grouped into named objects."""

    panels: dict[str, list[Panel]]  # object name -> panels
    wall_panels: dict[tuple[int, str], list[Panel]]  # (room, side) -> wall panels (for statistics)
    boxes: dict[str, list[tuple[Box, str]]]  # object name -> (box, material): skirting, door and window frames


def wall_openings(plan: FloorPlan, room: Room, side: str) -> list[tuple[float, float, Doorway]]:
    """Along-wall intervals (s_lo, s_hi) cut for doorways (clear width plus linings), sorted."""
    out = []
    o, u, _ = room.wall_frame(side)
    for d in plan.doorways:
        if room.index in (d.room_a, d.room_b) and d.side_of(room.index) == side:
            # The doorway centre is a world y on an x-normal wall and a world x on a y-normal wall.
            centre = np.array([o[0], d.center, 0.0]) if d.axis == "x" else np.array([d.center, o[1], 0.0])
            s = float((centre - o) @ u)
            half = d.width / 2 + DOOR_LINING_M
            out.append((s - half, s + half, d))
    return sorted(out, key=lambda x: x[0])


def _segments(length: float, cuts: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """[0, length] minus the cut intervals."""
    segs, s = [], 0.0
    for lo, hi in cuts:
        if lo > s + 1e-9:
            segs.append((s, lo))
        s = max(s, hi)
    if length > s + 1e-9:
        segs.append((s, length))
    return segs


def _wall_box(room: Room, side: str, s0: float, s1: float, z0: float, z1: float, depth: float) -> Box:
    """A box against wall ``side`` from along-wall s0 to s1, protruding ``depth`` into the room."""
    o, u, n = room.wall_frame(side)
    p0 = o + u * s0
    p1 = o + u * s1 + n * depth
    lo = np.minimum(p0, p1)
    hi = np.maximum(p0, p1)
    return Box((float(lo[0]), float(lo[1]), z0), (float(hi[0]), float(hi[1]), z1))


def build_architecture(plan: FloorPlan, floor_materials: list[str], ceiling_material: str,
                       wall_materials: dict[tuple[int, str], str], skirting_material: str,
                       frame_material: str) -> Architecture:
    """Floors, ceilings, walls with doorway and window cuts, skirting, door and window frames (world frame)."""
    panels: dict[str, list[Panel]] = {}
    wall_panels: dict[tuple[int, str], list[Panel]] = {}
    boxes: dict[str, list[tuple[Box, str]]] = {}
    for room in plan.rooms:
        r, h = room.index, room.height
        sx, sy = room.x1 - room.x0, room.y1 - room.y0
        # Floor textures use world coordinates so the pattern runs on through doorways.
        panels[f"room{r}-floor"] = [Panel((room.x0, room.y0, 0.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), sx, sy,
                                          floor_materials[r], (room.x0, room.y0))]
        panels[f"room{r}-ceiling"] = [Panel((room.x0, room.y1, h), (1.0, 0.0, 0.0), (0.0, -1.0, 0.0), sx, sy,
                                            ceiling_material)]
        walls, skirting = [], []
        for side in SIDES:
            o, u, n = room.wall_frame(side)
            length = room.side_length(side)
            openings = wall_openings(plan, room, side)
            windows = [wd for wd in plan.windows if wd.room == r and wd.side == side]
            mat = wall_materials[(r, side)]
            side_panels = []
            cuts = sorted([(lo, hi) for lo, hi, _ in openings] + [(wd.s_lo, wd.s_hi) for wd in windows])
            for s0, s1 in _segments(length, cuts):
                side_panels.append(Panel(tuple(o + u * s0), tuple(u), (0.0, 0.0, 1.0), s1 - s0, h, mat, (s0, 0.0)))
            # Wall above each doorway; below and above each window.
            spans = [(lo, hi, 0.0, d.height + DOOR_LINING_M) for lo, hi, d in openings]
            spans += [(wd.s_lo, wd.s_hi, wd.sill, wd.top) for wd in windows]
            for lo, hi, z_lo, z_hi in spans:
                if z_lo > 0:
                    side_panels.append(Panel(tuple(o + u * lo), tuple(u), (0.0, 0.0, 1.0), hi - lo, z_lo, mat, (lo, 0.0)))
                side_panels.append(Panel(tuple(o + u * lo + np.array([0, 0, z_hi])), tuple(u), (0.0, 0.0, 1.0),
                                         hi - lo, h - z_hi, mat, (lo, z_hi)))
            for wd in windows:
                panels[f"window{wd.index}-glass"] = [Panel(tuple(o + u * wd.s_lo + np.array([0, 0, wd.sill])), tuple(u),
                                                           (0.0, 0.0, 1.0), wd.s_hi - wd.s_lo, wd.top - wd.sill,
                                                           WINDOW_MATERIAL)]
                f, dep = WINDOW_FRAME_M, WINDOW_FRAME_DEPTH_M
                boxes[f"window{wd.index}-frame"] = [
                    (_wall_box(room, side, wd.s_lo - f, wd.s_lo, wd.sill, wd.top, dep), frame_material),
                    (_wall_box(room, side, wd.s_hi, wd.s_hi + f, wd.sill, wd.top, dep), frame_material),
                    (_wall_box(room, side, wd.s_lo - f, wd.s_hi + f, wd.top, wd.top + f, dep), frame_material),
                    (_wall_box(room, side, wd.s_lo - f, wd.s_hi + f, wd.sill - 0.03, wd.sill, 2 * dep), frame_material),
                ]
            wall_panels[(r, side)] = side_panels
            walls += side_panels
            casing_cuts = [(lo - DOOR_CASING_M, hi + DOOR_CASING_M) for lo, hi, _ in openings]
            for s0, s1 in _segments(length, casing_cuts):
                skirting.append((_wall_box(room, side, s0, s1, 0.0, SKIRTING_HEIGHT_M, SKIRTING_DEPTH_M), skirting_material))
            for lo, hi, d in openings:  # casings on this room's face of the wall
                top = d.height + DOOR_LINING_M
                frame = boxes.setdefault(f"door{d.index}-frame", [])
                frame.append((_wall_box(room, side, lo - DOOR_CASING_M, lo, 0.0, top, CASING_DEPTH_M), frame_material))
                frame.append((_wall_box(room, side, hi, hi + DOOR_CASING_M, 0.0, top, CASING_DEPTH_M), frame_material))
                frame.append((_wall_box(room, side, lo - DOOR_CASING_M, hi + DOOR_CASING_M, top, top + DOOR_CASING_M,
                                        CASING_DEPTH_M), frame_material))
        panels[f"room{r}-walls"] = walls
        boxes[f"room{r}-skirting"] = skirting
    for d in plan.doorways:  # linings inside the wall cut and the threshold floor
        frame = boxes.setdefault(f"door{d.index}-frame", [])
        c, half, lin, top = d.center, d.width / 2, DOOR_LINING_M, d.height + DOOR_LINING_M
        frame += [(d.span_box(c - half - lin, c - half, 0.0, top), frame_material),
                  (d.span_box(c + half, c + half + lin, 0.0, top), frame_material),
                  (d.span_box(c - half, c + half, d.height, top), frame_material)]
        sill = d.span_box(c - half, c + half, 0.0, 1.0)
        panels[f"door{d.index}-threshold"] = [Panel((sill.lo[0], sill.lo[1], 0.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0),
                                                    sill.size[0], sill.size[1], floor_materials[d.room_a],
                                                    (sill.lo[0], sill.lo[1]))]
    return Architecture(panels, wall_panels, boxes)


def box_object_panels(boxes: list[tuple[Box, str]]) -> list[Panel]:
    """Panels of architectural boxes; their bottoms rest on the floor or are hidden in walls."""
    return [p for b, m in boxes for p in box_panels(b, m, skip_bottom=b.lo[2] <= 1e-9)]
