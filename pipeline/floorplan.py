"""Floor plans as data: rooms made of rectangular cells (rectangles, L shapes, open-plan living/kitchen areas),
corridors, doorways and windows. ``pipeline.floor_layout`` draws them (``plan_floor``), ``pipeline.architecture``
turns them into walls, floors and frames.

A plan starts as a guillotine partition of an outer rectangle [0, W] x [0, H] (metres, world x/y, floor at
z = 0) into cells; with a corridor, the outer rectangle is cut into a hall-side block and rows of rooms
along a corridor strip first (``_corridor_cells``). Split lines carry interior walls of thickness ``t``
centred on them; a cell's floor is its partition cell shrunk by t/2 on every interior side.

A room is one cell or two adjacent cells joined through the wall line they share (a ``Join``: no wall
there, the floor and ceiling run on through it). Two cells whose extents differ along that line make an L;
an open-plan living/kitchen room joins its living and kitchen cells but keeps a wall stub at one end. A cell
that belongs to no room lies outside the building (an L-shaped one-room flat): its sides are exterior walls.

Doorways are cut through interior walls between cells of different rooms; the rooms and doorways form a
connected graph: every room beside the corridor opens onto it, then a random spanning tree of the room
adjacency joins the rest, plus optional extra doors. Doors sit near a corner of the wall where they can
(furniture then has the rest of the wall); windows are centred on exterior walls, every room but a corridor
gets at least one where it has an exterior wall long enough.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.geometry import Box

SIDES = ("S", "E", "N", "W")  # walls at y = y0, x = x1, y = y1, x = x0
ROOM_KINDS = ("room", "corridor", "open-plan")
WINDOW_MATERIAL = "window-sky"  # the bright panel filling a window (an emitter in both renderers)
DOOR_LINING_M = 0.02  # jamb and head boards inside the wall cut; the clear width stays the doorway width
DOOR_CASING_M = 0.07  # casing width around the cut on both wall faces
CASING_DEPTH_M = 0.015
SKIRTING_HEIGHT_M = 0.08
SKIRTING_DEPTH_M = 0.015
DOOR_END_MARGIN_M = 0.25  # from a doorway's casing to the wall's corner
DOOR_NEAR_CORNER = 0.7  # share of doors hung near a corner of their wall rather than anywhere along it
MIN_ROOM_SIDE_M = 2.2
MIN_CELL_AREA_M2 = 10.0  # a room is made of two cells (a corridor is one) only where the area gives each this much
MIN_JOIN_M = 1.5  # the open width where the two cells of a room meet
OPEN_PLAN_STUB_M = (0.5, 1.0)  # the wall stub an open-plan room keeps at one end of its join
WINDOW_FRAME_M = 0.06  # frame width around a window
WINDOW_FRAME_DEPTH_M = 0.03
WINDOW_SILL_M = 0.9  # sill height above the floor
WINDOW_TOP_M = 2.1
WINDOW_MIN_WALL_M = 1.6  # exterior walls shorter than this get no window
CORRIDOR_MIN_AREA_M2 = 35.0  # smaller flats have no corridor


@dataclass(frozen=True)
class Cell:
    """A rectangle of floor [x0, x1] x [y0, y1] (metres): a room is one or two of them."""

    x0: float
    y0: float
    x1: float
    y1: float

    @property
    def area(self) -> float:
        return (self.x1 - self.x0) * (self.y1 - self.y0)

    @property
    def rect(self) -> tuple[float, float, float, float]:
        return (self.x0, self.y0, self.x1, self.y1)

    def box(self, height: float) -> Box:
        return Box((self.x0, self.y0, 0.0), (self.x1, self.y1, height))

    def side_length(self, side: str) -> float:
        return (self.x1 - self.x0) if side in ("S", "N") else (self.y1 - self.y0)

    def wall_frame(self, side: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(origin at floor level, unit along-wall axis, unit inward normal) of one wall.

        Along-wall coordinate s runs from the origin; u x z points into the cell.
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

    def along(self, side: str, lo: float, hi: float) -> tuple[float, float]:
        """The along-wall interval (s_lo, s_hi) of side ``side`` covering world coordinates [lo, hi]
        (world x on the S and N walls, world y on E and W)."""
        if side == "S":
            return self.x1 - hi, self.x1 - lo
        if side == "E":
            return self.y1 - hi, self.y1 - lo
        if side == "N":
            return lo - self.x0, hi - self.x0
        return lo - self.y0, hi - self.y0


@dataclass(frozen=True)
class Join:
    """Where the two cells of one room meet: the wall line between cells ``cell_a`` (low side) and ``cell_b``
    (indices into ``Room.cells``) is open from along-wall ``lo`` to ``hi`` (world y for ``axis`` "x", a wall
    at x = const; world x for "y"); [wall_lo, wall_hi] is the wall's extent along its normal."""

    cell_a: int
    cell_b: int
    axis: str
    lo: float
    hi: float
    wall_lo: float
    wall_hi: float

    @property
    def rect(self) -> tuple[float, float, float, float]:
        """The floor strip through the wall line (x0, y0, x1, y1)."""
        if self.axis == "x":
            return (self.wall_lo, self.lo, self.wall_hi, self.hi)
        return (self.lo, self.wall_lo, self.hi, self.wall_hi)

    def side_of(self, cell: int) -> str:
        """The side of cell ``cell`` the join opens."""
        if cell == self.cell_a:
            return "E" if self.axis == "x" else "N"
        if cell == self.cell_b:
            return "W" if self.axis == "x" else "S"
        raise ValueError(f"the join does not open cell {cell}")


@dataclass(frozen=True)
class Room:
    """A room: one cell, or two joined cells (an L or an open-plan room); ``kind`` one of ROOM_KINDS."""

    index: int
    cells: tuple[Cell, ...]
    joins: tuple[Join, ...]
    height: float
    kind: str = "room"

    def __post_init__(self) -> None:
        if self.kind not in ROOM_KINDS:
            raise ValueError(f"room {self.index}: unknown kind {self.kind!r}")
        if not self.cells or len(self.joins) != len(self.cells) - 1:
            raise ValueError(f"room {self.index}: {len(self.cells)} cells need {len(self.cells) - 1} joins")

    @property
    def rects(self) -> list[tuple[float, float, float, float]]:
        """Rectangles whose union is exactly the room's floor: its cells, then the strips of its joins."""
        return [c.rect for c in self.cells] + [j.rect for j in self.joins]

    @property
    def area(self) -> float:
        return sum((r[2] - r[0]) * (r[3] - r[1]) for r in self.rects)

    @property
    def bounds(self) -> Box:
        r = np.asarray(self.rects)
        return Box((float(r[:, 0].min()), float(r[:, 1].min()), 0.0), (float(r[:, 2].max()), float(r[:, 3].max()),
                                                                          self.height))

    @property
    def shape(self) -> str:
        """"L" when the room's two cells make one (their extents differ along the join), else "rectangle"
        (an open-plan room's wall stub notches its outline, but the room stays a rectangle)."""
        if len(self.cells) == 2 and union_shape(self.cells[0], self.cells[1], self.joins[0].axis) == "L":
            return "L"
        return "rectangle"

    def cell_box(self, cell: int) -> Box:
        return self.cells[cell].box(self.height)

    def open_intervals(self, cell: int, side: str) -> list[tuple[float, float]]:
        """Along-wall intervals of a cell's side that open into the room's other cell (no wall there)."""
        out = []
        for j in self.joins:
            if cell in (j.cell_a, j.cell_b) and j.side_of(cell) == side:
                out.append(self.cells[cell].along(side, j.lo, j.hi))
        return sorted(out)

    def contains(self, box: Box) -> bool:
        """``box`` lies inside one of the room's cells (under its ceiling)."""
        return any(self.cell_box(i).contains(box) for i in range(len(self.cells)))


def outline(rects: list[tuple[float, float, float, float]]) -> list[tuple[float, float]]:
    """The counter-clockwise outline of a union of axis-aligned rectangles that meet edge to edge (x, y).

    On the grid of every rectangle's coordinates, the union's boundary edges are chained into a loop and
    collinear corners dropped; the longest loop is returned (rooms have no holes).
    """
    xs = sorted({round(v, 9) for r in rects for v in (r[0], r[2])})
    ys = sorted({round(v, 9) for r in rects for v in (r[1], r[3])})
    cx = [(a + b) / 2 for a, b in zip(xs[:-1], xs[1:])]
    cy = [(a + b) / 2 for a, b in zip(ys[:-1], ys[1:])]
    occ = np.zeros((len(cx) + 2, len(cy) + 2), bool)  # padded by one empty cell each side
    for i, x in enumerate(cx):
        for j, y in enumerate(cy):
            occ[i + 1, j + 1] = any(r[0] < x < r[2] and r[1] < y < r[3] for r in rects)
    nxt: dict[tuple[int, int], tuple[int, int]] = {}
    for i in range(len(cx)):
        for j in range(len(cy)):
            if not occ[i + 1, j + 1]:
                continue
            # Grid corner (i, j) is (xs[i], ys[j]); edges run counter-clockwise around occupied cells.
            if not occ[i + 1, j]:
                nxt[(i, j)] = (i + 1, j)  # bottom, left to right
            if not occ[i + 2, j + 1]:
                nxt[(i + 1, j)] = (i + 1, j + 1)  # right, upwards
            if not occ[i + 1, j + 2]:
                nxt[(i + 1, j + 1)] = (i, j + 1)  # top, right to left
            if not occ[i, j + 1]:
                nxt[(i, j + 1)] = (i, j)  # left, downwards
    loops, left = [], dict(nxt)
    while left:
        start = min(left)
        loop, p = [start], left.pop(start)
        while p != start:
            loop.append(p)
            p = left.pop(p)
        loops.append(loop)
    loop = max(loops, key=len) if loops else []
    pts = [(xs[i], ys[j]) for i, j in loop]
    keep = []
    for k, p in enumerate(pts):  # drop corners on a straight edge
        a, b = pts[k - 1], pts[(k + 1) % len(pts)]
        if not ((a[0] == p[0] == b[0]) or (a[1] == p[1] == b[1])):
            keep.append(p)
    return keep


@dataclass(frozen=True)
class Doorway:
    """An opening of clear ``width`` x ``height`` through the wall between rooms a and b.

    ``axis`` is the wall's normal ("x": the wall is the line x = const between
    a on the low side and b on the high side); ``center`` is the along-wall
    position of the opening's centre (world y for axis "x", world x for "y");
    [wall_lo, wall_hi] is the wall's extent along its normal; ``cell_a`` and
    ``cell_b`` index the cells of rooms a and b whose walls it is cut through.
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
    cell_a: int = 0
    cell_b: int = 0

    def side_of(self, room: int) -> str:
        if room == self.room_a:
            return "E" if self.axis == "x" else "N"
        if room == self.room_b:
            return "W" if self.axis == "x" else "S"
        raise ValueError(f"doorway {self.index} does not open into room {room}")

    def cell_of(self, room: int) -> int:
        if room == self.room_a:
            return self.cell_a
        if room == self.room_b:
            return self.cell_b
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
    """A window in an exterior wall: along-wall [s_lo, s_hi] and [sill, top] (metres) on ``side`` of cell
    ``cell`` of ``room``.

    There is no hole: the opening holds a bright panel, the daylight source.
    """

    index: int
    room: int
    side: str
    s_lo: float
    s_hi: float
    sill: float
    top: float
    cell: int = 0

    def keep_out_box(self, room: Room, depth: float = 0.15) -> Box:
        """The window, its frame and ``depth`` in front of it: wall furniture and pictures stay out."""
        return wall_box(room.cells[self.cell], self.side, self.s_lo - WINDOW_FRAME_M - 0.05,
                        self.s_hi + WINDOW_FRAME_M + 0.05, self.sill - 0.15, self.top + WINDOW_FRAME_M, depth)


def wall_box(cell: Cell, side: str, s0: float, s1: float, z0: float, z1: float, depth: float) -> Box:
    """A box against wall ``side`` of ``cell`` from along-wall s0 to s1, protruding ``depth`` into the cell."""
    o, u, n = cell.wall_frame(side)
    p0 = o + u * s0
    p1 = o + u * s1 + n * depth
    lo = np.minimum(p0, p1)
    hi = np.maximum(p0, p1)
    return Box((float(lo[0]), float(lo[1]), z0), (float(hi[0]), float(hi[1]), z1))


@dataclass
class FloorPlan:
    rooms: list[Room]
    doorways: list[Doorway]
    outer: tuple[float, float]  # W, H of the outer rectangle (interior of the exterior walls)
    wall_thickness: float
    windows: list[Window] = field(default_factory=list)
    voids: list[Cell] = field(default_factory=list)  # cells of the outer rectangle outside the building

    def exterior_intervals(self, room: Room, cell: int, side: str) -> list[tuple[float, float]]:
        """Along-wall intervals of a cell's side on the building's outline: the outer rectangle's edge, or
        where the side faces a cell outside the building."""
        c = room.cells[cell]
        w, h = self.outer
        eps = 1e-6
        on = {"S": c.y0 < eps, "N": c.y1 > h - eps, "W": c.x0 < eps, "E": c.x1 > w - eps}
        if on[side]:
            return [(0.0, c.side_length(side))]
        out = []
        t = self.wall_thickness
        for v in self.voids:
            faces = {"S": abs(c.y0 - v.y1 - t) < eps, "N": abs(v.y0 - c.y1 - t) < eps,
                     "W": abs(c.x0 - v.x1 - t) < eps, "E": abs(v.x0 - c.x1 - t) < eps}[side]
            if not faces:
                continue
            lo, hi = ((max(c.x0, v.x0), min(c.x1, v.x1)) if side in ("S", "N") else (max(c.y0, v.y0), min(c.y1, v.y1)))
            if hi > lo:
                out.append(c.along(side, lo, hi))
        return sorted(out)

    @property
    def floor_area(self) -> float:
        """Room floors plus doorway thresholds (square metres)."""
        return sum(r.area for r in self.rooms) + sum(d.width * (d.wall_hi - d.wall_lo) for d in self.doorways)


def adjacency(cells: list[Cell], t: float, min_overlap: float) -> dict[tuple[int, int], tuple[str, float, float, float, float]]:
    """Pairs of cell indices (a, b) sharing a wall with at least ``min_overlap`` metres in common.

    Value: (axis, overlap_lo, overlap_hi, wall_lo, wall_hi), a on the low side.
    """
    out = {}
    for i, a in enumerate(cells):
        for j, b in enumerate(cells):
            if abs(b.x0 - a.x1 - t) < 1e-6:
                lo, hi = max(a.y0, b.y0), min(a.y1, b.y1)
                if hi - lo >= min_overlap:
                    out[(i, j)] = ("x", lo, hi, a.x1, b.x0)
            if abs(b.y0 - a.y1 - t) < 1e-6:
                lo, hi = max(a.x0, b.x0), min(a.x1, b.x1)
                if hi - lo >= min_overlap:
                    out[(i, j)] = ("y", lo, hi, a.y1, b.y0)
    return out


def union_shape(a: Cell, b: Cell, axis: str) -> str:
    """The outline of two cells meeting across a wall line with normal ``axis``: "rectangle" (both ends of
    their extents along the line aligned), "L" (one end aligned) or "Z" (neither). In a guillotine partition
    ends are aligned exactly or differ by at least a room's side."""
    lo, hi = ((a.y0 - b.y0, a.y1 - b.y1) if axis == "x" else (a.x0 - b.x0, a.x1 - b.x1))
    aligned = (abs(lo) < 1e-6) + (abs(hi) < 1e-6)
    return ("Z", "L", "rectangle")[aligned]
