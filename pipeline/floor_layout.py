"""Drawing a floor plan (``plan_floor``): the cells of the outer rectangle, which of them merge into L-shaped and
open-plan rooms or lie outside, the corridor, the doorways and the windows (see ``pipeline.floorplan``).

All randomness comes from the passed numpy Generator, drawn in a fixed order: the same state gives the same
plan.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from aclkit.recipe import SceneParams
from pipeline.floorplan import (CORRIDOR_MIN_AREA_M2, DOOR_CASING_M, DOOR_END_MARGIN_M, DOOR_LINING_M,
                                DOOR_NEAR_CORNER, MIN_CELL_AREA_M2, MIN_JOIN_M, MIN_ROOM_SIDE_M, OPEN_PLAN_STUB_M,
                                SIDES, WINDOW_MIN_WALL_M, WINDOW_SILL_M, WINDOW_TOP_M, Cell, Doorway, FloorPlan,
                                Join, Room, Window, adjacency, union_shape)


# ------------------------------------------------------------------ partition


Rect = tuple[float, float, float, float]


def _partition(n: int, fractions: list[float], directions: list[bool], rect: Rect) -> list[Rect]:
    """Guillotine cells (x0, y0, x1, y1) of ``rect``: repeatedly split the largest cell across its longer side.

    ``fractions[i]`` is where split i falls; ``directions[i]`` breaks ties for square cells.
    """
    cells = [rect]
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


@dataclass(frozen=True)
class _Draws:
    """Every random number a floor plan's layout needs, drawn once: the layout is rescaled to the target
    area several times and must come out the same each time."""

    fractions: list[float]
    directions: list[bool]
    hall: float  # share of the outer width taken by the block at the corridor's end
    corridor_side: float  # where the corridor runs (both sides of it hold rooms when there is depth)
    corridor_width: float
    picks: list[float]  # choice of the cells that merge into rooms, and of the stubs' ends


def _corridor_cells(n_cells: int, d: _Draws, width: float, height: float, t: float) -> tuple[list[Rect], int]:
    """A hall-side block [0, xs] x [0, H] (one cell) and rows of cells along a corridor strip over [xs, W]:
    on both sides of it when the depth allows, else on one. Returns the cells and the corridor's index."""
    xs = _split_at(0.0, width, d.hall)
    cw = d.corridor_width + t  # the strip between the wall centre lines
    rows: list[Rect]
    if height - cw >= 2 * (MIN_ROOM_SIDE_M + t):
        yc = (MIN_ROOM_SIDE_M + t + cw / 2) + d.corridor_side * (height - 2 * (MIN_ROOM_SIDE_M + t) - cw)
        rows = [(xs, 0.0, width, yc - cw / 2), (xs, yc + cw / 2, width, height)]
        corridor = (xs, yc - cw / 2, width, yc + cw / 2)
    elif d.corridor_side < 0.5:
        rows, corridor = [(xs, cw, width, height)], (xs, 0.0, width, cw)
    else:
        rows, corridor = [(xs, 0.0, width, height - cw)], (xs, height - cw, width, height)
    k = n_cells - 1
    counts = [k] if len(rows) == 1 else [(k + 1) // 2, k // 2]
    cells: list[Rect] = [(0.0, 0.0, xs, height)]
    for row, m in zip(rows, counts):
        if m:
            cells += _partition(m, d.fractions, d.directions, row)
    return cells + [corridor], len(cells)


def _corridor_fits(n_rooms: int, area_m2: float, aspect: float, d: _Draws, t: float) -> bool:
    """Whether the rooms along a corridor would all keep MIN_ROOM_SIDE_M (about: before rescaling)."""
    width, height = float(np.sqrt(area_m2 * aspect)), float(np.sqrt(area_m2 / aspect))
    cw = d.corridor_width + t
    rows = 2 if height - cw >= 2 * (MIN_ROOM_SIDE_M + t) else 1
    per_row = -(-(n_rooms - 1) // rows)
    depth = (height - cw) / rows
    length = width - _split_at(0.0, width, d.hall)
    side = MIN_ROOM_SIDE_M + t + 0.2
    return depth >= side and length / per_row >= side and area_m2 / (n_rooms + 1) >= MIN_CELL_AREA_M2


def _shrink(cells: list[Rect], width: float, height: float, t: float) -> list[Cell]:
    """Cells less half a wall on every interior side."""
    eps = 1e-9
    return [Cell(x0 + (t / 2 if x0 > eps else 0.0), y0 + (t / 2 if y0 > eps else 0.0),
                 x1 - (t / 2 if x1 < width - eps else 0.0), y1 - (t / 2 if y1 < height - eps else 0.0))
            for x0, y0, x1, y1 in cells]


@dataclass(frozen=True)
class _Layout:
    cells: list[Cell]
    rooms: list[tuple[list[int], str]]  # cell indices and kind of each room
    joins: dict[tuple[int, int], tuple[float, float]]  # merged cell pair -> open interval (world, along the wall)
    voids: list[int]


def _layout(n_rooms: int, merges: int, open_plan: bool, corridor: bool, void: bool, d: _Draws,
            width: float, height: float, t: float) -> _Layout:
    """Cells of the outer rectangle and how they group into rooms (ValueError when the merges cannot be made)."""
    n_cells = n_rooms + merges + int(void)
    if corridor:
        raw, corridor_index = _corridor_cells(n_cells, d, width, height, t)
    else:
        raw, corridor_index = _partition(n_cells, d.fractions, d.directions, (0.0, 0.0, width, height)), -1
    cells = _shrink(raw, width, height, t)
    adj = adjacency(cells, t, MIN_JOIN_M)
    used = {corridor_index}
    picks = iter(d.picks)
    rooms: list[tuple[list[int], str]] = []
    joins: dict[tuple[int, int], tuple[float, float]] = {}
    for m in range(merges):
        kind = "open-plan" if open_plan and m == 0 else "room"
        free_pairs = sorted(e for e in adj if not (set(e) & used))
        shapes = {e: union_shape(cells[e[0]], cells[e[1]], adj[e][0]) for e in free_pairs}
        pairs = [e for e in free_pairs if shapes[e] == "L" or (kind == "open-plan" and shapes[e] == "rectangle")]
        if not pairs and not void:  # no L here: two cells make one larger rectangle, the room count stays
            pairs = [e for e in free_pairs if shapes[e] == "rectangle"]
        if not pairs:
            raise ValueError("no two cells make an L-shaped room")
        a, b = pairs[int(next(picks) * len(pairs))]
        _, lo, hi, _, _ = adj[(a, b)]
        if kind == "open-plan":  # a wall stub at one end keeps the living and kitchen parts apart
            stub = min(OPEN_PLAN_STUB_M[0] + next(picks) * (OPEN_PLAN_STUB_M[1] - OPEN_PLAN_STUB_M[0]),
                       hi - lo - MIN_JOIN_M)
            lo, hi = (lo + stub, hi) if next(picks) < 0.5 else (lo, hi - stub)
        joins[(a, b)] = (lo, hi)
        used |= {a, b}
        rooms.append(([a, b], kind))
    single = [i for i in range(len(cells)) if i not in used]
    voids = []
    if void:  # the cell left over lies outside the building (a one-room L-shaped flat)
        i = single.pop(int(next(picks) * len(single)))
        voids.append(i)
    rooms += [([i], "room") for i in single]
    rooms.sort(key=lambda r: min(r[0]))
    if corridor:
        rooms.append(([corridor_index], "corridor"))
    return _Layout(cells, rooms, joins, voids)


def _rooms(layout: _Layout, t: float, room_height: float) -> list[Room]:
    out = []
    for k, (ids, kind) in enumerate(layout.rooms):
        cells = tuple(layout.cells[i] for i in ids)
        joins = []
        if len(ids) == 2:
            a, b = ids
            lo_hi = layout.joins[(a, b)]
            adj = adjacency([layout.cells[a], layout.cells[b]], t, 0.0)
            if (0, 1) in adj:
                axis, _, _, wl, wh = adj[(0, 1)]
                joins.append(Join(0, 1, axis, lo_hi[0], lo_hi[1], wl, wh))
            else:
                axis, _, _, wl, wh = adj[(1, 0)]
                joins.append(Join(1, 0, axis, lo_hi[0], lo_hi[1], wl, wh))
        out.append(Room(k, cells, tuple(joins), room_height, kind))
    return out


def plan_floor(params: SceneParams, area_m2: float, n_rooms: int, rng: np.random.Generator) -> FloorPlan:
    """A floor plan of ``n_rooms`` rooms (a corridor comes on top) whose floor area is ``area_m2`` (within
    rounding).

    Raises ValueError when the draw gives a room narrower than MIN_ROOM_SIDE_M, merges that no two cells
    allow, or rooms that cannot all be joined by doorways (the caller regenerates).
    """
    t = params.wall_thickness_m
    aspect = float(rng.uniform(1.0, 1.7))
    n_draws = n_rooms + 4
    d = _Draws([float(x) for x in rng.uniform(0.36, 0.64, n_draws)], [bool(x) for x in rng.uniform(size=n_draws) < 0.5],
               float(rng.uniform(0.3, 0.45)), float(rng.uniform()),
               float(rng.uniform(params.corridor_width_min_m, params.corridor_width_max_m)),
               [float(x) for x in rng.uniform(size=2 * n_rooms + 4)])  # 3 for an open-plan room, 1 per L, 1 void
    room_height = float(rng.uniform(params.wall_height_min, params.wall_height_max))
    corridor = (rng.uniform() < params.corridor_probability and n_rooms >= 3 and area_m2 >= CORRIDOR_MIN_AREA_M2
                and _corridor_fits(n_rooms, area_m2, aspect, d, t))
    open_plan = rng.uniform() < params.open_plan_probability
    merges = int(open_plan) + int(rng.binomial(n_rooms, params.l_shaped_room_probability))
    void = False
    # Two cells per merged room only where the area gives every cell about MIN_CELL_AREA_M2.
    spare = int(area_m2 // MIN_CELL_AREA_M2) - n_rooms - int(corridor)
    merges = max(0, min(merges, n_rooms, spare))
    if n_rooms == 1 and merges and not open_plan:
        if spare >= 2:
            void = True  # a one-room flat is L-shaped only with a cell outside it
        else:
            merges = 0
    open_plan = open_plan and merges > 0
    # The drawn layout first; where it leaves a cell too narrow, the same draws with one merge fewer (a
    # one-room L keeps its merge and loses its outside cell only with it), then without the corridor.
    tries = [(m, corridor) for m in range(merges, -1, -1)]
    tries += [(m, False) for m in range(merges, -1, -1)] if corridor else []
    problem = ""
    for m, corr in tries:
        try:
            width, height, layout, rooms = _fit(n_rooms, m, open_plan and m > 0, corr, void and m > 0, d, area_m2,
                                                aspect, t, room_height)
        except ValueError as e:
            problem = str(e)
            continue
        narrow = [r.index for r in rooms if r.kind != "corridor"
                  and any(min(c.x1 - c.x0, c.y1 - c.y0) < MIN_ROOM_SIDE_M for c in r.cells)]
        if not narrow:
            break
        problem = f"rooms {narrow} are narrower than {MIN_ROOM_SIDE_M} m"
    else:
        raise ValueError(problem)
    voids = [layout.cells[i] for i in layout.voids]
    plan = FloorPlan(rooms, [], (float(width), float(height)), t, voids=voids)
    plan.doorways = _doorways(params, plan, rng)
    plan.windows = _windows(plan, params, rng)
    return plan


def _fit(n_rooms: int, merges: int, open_plan: bool, corridor: bool, void: bool, d: _Draws, area_m2: float,
         aspect: float, t: float, room_height: float) -> tuple[float, float, _Layout, list[Room]]:
    """The layout rescaled until interior walls and cells outside no longer eat into the target area."""
    width, height = float(np.sqrt(area_m2 * aspect)), float(np.sqrt(area_m2 / aspect))
    for _ in range(4):
        layout = _layout(n_rooms, merges, open_plan, corridor, void, d, width, height, t)
        rooms = _rooms(layout, t, room_height)
        scale = float(np.sqrt(area_m2 / sum(r.area for r in rooms)))
        width, height = width * scale, height * scale
    layout = _layout(n_rooms, merges, open_plan, corridor, void, d, width, height, t)
    return width, height, layout, _rooms(layout, t, room_height)


def _windows(plan: FloorPlan, params: SceneParams, rng: np.random.Generator) -> list[Window]:
    """Windows centred on exterior walls: the longest exterior wall of every room but a corridor has one
    (people put a window in every room they live in), any other with probability ``window_probability``;
    at most one per wall."""
    out: list[Window] = []
    if params.window_probability <= 0:
        return out
    for room in plan.rooms:
        if room.kind == "corridor":
            continue
        walls = []
        for ci in range(len(room.cells)):
            for side in SIDES:
                spans = [s for s in plan.exterior_intervals(room, ci, side) if s[1] - s[0] >= WINDOW_MIN_WALL_M]
                if spans:
                    walls.append((ci, side, max(spans, key=lambda s: s[1] - s[0])))
        longest = max(range(len(walls)), key=lambda k: walls[k][2][1] - walls[k][2][0]) if walls else -1
        for k, (ci, side, (lo, hi)) in enumerate(walls):
            u = rng.uniform(size=3)
            if k != longest and u[0] >= params.window_probability:
                continue
            length = hi - lo
            width = float(np.clip((0.35 + 0.2 * u[1]) * length, 0.8, min(2.0, length - 0.8)))
            centre = lo + length / 2 + (u[2] - 0.5) * 0.2 * (length - width - 0.8)
            top = min(WINDOW_TOP_M, room.height - 0.2)
            out.append(Window(len(out), room.index, side, centre - width / 2, centre + width / 2, WINDOW_SILL_M, top,
                              ci))
    return out


def _door_centre(lo: float, hi: float, width: float, margin: float, rng: np.random.Generator) -> float:
    """Where a door of ``width`` goes in the shared wall [lo, hi]: near one of its ends (a door hung by a
    corner leaves the wall to furniture) with probability DOOR_NEAR_CORNER, else anywhere along it."""
    a, b = lo + margin + width / 2, hi - margin - width / 2
    u = rng.uniform(size=3)
    if u[0] < DOOR_NEAR_CORNER:
        slack = min(0.3, b - a) * u[2]
        return a + slack if u[1] < 0.5 else b - slack
    return a + u[1] * (b - a)


def _doorways(params: SceneParams, plan: FloorPlan, rng: np.random.Generator) -> list[Doorway]:
    rooms, t = plan.rooms, plan.wall_thickness
    if len(rooms) == 1:
        return []
    margin = DOOR_LINING_M + DOOR_CASING_M + DOOR_END_MARGIN_M
    cells = [c for r in rooms for c in r.cells]
    owner = [(r.index, k) for r in rooms for k in range(len(r.cells))]
    cell_adj = adjacency(cells, t, params.doorway_width_min + 2 * margin)
    # Room adjacency: the longest shared wall between two rooms carries their door.
    walls: dict[tuple[int, int], tuple[int, int, tuple]] = {}
    for (i, j), v in sorted(cell_adj.items()):
        ra, rb = owner[i][0], owner[j][0]
        if ra == rb:
            continue
        key = (min(ra, rb), max(ra, rb))
        if key not in walls or v[2] - v[1] > walls[key][2][2] - walls[key][2][1]:
            walls[key] = (i, j, v)
    edges: list[tuple[int, int]] = []
    corridors = [r.index for r in rooms if r.kind == "corridor"]
    for e in sorted(walls):  # every room beside a corridor opens onto it
        if set(e) & set(corridors):
            edges.append(e)
    connected = {corridors[0]} if corridors else {int(rng.integers(0, len(rooms)))}
    for e in edges:
        connected |= set(e)
    # Random spanning tree (randomised Prim) over the room adjacency for the rest.
    while len(connected) < len(rooms):
        frontier = sorted(e for e in walls if (e[0] in connected) != (e[1] in connected))
        if not frontier:
            raise ValueError("rooms cannot all be joined by doorways")
        e = frontier[int(rng.integers(0, len(frontier)))]
        edges.append(e)
        connected |= set(e)
    degree = {r.index: sum(r.index in e for e in edges) for r in rooms}
    small_exit_room = None
    if rng.uniform() < params.small_exit_probability:
        leaves = sorted(r for r, d in degree.items() if d == 1 and r not in corridors)
        if leaves:
            small_exit_room = leaves[int(rng.integers(0, len(leaves)))]
    for e in sorted(walls):
        if e not in edges and small_exit_room not in e and rng.uniform() < params.extra_door_probability:
            edges.append(e)
    doorways = []
    for k, e in enumerate(edges):
        i, j, (axis, lo, hi, wall_lo, wall_hi) = walls[e]
        small = small_exit_room in e
        w = params.doorway_width_min if small else float(rng.uniform(params.doorway_width_min, params.doorway_width_max))
        w = min(w, hi - lo - 2 * margin)
        c = _door_centre(lo, hi, w, margin, rng)
        (ra, ca), (rb, cb) = owner[i], owner[j]
        doorways.append(Doorway(k, ra, rb, axis, c, w, params.doorway_height_m, wall_lo, wall_hi, small, ca, cb))
    return doorways
