"""Acceptance checks of a generated scene: intersections, doorway clearance, reachability.

A scene that fails any check is rejected and regenerated from the next
derived seed (``pipeline.build_scene``). Every check returns a list of
human-readable problems; empty means the check passed.
"""

from __future__ import annotations

import numpy as np

from aclkit.recipe import MapParams, SceneParams
from aclkit.scene_format import TraversableMap
from pipeline.scene_plan import ScenePlan
from pipeline.traversable import free_area_in

INTERSECTION_TOL_M = 1e-6  # boxes that merely touch do not intersect


def _solid_boxes(plan: ScenePlan) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """lo (P, 3), hi (P, 3) of every solid part and the name of the object owning each."""
    lo, hi, owner = [], [], []
    for name, boxes in plan.architecture.boxes.items():
        for b, _ in boxes:
            lo.append(b.lo), hi.append(b.hi), owner.append(name)
    for o in plan.objects:
        for b, _ in o.parts:
            lo.append(b.lo), hi.append(b.hi), owner.append(o.name)
    return np.asarray(lo, np.float64).reshape(-1, 3), np.asarray(hi, np.float64).reshape(-1, 3), owner


def intersections(plan: ScenePlan) -> list[str]:
    """Pairs of different objects (furniture, skirting, door frames) whose parts overlap in 3D."""
    lo, hi, owner = _solid_boxes(plan)
    if len(lo) == 0:
        return []
    names = sorted(set(owner))
    ids = np.array([names.index(n) for n in owner])
    overlap = np.all(np.minimum(hi[:, None], hi[None]) - np.maximum(lo[:, None], lo[None]) > INTERSECTION_TOL_M, axis=2)
    overlap &= ids[:, None] != ids[None]
    i, j = np.nonzero(np.triu(overlap, 1))
    pairs = sorted({tuple(sorted((owner[a], owner[b]))) for a, b in zip(i, j)})
    return [f"{a} intersects {b}" for a, b in pairs]


def outside_rooms(plan: ScenePlan) -> list[str]:
    """Objects not inside a cell of the room they were placed in (they would cut through a wall or ceiling)."""
    out = []
    for o in plan.objects:
        if not plan.floor.rooms[o.room].contains(o.bounds):
            out.append(f"{o.name} leaves room {o.room}")
    return out


def doorway_obstructions(plan: ScenePlan, params: SceneParams) -> list[str]:
    """Objects inside a doorway's keep-out box (the opening plus ``doorway_clearance_m`` each side) or a window's."""
    h = max(r.height for r in plan.floor.rooms)
    out = []
    for d in plan.floor.doorways:
        box = d.keep_out_box(params.doorway_clearance_m, h)
        out += [f"{o.name} blocks doorway {d.index}" for o in plan.objects if o.bounds.overlaps(box)]
    for w in plan.floor.windows:
        box = w.keep_out_box(plan.floor.rooms[w.room])
        out += [f"{o.name} covers window {w.index}" for o in plan.objects if o.bounds.overlaps(box)]
    return out


def map_problems(plan: ScenePlan, tmap: TraversableMap, params: MapParams) -> list[str]:
    """Reachability on the traversable map: enough free area, every cell of every room, every doorway and the
    join of a room's two cells in the free component."""
    out = []
    free_m2 = float(tmap.free.sum()) * tmap.resolution ** 2
    if free_m2 < params.min_traversable_m2:
        out.append(f"traversable area {free_m2:.2f} m^2 < minimum {params.min_traversable_m2} m^2")
    for r in plan.floor.rooms:
        for k, c in enumerate(r.cells):
            a = free_area_in(tmap, c.x0, c.y0, c.x1, c.y1)
            if a < params.min_room_free_m2:
                part = f" part {k}" if len(r.cells) > 1 else ""
                out.append(f"room {r.index}{part} unreachable: {a:.2f} m^2 free in the connected component")
        for j in r.joins:
            x0, y0, x1, y1 = j.rect
            if not tmap.is_free(np.array([[(x0 + x1) / 2, (y0 + y1) / 2]]))[0]:
                out.append(f"the two parts of room {r.index} are not joined on the map")
    for d in plan.floor.doorways:
        mid = (d.wall_lo + d.wall_hi) / 2
        xy = np.array([[mid, d.center]]) if d.axis == "x" else np.array([[d.center, mid]])
        if not tmap.is_free(xy)[0]:
            out.append(f"doorway {d.index} between rooms {d.room_a} and {d.room_b} is not traversable")
    return out


def plan_problems(plan: ScenePlan, params: SceneParams) -> list[str]:
    """Every check that needs only the plan."""
    return intersections(plan) + outside_rooms(plan) + doorway_obstructions(plan, params)
