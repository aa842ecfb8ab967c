"""A whole indoor scene as plain Python data: rooms, doorways, architecture, furniture, lights.

``plan_scene`` draws everything from one explicitly passed numpy Generator;
no bpy is imported here, so plans are built and tested without Blender
(``pipeline.blender_scene`` translates a plan into Blender objects, and
``pipeline.meshing`` into the exported triangle mesh).

World frame: z up, metres, floor at z = 0, the building inside
[0, W] x [0, H] (interior faces of the exterior walls).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import stats

from aclkit.recipe import SceneParams
from aclkit.scene_format import RoomFootprint
from pipeline.architecture import Architecture, box_object_panels, build_architecture
from pipeline.floor_layout import plan_floor
from pipeline.floorplan import SIDES, WINDOW_MATERIAL, Cell, FloorPlan, Room, outline
from pipeline.furnishing import PlacedObject, RoomFurnisher, request_furniture
from pipeline.furniture import MaterialLibrary, TemplateFactory
from pipeline.geometry import Box, Panel, box_panels
from pipeline.materials import Material
from pipeline.shapes import Patch, part_surfaces

LIGHT_PANEL_M = 0.5  # side of a square ceiling light
LIGHT_SPACING_M = 2.6  # about one light per this many metres along each room axis
LIGHT_POWER_W = 30.0  # radiant power of one ceiling light (Cycles watts)
WINDOW_RADIANCE = 3.0  # daylight radiance of a window (W / m^2 / sr); its power follows from its area


@dataclass(frozen=True)
class Light:
    """A one-sided rectangular area light emitting along ``u_axis x v_axis``.

    ``center`` world metres; ``u_axis``, ``v_axis`` unit vectors in its plane;
    ``u_len``, ``v_len`` metres; ``power_w`` watts (Lambertian: radiance
    P / (pi A)); ``kind`` "ceiling" or "window".
    """

    center: tuple[float, float, float]
    u_axis: tuple[float, float, float]
    v_axis: tuple[float, float, float]
    u_len: float
    v_len: float
    power_w: float
    kind: str


@dataclass
class ScenePlan:
    """Everything needed to build the scene; see the module docstring for frames and units."""

    seed: int
    floor: FloorPlan
    architecture: Architecture
    objects: list[PlacedObject]
    materials: dict[str, Material]
    lights: list[Light]
    room_programs: list[str]
    similar_rooms: list[tuple[int, int]] = field(default_factory=list)

    def object_panels(self) -> dict[str, list[Panel | Patch]]:
        """Every named object's panels: architecture, furniture, light fittings (a fixed order)."""
        out: dict[str, list[Panel]] = dict(self.architecture.panels)
        for name, boxes in self.architecture.boxes.items():
            out[name] = box_object_panels(boxes)
        for obj in self.objects:
            out[obj.name] = [p for b, m in obj.parts for p in part_surfaces(b, m)]  # boxes and curved solids
        for r in self.floor.rooms:
            fittings = [lt for lt in self.lights if lt.kind == "ceiling"
                        and any(c.x0 < lt.center[0] < c.x1 and c.y0 < lt.center[1] < c.y1 for c in r.cells)]
            boxes = [Box((lt.center[0] - lt.u_len / 2, lt.center[1] - lt.v_len / 2, r.height - 0.02),
                         (lt.center[0] + lt.u_len / 2, lt.center[1] + lt.v_len / 2, r.height)) for lt in fittings]
            out[f"room{r.index}-lights"] = [p for b in boxes for p in box_panels(b, "light-panel")]
        return out

    @property
    def bounds(self) -> Box:
        w, h = self.floor.outer
        return Box((0.0, 0.0, 0.0), (w, h, max(r.height for r in self.floor.rooms)))


# ------------------------------------------------------------------ area targets


def split_mean_area(params: SceneParams, split: str) -> float:
    """The split's target mean floor area: val scenes are drawn like test scenes (``aclkit.recipe.SPLITS``)."""
    return params.area_mean_test_m2 if split in ("test", "val") else params.area_mean_train_m2


def target_area(params: SceneParams, split: str, quantile: float) -> float:
    """Floor area (m^2) at ``quantile`` of the split's Beta distribution on [area_min, area_max]."""
    if not 0.0 <= quantile <= 1.0:
        raise ValueError(f"quantile must lie in [0, 1], got {quantile}")
    lo, hi = params.area_min_m2, params.area_max_m2
    if hi - lo < 1e-9:
        return lo
    p = (split_mean_area(params, split) - lo) / (hi - lo)
    p = min(max(p, 1e-3), 1 - 1e-3)
    a, b = params.area_concentration * p, params.area_concentration * (1 - p)
    return float(lo + (hi - lo) * stats.beta.ppf(quantile, a, b))


def stratified_quantile(index: int, count: int, split_seed: int, jitter: float) -> float:
    """The quantile of scene ``index`` of ``count``: one stratum each, strata shuffled by ``split_seed``.

    Stratifying makes a split's mean area close to its target even for 15 scenes;
    ``jitter`` in [0, 1) places the scene inside its stratum.
    """
    if not (0 <= index < count):
        raise ValueError(f"scene index {index} outside a split of {count}")
    order = np.random.Generator(np.random.PCG64(split_seed)).permutation(count)
    return (int(order[index]) + jitter) / count


# ------------------------------------------------------------------ plan


def _assign_wall_materials(floor: FloorPlan, params: SceneParams, lib: MaterialLibrary,
                           rng: np.random.Generator) -> dict[tuple[int, int, str], str]:
    """Plain paint on ``textureless_wall_fraction`` of the wall area, textured finishes elsewhere; keys are
    (room, cell, side)."""
    walls = [(r.index, c, s) for r in floor.rooms for c in range(len(r.cells)) for s in SIDES]
    area = {w: floor.rooms[w[0]].cells[w[1]].side_length(w[2]) * floor.rooms[w[0]].height for w in walls}
    total = sum(area.values())
    paints = [lib.new("paint", rng) for _ in range(2)]
    finishes = [lib.new(k, rng, scale_m=s) for k, s in (("tiles", None), ("wood", None), ("fabric", 0.3))]
    order = [walls[i] for i in rng.permutation(len(walls))]
    target_textured = (1.0 - params.textureless_wall_fraction) * total
    textured, out = 0.0, {}
    room_paint = {r.index: paints[int(rng.integers(0, len(paints)))] for r in floor.rooms}
    for w in order:
        # Texture this wall if that brings the textured area closer to its target.
        if abs(textured + area[w] - target_textured) < abs(textured - target_textured):
            out[w] = finishes[int(rng.integers(0, len(finishes)))]
            textured += area[w]
        else:
            out[w] = room_paint[w[0]]
    return out


def _ceiling_lights(room: Room, objects: list[PlacedObject]) -> list[Light]:
    """A grid of ceiling lights in every cell of the room, each moved aside (or dropped) where a tall object
    reaches the ceiling."""
    return [lt for cell in room.cells for lt in _cell_lights(cell, room.height, objects)]


def _cell_lights(room: Cell, height: float, objects: list[PlacedObject]) -> list[Light]:
    nx = max(1, int(round((room.x1 - room.x0) / LIGHT_SPACING_M)))
    ny = max(1, int(round((room.y1 - room.y0) / LIGHT_SPACING_M)))
    tall = [o.bounds for o in objects if o.bounds.hi[2] > height - 0.1]
    half = LIGHT_PANEL_M / 2 + 0.05
    lights = []
    for i in range(nx):
        for j in range(ny):
            cx = room.x0 + (i + 0.5) * (room.x1 - room.x0) / nx
            cy = room.y0 + (j + 0.5) * (room.y1 - room.y0) / ny
            for dx, dy in ((0, 0), (0.8, 0), (-0.8, 0), (0, 0.8), (0, -0.8)):
                x, y = cx + dx, cy + dy
                panel = Box((x - half, y - half, 0.0), (x + half, y + half, height))
                inside = room.x0 + half <= x <= room.x1 - half and room.y0 + half <= y <= room.y1 - half
                if inside and not any(panel.overlaps_xy(b) for b in tall):
                    # u = +x, v = -y: emits along -z, down from the fitting's underside.
                    lights.append(Light((x, y, height - 0.021), (1.0, 0.0, 0.0), (0.0, -1.0, 0.0),
                                        LIGHT_PANEL_M, LIGHT_PANEL_M, LIGHT_POWER_W, "ceiling"))
                    break
    return lights


def _window_lights(floor: FloorPlan) -> list[Light]:
    """Each window's daylight: a rectangle 2 mm inside the room over the window panel, facing in."""
    out = []
    for wd in floor.windows:
        o, u, n = floor.rooms[wd.room].cells[wd.cell].wall_frame(wd.side)
        w, h = wd.s_hi - wd.s_lo, wd.top - wd.sill
        c = o + u * (wd.s_lo + w / 2) + n * 0.002 + np.array([0.0, 0.0, wd.sill + h / 2])
        # u x z is the inward normal (see Room.wall_frame).
        out.append(Light(tuple(float(x) for x in c), tuple(float(x) for x in u), (0.0, 0.0, 1.0), w, h,
                         float(np.pi * w * h * WINDOW_RADIANCE), "window"))
    return out


def plan_scene(params: SceneParams, area_m2: float, rng: np.random.Generator, seed: int = 0) -> ScenePlan:
    """Draw a scene of about ``area_m2`` floor area. Raises ValueError for a draw that must be redone.

    ``seed`` is only recorded (the randomness is ``rng``'s).
    """
    max_rooms = max(1, min(params.rooms_max, int(area_m2 // params.min_room_area_m2)))
    n_rooms = int(rng.integers(min(params.rooms_min, max_rooms), max_rooms + 1))
    floor = plan_floor(params, area_m2, n_rooms, rng)
    lib = MaterialLibrary(params.paint_variation)
    lib.add(Material("light-panel", "emitter", (1.0, 1.0, 1.0)))
    lib.add(Material(WINDOW_MATERIAL, "emitter", (0.85, 0.92, 1.0)))
    floor_mats = [lib.new(("wood", "tiles", "paint")[int(rng.choice(3, p=[0.5, 0.3, 0.2]))], rng) for _ in floor.rooms]
    ceiling = lib.add(Material("ceiling-paint", "paint", (0.93, 0.93, 0.92)))
    walls = _assign_wall_materials(floor, params, lib, rng)
    skirting = lib.add(Material("skirting", "plastic", (0.9, 0.89, 0.86)))
    frame = lib.new("wood", rng)
    arch = build_architecture(floor, floor_mats, ceiling, walls, skirting, frame)

    factory = TemplateFactory(lib, params.repetition, params.clutter)
    requests = [request_furniture(factory, r, rng) for r in floor.rooms]
    similar: list[tuple[int, int]] = []
    if len(floor.rooms) >= 2 and rng.uniform() < params.similar_rooms_probability:
        # The two one-function rooms (not a corridor, not the open-plan room) closest in size share one
        # furniture set (same templates); rooms with as many cells first (the set is placed cell by cell).
        pairs = [(len(a.cells) != len(b.cells), abs(a.area - b.area), a.index, b.index)
                 for a in floor.rooms for b in floor.rooms if a.index < b.index and a.kind == b.kind == "room"]
        if pairs:
            _, _, a, b = min(pairs)
            requests[b] = requests[a]
            similar.append((a, b))
    placed: list[PlacedObject] = []
    furnisher = RoomFurnisher(floor, params, placed)
    for room, req in zip(floor.rooms, requests):
        for group, hang_z, cell in req.groups:  # a shared set's cell may not exist in a one-cell room
            furnisher.place(room, group, rng, hang_z, None if cell is None else min(cell, len(room.cells) - 1))

    lights = [lt for r in floor.rooms for lt in _ceiling_lights(r, [o for o in placed if o.room == r.index])]
    lights += _window_lights(floor)
    return ScenePlan(seed, floor, arch, placed, dict(lib.materials), lights, [q.program for q in requests], similar)


# ------------------------------------------------------------------ statistics


def plan_statistics(plan: ScenePlan) -> dict[str, Any]:
    """Measured properties of a plan: areas (m^2), counts and the localisation challenges."""
    mats = plan.materials
    wall_area = sum(p.area for ps in plan.architecture.wall_panels.values() for p in ps)
    plain_wall = sum(p.area for ps in plan.architecture.wall_panels.values() for p in ps if not mats[p.material].textured)
    all_panels = [p for ps in plan.object_panels().values() for p in ps]
    surface = sum(p.area for p in all_panels)
    plain_surface = sum(p.area for p in all_panels if not mats[p.material].textured)
    by_template = Counter(o.template for o in plan.objects)
    kinds = {o.template: o.kind for o in plan.objects}
    groups = [{"kind": kinds[t], "template": t, "count": n} for t, n in sorted(by_template.items()) if n > 1]
    for o in plan.objects:  # identical parts inside one object (pillows on a bed, doors of a cabinet)
        for part, n in sorted(o.repeated_parts.items()):
            if n > 1:
                groups.append({"kind": part, "template": o.name, "count": n})
    similar = []
    for a, b in plan.similar_rooms:
        ta = Counter(o.template for o in plan.objects if o.room == a)
        tb = Counter(o.template for o in plan.objects if o.room == b)
        similar.append({"rooms": [a, b], "shared_objects": sum((ta & tb).values())})
    return {
        "floor_area_m2": round(plan.floor.floor_area, 4),
        "room_areas_m2": [round(r.area, 4) for r in plan.floor.rooms],
        "room_programs": list(plan.room_programs),
        "room_shapes": [r.shape if r.kind != "corridor" else "corridor" for r in plan.floor.rooms],
        "wall_height_m": round(plan.floor.rooms[0].height, 4),
        "doorways": [{"rooms": [d.room_a, d.room_b], "width_m": round(d.width, 4), "small_exit": d.small_exit}
                     for d in plan.floor.doorways],
        "textureless_wall_fraction": round(plain_wall / wall_area, 4),
        "textureless_surface_fraction": round(plain_surface / surface, 4),
        "repetition_groups": groups,
        "similar_rooms": similar,
        "lights": len(plan.lights),
        "windows": len(plan.floor.windows),
    }


def object_counts(plan: ScenePlan) -> dict[str, int]:
    """Placed objects by kind (furniture only; architecture is not counted)."""
    return dict(sorted(Counter(o.kind for o in plan.objects).items()))


def room_footprints(plan: ScenePlan) -> list[RoomFootprint]:
    """Each room's floor for ``scene.yaml``: its rectangles (cells and joins, whose union is the floor), its
    outline and its function (the scan stage reads the rooms from here)."""
    out = []
    for r, program in zip(plan.floor.rooms, plan.room_programs):
        rects = [[round(float(v), 6) for v in rect] for rect in r.rects]
        poly = [[round(float(x), 6), round(float(y), 6)] for x, y in outline(r.rects)]
        out.append(RoomFootprint(room=r.index, name=f"room {r.index} ({program})", function=program,
                                 shape=r.shape if r.kind != "corridor" else "corridor",
                                 area_m2=round(r.area, 4), rectangles=rects, polygon=poly))
    return out
