"""The scan planner enters every room: multi-room floor plans (with small exits, L-shaped and open-plan rooms,
corridors), the far-area bound, rooms read from scene.yaml, failures.

Maps are rasterised straight from ``pipeline.floor_layout`` plans (rooms with their joins, doorways and a few
furniture blocks), so these run in seconds without Blender or a renderer.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import yaml
from scipy import ndimage

from aclkit import fileio
from aclkit.recipe import ScanParams, SceneParams, SceneSpec, load_recipe
from aclkit.scene_format import SceneLayout, TraversableMap, write_traversable_map
from aclkit.synthetic import box_room
from pipeline.basis_scan import Rooms, ScanFailed, WalkPlanner, plan_basis_scan, plan_checked_walk
from pipeline.coverage import far_area, point_regions
from pipeline.floor_layout import plan_floor
from pipeline.scan_trajectory import (_coarse, plan_scan_walk, planning_grid, region_labels_from_map,
                                      region_labels_from_rooms)

RES = 0.05
RADIUS = 0.2  # the agent's radius: free space keeps this far from walls


def raster(floor, rng: np.random.Generator | None = None, blocks: int = 0) -> TraversableMap:
    """The traversable map of a floor plan: rooms shrunk by the agent radius, doorway passages, and optionally
    ``blocks`` furniture blocks per room (kept clear of doorways); the largest 4-connected part."""
    w, h = floor.outer
    free = np.zeros((int(np.ceil(h / RES)) + 2, int(np.ceil(w / RES)) + 2), bool)
    origin = (-RES, -RES)
    hh = free.shape[0]

    def box(x0, x1, y0, y1, value=True):
        r0, r1 = hh - int(np.floor((y1 - origin[1]) / RES)), hh - int(np.ceil((y0 - origin[1]) / RES))
        c0, c1 = int(np.ceil((x0 - origin[0]) / RES)), int(np.floor((x1 - origin[0]) / RES))
        free[max(r0, 0):max(r1, 0), max(c0, 0):max(c1, 0)] = value

    for r in floor.rooms:
        for c in r.cells:
            box(c.x0 + RADIUS, c.x1 - RADIUS, c.y0 + RADIUS, c.y1 - RADIUS)
        for j in r.joins:  # the open wall line between the room's cells, less the agent radius at its ends
            x0, y0, x1, y1 = j.rect
            if j.axis == "x":
                box(x0 - RADIUS - RES, x1 + RADIUS + RES, y0 + RADIUS, y1 - RADIUS)
            else:
                box(x0 + RADIUS, x1 - RADIUS, y0 - RADIUS - RES, y1 + RADIUS + RES)
    doors = []
    for d in floor.doorways:
        lo, hi = d.center - d.width / 2 + RADIUS, d.center + d.width / 2 - RADIUS
        if d.axis == "x":
            doors.append((d.wall_lo - 1.0, d.wall_hi + 1.0, d.center - d.width / 2 - 0.3, d.center + d.width / 2 + 0.3))
            box(d.wall_lo - RADIUS - RES, d.wall_hi + RADIUS + RES, lo, hi)
        else:
            doors.append((d.center - d.width / 2 - 0.3, d.center + d.width / 2 + 0.3, d.wall_lo - 1.0, d.wall_hi + 1.0))
            box(lo, hi, d.wall_lo - RADIUS - RES, d.wall_hi + RADIUS + RES)
    if rng is not None:
        for r in floor.rooms:
            if r.kind == "corridor":
                continue  # furniture would block a corridor
            for _ in range(blocks):
                c = r.cells[int(rng.integers(len(r.cells)))]
                sx, sy = rng.uniform(0.4, 1.2, 2)
                x0, y0 = rng.uniform(c.x0, c.x1 - sx), rng.uniform(c.y0, c.y1 - sy)
                if any(x0 < dx1 and x0 + sx > dx0 and y0 < dy1 and y0 + sy > dy0 for dx0, dx1, dy0, dy1 in doors):
                    continue
                before = free.copy()
                box(x0 - RADIUS, x0 + sx + RADIUS, y0 - RADIUS, y0 + sy + RADIUS, False)
                if ndimage.label(free)[1] > ndimage.label(before)[1]:
                    free[:] = before  # furniture that would cut a room off is not placed there
    labels, n = ndimage.label(free)
    if n > 1:
        free = labels == 1 + int(np.argmax(np.bincount(labels.ravel())[1:]))
    return TraversableMap(free, RES, origin)


def rects(floor) -> list[list[tuple[float, float, float, float]]]:
    """Each room's rectangles (its cells and joins)."""
    return [r.rects for r in floor.rooms]


def floors(n: int, small_exit: float = 1.0, rooms_min: int = 3, rooms_max: int = 4, **layout):
    """``n`` procedural floor plans of 30-70 m^2 (acl-synthetic's sizes), most with a minimum-width exit;
    ``layout`` overrides SceneParams' layout knobs (L-shaped rooms, open plan, corridors)."""
    params = SceneParams(rooms_min=rooms_min, rooms_max=rooms_max, small_exit_probability=small_exit, **layout)
    out, seed = [], 0
    while len(out) < n:
        rng = np.random.default_rng(1000 + seed)
        seed += 1
        try:
            out.append(plan_floor(params, float(rng.uniform(30.0, 70.0)), int(rng.integers(rooms_min, rooms_max + 1)),
                                  rng))
        except ValueError:
            continue
    return out


def keyframe_rooms(tmap, labels, walk) -> np.ndarray:
    rc = tmap.world_to_cell(walk.trajectory.positions[walk.keyframes, :2])
    return labels[rc[:, 0], rc[:, 1]]


CASES = [(i, floor) for i, floor in enumerate(floors(8))]


@pytest.mark.parametrize("case", CASES, ids=[f"plan{i}-{len(f.rooms)}rooms" for i, f in CASES])
def test_every_room_is_entered_and_the_far_area_stays_bounded(case):
    i, floor = case
    tmap = raster(floor, np.random.default_rng(i), blocks=2)
    labels = region_labels_from_rooms(tmap, rects(floor))
    params = ScanParams()
    walk = plan_scan_walk(tmap, labels, params, np.random.default_rng(i))
    assert tmap.is_free(walk.trajectory.positions[:, :2]).all()
    per_room = np.bincount(np.maximum(keyframe_rooms(tmap, labels, walk), 0), minlength=len(floor.rooms))
    assert (per_room > 0).all(), per_room
    far = far_area(tmap, walk.trajectory.positions[walk.keyframes, :2], params.far_radius_m)
    assert far.share <= params.far_area_max_share
    # Every room's most open place is walked to; the incompleteness is in skipped viewpoints inside rooms.
    assert walk.kept[walk.plan.core].all()
    assert set(walk.plan.region[walk.plan.core].tolist()) == set(range(len(floor.rooms)))


def test_small_exit_rooms_are_scanned_even_on_a_coarse_planning_grid():
    small = [f for f in floors(12) if any(d.small_exit for d in f.doorways)][:4]
    assert small
    cut = 0
    for floor in small:
        tmap = raster(floor)
        labels = region_labels_from_rooms(tmap, rects(floor))
        # A 30 cm planning grid can close the 40 cm passage of a minimum-width door: the grid must refine.
        params = ScanParams(planning_resolution_m=0.3)
        cut += ndimage.label(_coarse(tmap.free, 6), structure=np.ones((3, 3)))[1] > 1
        grid = planning_grid(tmap, params, labels)
        assert set(np.unique(grid.labels[grid.free]).tolist()) == set(range(len(floor.rooms)))
        walk = plan_scan_walk(tmap, labels, params, np.random.default_rng(0))
        per_room = np.bincount(np.maximum(keyframe_rooms(tmap, labels, walk), 0), minlength=len(floor.rooms))
        assert (per_room > 0).all(), per_room
        for d in floor.doorways:
            if d.small_exit:
                assert min(per_room[d.room_a], per_room[d.room_b]) >= 2, per_room
    assert cut  # the coarse grid did cut a small exit somewhere: the refinement was exercised


def test_map_regions_find_the_rooms_of_an_unfurnished_plan():
    for floor in floors(5):
        tmap = raster(floor)
        regions = region_labels_from_map(tmap, ScanParams().region_core_clearance_m, ScanParams().min_region_m2)
        rooms = region_labels_from_rooms(tmap, rects(floor))
        assert regions.max() + 1 == len(floor.rooms)
        for r in range(len(floor.rooms)):  # each region is (almost all) one room
            share = np.bincount(rooms[regions == r], minlength=len(floor.rooms)).max() / (regions == r).sum()
            assert share > 0.95


def test_the_scan_is_deterministic_and_the_seed_matters():
    floor = floors(1)[0]
    tmap = raster(floor, np.random.default_rng(5), blocks=2)
    labels = region_labels_from_rooms(tmap, rects(floor))
    a = plan_scan_walk(tmap, labels, ScanParams(), np.random.default_rng(7))
    b = plan_scan_walk(tmap, labels, ScanParams(), np.random.default_rng(7))
    c = plan_scan_walk(tmap, labels, ScanParams(), np.random.default_rng(8))
    np.testing.assert_array_equal(a.trajectory.positions, b.trajectory.positions)
    np.testing.assert_array_equal(a.keyframes, b.keyframes)
    assert a.kept.tolist() == b.kept.tolist()
    assert c.trajectory.positions.shape != a.trajectory.positions.shape or \
        not np.array_equal(c.trajectory.positions, a.trajectory.positions)


def test_skips_are_drawn_inside_rooms_and_restorable():
    floor = floors(3)[2]
    tmap = raster(floor)
    labels = region_labels_from_rooms(tmap, rects(floor))
    none = plan_scan_walk(tmap, labels, ScanParams(skip_probability=0.0), np.random.default_rng(1))
    some = plan_scan_walk(tmap, labels, ScanParams(skip_probability=0.9), np.random.default_rng(1))
    assert none.kept.all() and some.skipped.any() and not some.skipped[some.plan.core].any()
    assert len(some.keyframes) < len(none.keyframes)
    restored = plan_scan_walk(tmap, labels, ScanParams(skip_probability=0.9), np.random.default_rng(1),
                              keep=np.ones(len(some.kept), bool))
    assert restored.kept.all()
    np.testing.assert_array_equal(restored.trajectory.positions, none.trajectory.positions)


def test_the_frame_budget_skips_corners_and_turns_never_rooms():
    floor = floors(4)[3]
    tmap = raster(floor)
    labels = region_labels_from_rooms(tmap, rects(floor))
    free = plan_scan_walk(tmap, labels, ScanParams(skip_probability=0.0), np.random.default_rng(2))
    budget = len(free.keyframes) - 8
    tight = plan_scan_walk(tmap, labels, ScanParams(skip_probability=0.0, max_keyframes=budget),
                           np.random.default_rng(2))
    assert tight.skipped.any() and tight.kept[tight.plan.core].all()
    assert (len(tight.keyframes) <= budget) == tight.budget_met and tight.events
    impossible = plan_scan_walk(tmap, labels, ScanParams(max_keyframes=1), np.random.default_rng(2))
    assert not impossible.budget_met and "not met" in impossible.events[-1]
    # Then the turns are left out too, except in each room's most open place.
    core = impossible.plan.core
    assert impossible.looks[core].all() and not impossible.looks[~core].any()
    per_room = np.bincount(np.maximum(keyframe_rooms(tmap, labels, impossible), 0), minlength=len(floor.rooms))
    assert (per_room > 0).all()


def test_far_area_is_geodesic():
    free = np.zeros((40, 60), bool)  # a U: two 1 m corridors joined at the bottom, a wall between them
    free[2:38, 2:22] = True
    free[2:38, 38:58] = True
    free[30:38, 2:58] = True
    tmap = TraversableMap(free, RES, (0.0, 0.0))
    top_left = tmap.cell_to_world(np.array([[3, 12]]))
    far = far_area(tmap, top_left, 2.0)
    top_right = tmap.cell_to_world(np.array([[3, 48]]))[0]
    assert np.linalg.norm(top_right - top_left[0]) < 2.0  # close as the crow flies...
    assert far.far[3, 48] and not far.far[3, 12]  # ...but far along the floor
    assert 0 < far.share < 1 and far.largest_m2 == pytest.approx(far.area_m2)
    assert far_area(tmap, tmap.cell_to_world(np.argwhere(free)[::7]), 2.0).share == 0.0


def test_surface_points_belong_to_the_room_they_face():
    floor = floors(1)[0]
    tmap = raster(floor)
    labels = region_labels_from_rooms(tmap, rects(floor))
    r = floor.rooms[0].cells[0]
    # Points on room 0's wall faces (just inside its rectangle) at mid-height.
    pts = np.array([[r.x0 + 0.001, (r.y0 + r.y1) / 2, 1.2], [(r.x0 + r.x1) / 2, r.y0 + 0.001, 0.5]])
    assert point_regions(pts, tmap, labels).tolist() == [0, 0]


# ------------------------------------------------------------------ the stage: failures with a reason


def _two_room_scene(root, recipe_scan: dict):
    """A scene folder with a 2 x 2 m box mesh (never rendered here) and a two-room map without room labels."""
    free = np.zeros((int(round(4.6 / RES)), int(round(9.6 / RES))), bool)
    hh = free.shape[0]

    def box(x0, x1, y0, y1):
        free[hh - int(round(y1 / RES)):hh - int(round(y0 / RES)), int(round(x0 / RES)):int(round(x1 / RES))] = True

    box(0.3, 5.3, 0.3, 4.3)
    box(5.5, 9.3, 0.3, 4.3)
    box(5.2, 5.6, 2.0, 2.8)
    layout = SceneLayout(root)
    fileio.write_mesh_ply(layout.mesh, *box_room((9.6, 4.6, 2.5), spacing=0.5))
    write_traversable_map(layout.traversable_map, TraversableMap(free, RES, (0.0, 0.0)))
    recipe = root.parent / f"{root.name}.yaml"
    recipe.write_text(yaml.safe_dump({"name": "scan-rooms-test", "render": {"width": 80, "height": 60,
                                                                            "focal_px": 60.0},
                                      "scan": {"coverage_samples": 500, **recipe_scan}}))
    return layout, recipe


# Keyframes only by the first sample: thresholds nothing reaches, no turns.
NO_KEYFRAMES = {"keyframe_translation_m": 100.0, "keyframe_rotation_deg": 360.0, "look_around_deg": 0.0,
                "sweep_amplitude_deg": 0.0, "pitch_jitter_deg": 0.0}


def test_a_room_without_keyframes_fails_the_stage_with_the_reason(tmp_path):
    from pipeline.stages import stage_scan

    layout, recipe_file = _two_room_scene(tmp_path / "scene", NO_KEYFRAMES)
    recipe = load_recipe(recipe_file)
    with pytest.raises(ScanFailed, match=r"region \d has no keyframe"):
        plan_basis_scan(layout.root, recipe, seed=3)
    assert not layout.scan_plan.is_file() and layout.scan_plan.with_suffix(".png").is_file()
    reason = stage_scan(SceneSpec("scene", "train", 0, 3), recipe_file, layout.root)
    assert reason and "has no keyframe" in reason


def test_the_rescans_are_recorded():
    tmap = raster(floors(2)[1])
    labels = region_labels_from_map(tmap, 0.45, 1.0)
    rooms = Rooms(labels, [f"region {i}" for i in range(labels.max() + 1)], "traversable map")
    planner = WalkPlanner(tmap, rooms, scan_seed=9)
    # A far radius nothing meets: every rescan is tried, then the reason is given.
    checked = plan_checked_walk(planner, dataclasses.replace(ScanParams(), far_radius_m=0.01, far_area_max_share=0.01))
    assert checked.problem and "farther than 0.01 m" in checked.problem
    assert len(checked.rescans) == 4 and "spacing" in checked.rescans[-1]
    ok = plan_checked_walk(planner, ScanParams())
    assert ok.problem is None and ok.far.share <= 0.1


@pytest.mark.parametrize("case", CASES[:4], ids=[f"plan{i}" for i, _ in CASES[:4]])
def test_without_room_labels_the_map_regions_still_reach_every_room(case):
    """A bring-your-own mesh has no plan: the regions of its map stand in for rooms."""
    i, floor = case
    tmap = raster(floor, np.random.default_rng(i), blocks=2)
    params = ScanParams()
    regions = region_labels_from_map(tmap, params.region_core_clearance_m, params.min_region_m2)
    walk = plan_scan_walk(tmap, regions, params, np.random.default_rng(i))
    rooms = region_labels_from_rooms(tmap, rects(floor))
    assert (np.bincount(keyframe_rooms(tmap, regions, walk), minlength=regions.max() + 1) > 0).all()
    assert (np.bincount(keyframe_rooms(tmap, rooms, walk), minlength=len(floor.rooms)) > 0).all()
    assert far_area(tmap, walk.trajectory.positions[walk.keyframes, :2], 2.0).share <= params.far_area_max_share


def _scene_yaml(layout, floor, footprints=True, **meta):
    """scene.yaml of a scene with ``floor``'s rooms (their footprints when ``footprints``)."""
    from aclkit.scene_format import RoomFootprint, SceneMetadata, write_metadata
    from pipeline.floorplan import outline
    from pipeline.scene_folder import GENERATOR

    fps = [RoomFootprint(room=r.index, name=f"room {r.index} (office)", function="office", shape=r.shape,
                         area_m2=round(r.area, 4), rectangles=[list(x) for x in r.rects],
                         polygon=[list(p) for p in outline(r.rects)]) for r in floor.rooms]
    write_metadata(layout, SceneMetadata(scene_id=layout.root.name, seed=1, recipe="r", generator=GENERATOR,
                                         rooms=len(floor.rooms), room_footprints=fps if footprints else [], **meta))


def test_a_procedural_scene_s_rooms_come_from_scene_yaml(tmp_path):
    """The scan reads the rooms scene.yaml records (no rebuilding from the seed); without them, map regions."""
    from aclkit.scene_format import read_metadata
    from pipeline.basis_scan import scene_rooms

    floor = next(f for f in floors(20, rooms_min=2, rooms_max=3, l_shaped_room_probability=1.0)
                 if any(r.shape == "L" for r in f.rooms))
    layout = SceneLayout(tmp_path / "scene")
    tmap = raster(floor)
    _scene_yaml(layout, floor)
    back = read_metadata(layout).room_footprints  # the footprints round-trip through the YAML
    assert [fp.rectangles for fp in back] == [[list(x) for x in r.rects] for r in floor.rooms]
    assert any(fp.shape == "L" and len(fp.polygon) == 6 for fp in back)
    rooms = scene_rooms(layout, tmap, ScanParams())
    assert rooms.source == "scene.yaml" and rooms.names[0] == "room 0 (office)"
    np.testing.assert_array_equal(rooms.labels, region_labels_from_rooms(tmap, rects(floor)))
    # An L-shaped room is one region: both its cells carry its label.
    lroom = next(r for r in floor.rooms if r.shape == "L")
    for c in lroom.cells:
        rc = tmap.world_to_cell(np.array([[(c.x0 + c.x1) / 2, (c.y0 + c.y1) / 2]]))[0]
        assert rooms.labels[rc[0], rc[1]] == lroom.index
    # No footprints recorded (an older scene, an imported mesh): the map's regions, and the reason.
    _scene_yaml(layout, floor, footprints=False)
    rooms = scene_rooms(layout, tmap, ScanParams())
    assert rooms.source == "traversable map" and "no room footprints" in rooms.note


def test_footprints_that_do_not_fit_are_a_format_error(tmp_path):
    from aclkit.fileio import FormatError
    from aclkit.scene_format import RoomFootprint, SceneMetadata, write_metadata

    layout = SceneLayout(tmp_path / "scene")
    bad = RoomFootprint(room=0, name="room 0", function="office", shape="L", area_m2=1.0,
                        rectangles=[[1.0, 0.0, 0.0, 1.0]], polygon=[[0, 0], [1, 0], [1, 1], [0, 1]])
    with pytest.raises(FormatError, match="rectangle"):
        write_metadata(layout, SceneMetadata(scene_id="s", seed=1, recipe="r", generator="g", room_footprints=[bad]))
    ok = dataclasses.replace(bad, rectangles=[[0.0, 0.0, 1.0, 1.0]])
    with pytest.raises(FormatError, match="2 rooms"):
        write_metadata(layout, SceneMetadata(scene_id="s", seed=1, recipe="r", generator="g", rooms=2,
                                             room_footprints=[ok]))


LAYOUTS = {"L-shaped": {"l_shaped_room_probability": 1.0, "open_plan_probability": 0.0},
           "open-plan": {"open_plan_probability": 1.0},
           "corridor": {"corridor_probability": 1.0, "rooms_min": 3, "rooms_max": 4}}


@pytest.mark.parametrize("kind", sorted(LAYOUTS))
def test_non_rectangular_rooms_and_corridors_are_entered_and_scanned(kind):
    """Every room of plans with L-shaped rooms, open-plan rooms or a corridor gets keyframes in each of its
    cells' share of the map, and the far-area bound holds."""
    knobs = dict(LAYOUTS[kind])
    lo, hi = knobs.pop("rooms_min", 2), knobs.pop("rooms_max", 3)
    want = {"L-shaped": lambda r: r.shape == "L", "open-plan": lambda r: r.kind == "open-plan",
            "corridor": lambda r: r.kind == "corridor"}[kind]
    cases = [f for f in floors(30, small_exit=0.0, rooms_min=lo, rooms_max=hi, **knobs)
             if any(want(r) for r in f.rooms)][:2]
    assert cases
    for i, floor in enumerate(cases):
        tmap = raster(floor, np.random.default_rng(i), blocks=1)
        labels = region_labels_from_rooms(tmap, rects(floor))
        params = ScanParams()
        walk = plan_scan_walk(tmap, labels, params, np.random.default_rng(i))
        per_room = np.bincount(np.maximum(keyframe_rooms(tmap, labels, walk), 0), minlength=len(floor.rooms))
        assert (per_room > 0).all(), per_room
        far = far_area(tmap, walk.trajectory.positions[walk.keyframes, :2], params.far_radius_m)
        assert far.share <= params.far_area_max_share
        for r in floor.rooms:  # each cell of a two-cell room is mostly within reach of a keyframe
            rc = np.argwhere(labels == r.index)
            xy = tmap.cell_to_world(rc)
            for c in r.cells:
                mine = (xy[:, 0] > c.x0) & (xy[:, 0] < c.x1) & (xy[:, 1] > c.y0) & (xy[:, 1] < c.y1)
                assert mine.any()
                assert (~far.far[rc[mine, 0], rc[mine, 1]]).mean() > 0.5
