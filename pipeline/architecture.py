"""The building's geometry from a floor plan: floors, ceilings, walls with doorway and window cuts, skirting
boards, door linings and casings, window frames (world frame, metres).

Walls are one-sided panels on every side of every cell of a room, less the intervals where the room's two
cells are joined (``pipeline.floorplan.Join``); the strip of floor through a join gets its own floor and
ceiling, and the two short faces of wall at its ends. Skirting runs along every wall face but across
doorways (it stops at the casings); casings frame each doorway on both wall faces and linings line its cut.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.floorplan import (CASING_DEPTH_M, DOOR_CASING_M, DOOR_LINING_M, SIDES, SKIRTING_DEPTH_M,
                                SKIRTING_HEIGHT_M, WINDOW_FRAME_DEPTH_M, WINDOW_FRAME_M, WINDOW_MATERIAL, Cell,
                                Doorway, FloorPlan, Join, Room, wall_box)
from pipeline.geometry import Box, Panel, box_panels

WallKey = tuple  # (room, cell, side) of a cell's wall, or (room, "join", k, end) of a join's end face


@dataclass
class Architecture:
    """Panels and boxes of the building, grouped into named objects."""

    panels: dict[str, list[Panel]]  # object name -> panels
    wall_panels: dict[WallKey, list[Panel]]  # every wall face's panels (for statistics)
    boxes: dict[str, list[tuple[Box, str]]]  # object name -> (box, material): skirting, door and window frames


def wall_openings(plan: FloorPlan, room: Room, cell: int, side: str) -> list[tuple[float, float, Doorway]]:
    """Along-wall intervals (s_lo, s_hi) cut for doorways (clear width plus linings) in a cell's wall, sorted."""
    out = []
    c = room.cells[cell]
    for d in plan.doorways:
        if room.index in (d.room_a, d.room_b) and d.side_of(room.index) == side and d.cell_of(room.index) == cell:
            half = d.width / 2 + DOOR_LINING_M
            s0, s1 = c.along(side, d.center - half, d.center + half)
            out.append((s0, s1, d))
    return sorted(out, key=lambda x: x[0])


def _segments(length: float, cuts: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """[0, length] minus the cut intervals."""
    segs, s = [], 0.0
    for lo, hi in sorted(cuts):
        if lo > s + 1e-9:
            segs.append((s, lo))
        s = max(s, hi)
    if length > s + 1e-9:
        segs.append((s, length))
    return segs


def join_end_faces(join: Join) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """(origin, along-face axis, width) of the two wall faces closing a join's strip at its ends; each faces
    into the strip (u x z inward, as ``Cell.wall_frame``)."""
    x0, y0, x1, y1 = join.rect
    if join.axis == "x":  # the strip runs along y: faces at y = lo (facing +y) and y = hi (facing -y)
        return [(np.array([x1, y0, 0.0]), np.array([-1.0, 0.0, 0.0]), x1 - x0),
                (np.array([x0, y1, 0.0]), np.array([1.0, 0.0, 0.0]), x1 - x0)]
    return [(np.array([x0, y0, 0.0]), np.array([0.0, 1.0, 0.0]), y1 - y0),  # at x = lo, facing +x
            (np.array([x1, y1, 0.0]), np.array([0.0, -1.0, 0.0]), y1 - y0)]


def _face_box(o: np.ndarray, u: np.ndarray, s0: float, s1: float, z0: float, z1: float, depth: float) -> Box:
    n = np.array([u[1], -u[0], 0.0])  # u x z: into the room
    p0, p1 = o + u * s0, o + u * s1 + n * depth
    lo, hi = np.minimum(p0, p1), np.maximum(p0, p1)
    return Box((float(lo[0]), float(lo[1]), z0), (float(hi[0]), float(hi[1]), z1))


def _cell_walls(plan: FloorPlan, room: Room, ci: int, side: str, mat: str, frame_material: str,
                skirting_material: str, panels: dict, boxes: dict) -> tuple[list[Panel], list]:
    """One cell side's wall panels (cut for doorways, windows and the room's join) and its skirting; window
    glass, window frames and door casings go straight into ``panels`` / ``boxes``."""
    cell: Cell = room.cells[ci]
    r, h = room.index, room.height
    o, u, _ = cell.wall_frame(side)
    length = cell.side_length(side)
    openings = wall_openings(plan, room, ci, side)
    windows = [wd for wd in plan.windows if wd.room == r and wd.cell == ci and wd.side == side]
    joined = room.open_intervals(ci, side)
    side_panels = []
    cuts = [(lo, hi) for lo, hi, _ in openings] + [(wd.s_lo, wd.s_hi) for wd in windows] + joined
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
            (wall_box(cell, side, wd.s_lo - f, wd.s_lo, wd.sill, wd.top, dep), frame_material),
            (wall_box(cell, side, wd.s_hi, wd.s_hi + f, wd.sill, wd.top, dep), frame_material),
            (wall_box(cell, side, wd.s_lo - f, wd.s_hi + f, wd.top, wd.top + f, dep), frame_material),
            (wall_box(cell, side, wd.s_lo - f, wd.s_hi + f, wd.sill - 0.03, wd.sill, 2 * dep), frame_material),
        ]
    skirting = []
    casing_cuts = [(lo - DOOR_CASING_M, hi + DOOR_CASING_M) for lo, hi, _ in openings] + joined
    for s0, s1 in _segments(length, casing_cuts):
        skirting.append((wall_box(cell, side, s0, s1, 0.0, SKIRTING_HEIGHT_M, SKIRTING_DEPTH_M), skirting_material))
    for lo, hi, d in openings:  # casings on this room's face of the wall
        top = d.height + DOOR_LINING_M
        frame = boxes.setdefault(f"door{d.index}-frame", [])
        frame.append((wall_box(cell, side, lo - DOOR_CASING_M, lo, 0.0, top, CASING_DEPTH_M), frame_material))
        frame.append((wall_box(cell, side, hi, hi + DOOR_CASING_M, 0.0, top, CASING_DEPTH_M), frame_material))
        frame.append((wall_box(cell, side, lo - DOOR_CASING_M, hi + DOOR_CASING_M, top, top + DOOR_CASING_M,
                               CASING_DEPTH_M), frame_material))
    return side_panels, skirting


def build_architecture(plan: FloorPlan, floor_materials: list[str], ceiling_material: str,
                       wall_materials: dict[WallKey, str], skirting_material: str,
                       frame_material: str) -> Architecture:
    """Floors, ceilings, walls with doorway and window cuts, skirting, door and window frames (world frame).

    ``wall_materials`` holds a material for every (room, cell, side); a join's end faces take the material
    of the wall they continue (cell a's side).
    """
    panels: dict[str, list[Panel]] = {}
    wall_panels: dict[WallKey, list[Panel]] = {}
    boxes: dict[str, list[tuple[Box, str]]] = {}
    for room in plan.rooms:
        r, h = room.index, room.height
        # Floor textures use world coordinates so the pattern runs on through joins and doorways.
        floors, ceilings = [], []
        for x0, y0, x1, y1 in room.rects:
            floors.append(Panel((x0, y0, 0.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), x1 - x0, y1 - y0, floor_materials[r],
                                (x0, y0)))
            ceilings.append(Panel((x0, y1, h), (1.0, 0.0, 0.0), (0.0, -1.0, 0.0), x1 - x0, y1 - y0, ceiling_material))
        panels[f"room{r}-floor"] = floors
        panels[f"room{r}-ceiling"] = ceilings
        walls, skirting = [], []
        for ci in range(len(room.cells)):
            for side in SIDES:
                side_panels, side_skirting = _cell_walls(plan, room, ci, side, wall_materials[(r, ci, side)],
                                                         frame_material, skirting_material, panels, boxes)
                wall_panels[(r, ci, side)] = side_panels
                walls += side_panels
                skirting += side_skirting
        for k, join in enumerate(room.joins):
            mat = wall_materials[(r, join.cell_a, join.side_of(join.cell_a))]
            for end, (o, u, width) in enumerate(join_end_faces(join)):
                face = [Panel(tuple(o), tuple(u), (0.0, 0.0, 1.0), width, h, mat)]
                wall_panels[(r, "join", k, end)] = face
                walls += face
                skirting.append((_face_box(o, u, 0.0, width, 0.0, SKIRTING_HEIGHT_M, SKIRTING_DEPTH_M),
                                 skirting_material))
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
