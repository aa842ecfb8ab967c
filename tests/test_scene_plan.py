"""Scene plans without Blender: determinism, geometry rules, the challenge knobs, area statistics."""

from __future__ import annotations

from collections import deque
from dataclasses import replace

import numpy as np
import pytest

from aclkit.fileio import write_mesh_ply
from aclkit.recipe import SceneParams, derive_seed, load_recipe, scene_specs
from pipeline.checks import doorway_obstructions, intersections, map_problems, outside_rooms
from pipeline.floorplan import DOOR_LINING_M, WINDOW_MIN_WALL_M, adjacency, outline
from pipeline.furnishing import WALL_GAP_M
from pipeline.geometry import Box, quarter_turn_box
from pipeline.materials import Material, evaluate
from pipeline.meshing import build_mesh
from pipeline.scene_plan import plan_scene, plan_statistics, room_footprints, stratified_quantile, target_area

PARAMS = SceneParams(rooms_min=1, rooms_max=4, area_min_m2=25.0, area_max_m2=60.0, texture_spacing_m=0.05)


def _plans(params: SceneParams, area: float, seeds: range) -> list:
    out = []
    for s in seeds:
        try:
            out.append(plan_scene(params, area, np.random.Generator(np.random.PCG64(s)), s))
        except ValueError:
            continue  # a draw the builder would regenerate
    return out


@pytest.fixture(scope="module")
def plans():
    return _plans(PARAMS, 42.0, range(30))


def test_enough_draws_are_accepted(plans):
    assert len(plans) >= 20


def test_same_seed_same_mesh_bytes(tmp_path):
    def mesh_bytes(seed: int) -> bytes:
        params = replace(PARAMS, rooms_max=1)  # one room: no draw is rejected
        plan = plan_scene(params, 30.0, np.random.Generator(np.random.PCG64(seed)), seed)
        m = build_mesh(plan.object_panels(), plan.materials, 0.1, 0.5)
        path = tmp_path / f"{seed}.ply"
        write_mesh_ply(path, m.vertices, m.faces, m.colors)
        return path.read_bytes()

    a, b, c = mesh_bytes(11), mesh_bytes(11), mesh_bytes(12)
    assert a == b
    assert a != c


def test_no_intersections_rooms_or_blocked_doorways(plans):
    for plan in plans:
        assert intersections(plan) == []
        assert outside_rooms(plan) == []
        assert doorway_obstructions(plan, PARAMS) == []


def test_intersection_check_detects_overlap(plans):
    plan = next(p for p in plans if len(p.objects) >= 2)
    a, b = plan.objects[0], plan.objects[1]
    moved = [(box.translated(b.bounds.lo[0] - a.bounds.lo[0], b.bounds.lo[1] - a.bounds.lo[1]), m) for box, m in a.parts]
    plan.objects[0] = replace(a, parts=moved)
    assert any(b.name in p for p in intersections(plan))


def test_doorways_connect_all_rooms_and_are_wide_enough(plans):
    multi = [p for p in plans if len(p.floor.rooms) > 1]
    assert multi
    for plan in multi:
        adj = {r.index: set() for r in plan.floor.rooms}
        for d in plan.floor.doorways:
            assert d.width >= PARAMS.doorway_width_min - 1e-9
            assert d.height >= 1.9
            adj[d.room_a].add(d.room_b)
            adj[d.room_b].add(d.room_a)
        seen, todo = {0}, deque([0])
        while todo:
            for n in adj[todo.popleft()] - seen:
                seen.add(n)
                todo.append(n)
        assert seen == set(adj)
        for d in plan.floor.doorways:  # the wall cut leaves exactly the clear width between the linings
            frame = plan.architecture.boxes[f"door{d.index}-frame"]
            linings = [b for b, _ in frame if b.size[0 if d.axis == "y" else 1] == pytest.approx(DOOR_LINING_M)
                       and b.lo[2] == 0.0 and b.size[2] > d.height]
            along = sorted(b.lo[0 if d.axis == "y" else 1] for b in linings)
            assert along[1] - (along[0] + DOOR_LINING_M) == pytest.approx(d.width)


def test_floor_area_matches_target(plans):
    for plan in plans:
        assert plan.floor.floor_area == pytest.approx(42.0, rel=0.03)


def test_wall_heights_within_recipe_range(plans):
    for plan in plans:
        for r in plan.floor.rooms:
            assert PARAMS.wall_height_min <= r.height <= PARAMS.wall_height_max


def test_textureless_fraction_follows_knob():
    measured = {}
    for f in (0.2, 0.9):
        plans = _plans(replace(PARAMS, textureless_wall_fraction=f), 40.0, range(8))
        values = [plan_statistics(p)["textureless_wall_fraction"] for p in plans]
        measured[f] = float(np.mean(values))
        assert measured[f] == pytest.approx(f, abs=0.15)
    assert measured[0.9] > measured[0.2]


def _repetitions(params: SceneParams) -> int:
    total = 0
    for p in _plans(params, 45.0, range(10)):
        # Repeated furniture (copies of one template) and repeated soft parts (pillows, storage boxes).
        for g in plan_statistics(p)["repetition_groups"]:
            if g["kind"] in ("pillow", "storage-box", "picture", "pillar", "desk", "shelf", "chair"):
                total += g["count"]
    return total


def test_repetition_knob_increases_repeated_objects():
    assert _repetitions(replace(PARAMS, repetition=1.0)) > _repetitions(replace(PARAMS, repetition=0.0))


def test_similar_rooms_knob():
    base = replace(PARAMS, rooms_min=2, rooms_max=3)
    on = _plans(replace(base, similar_rooms_probability=1.0), 45.0, range(6))
    off = _plans(replace(base, similar_rooms_probability=0.0), 45.0, range(6))
    assert on and off
    on = [p for p in on if sum(r.kind == "room" for r in p.floor.rooms) >= 2]  # not a corridor or open-plan room
    assert len(on) >= 3
    for p in on:
        (pair,) = plan_statistics(p)["similar_rooms"]
        assert pair["shared_objects"] >= 1
        a, b = pair["rooms"]
        assert {o.template for o in p.objects if o.room == a} & {o.template for o in p.objects if o.room == b}
    assert all(plan_statistics(p)["similar_rooms"] == [] for p in off)


def test_small_exit_room_has_one_minimum_width_door():
    params = replace(PARAMS, rooms_min=3, rooms_max=3, small_exit_probability=1.0, extra_door_probability=1.0)
    plans = _plans(params, 50.0, range(8))
    assert plans
    for p in plans:
        small = [d for d in p.floor.doorways if d.small_exit]
        assert small
        degree = {r.index: sum(r.index in (d.room_a, d.room_b) for d in p.floor.doorways) for r in p.floor.rooms}
        for d in small:  # the small exit is the only door of one of its rooms, even with extra doors on
            assert min(degree[d.room_a], degree[d.room_b]) == 1
            assert d.width == pytest.approx(params.doorway_width_min)


def test_acl_synthetic_area_targets_match_the_paper_statistics():
    recipe = load_recipe("acl-synthetic")
    for split, count, mean in (("train", recipe.splits.train, recipe.scene.area_mean_train_m2),
                               ("test", recipe.splits.test, recipe.scene.area_mean_test_m2)):
        split_seed = derive_seed(recipe.seed, 101, 0 if split == "train" else 1)
        specs = [s for s in scene_specs(recipe) if s.split == split]
        areas = []
        for s in specs:
            jitter = float(np.random.Generator(np.random.PCG64(derive_seed(s.seed, 101))).uniform())
            areas.append(target_area(recipe.scene, split, stratified_quantile(s.index, count, split_seed, jitter)))
        assert len(areas) == count
        assert np.mean(areas) == pytest.approx(mean, abs=1.5)
        assert min(areas) >= recipe.scene.area_min_m2 and max(areas) <= recipe.scene.area_max_m2


def test_quarter_turns_keep_the_footprint_anchored():
    b = Box((0.1, 0.2, 0.0), (0.5, 0.3, 1.0))
    w, d = 0.6, 0.4
    for k in range(4):
        t = quarter_turn_box(b, k, w, d)
        bound = (w, d) if k % 2 == 0 else (d, w)
        assert 0 <= t.lo[0] and t.hi[0] <= bound[0] + 1e-12 and 0 <= t.lo[1] and t.hi[1] <= bound[1] + 1e-12
        assert sorted(t.size[:2]) == pytest.approx(sorted(b.size[:2]))
    assert quarter_turn_box(quarter_turn_box(b, 1, w, d), 3, d, w) == b


def test_materials_plain_constant_textured_varying_and_seeded():
    rng = np.random.Generator(np.random.PCG64(0))
    u, v = rng.uniform(0, 2, 2000), rng.uniform(0, 2, 2000)
    plain = evaluate(Material("p", "paint", (0.8, 0.7, 0.6)), u, v)
    assert np.ptp(plain, axis=0).max() == 0.0
    for kind in ("wood", "fabric", "tiles", "poster", "rug", "leaf", "books"):
        m = Material(kind, kind, (0.6, 0.4, 0.2), (0.2, 0.3, 0.5), 0.3, pattern_seed=5)
        c = evaluate(m, u, v)
        assert c.std(axis=0).max() > 0.02, kind
        assert np.array_equal(c, evaluate(replace(m, name="copy"), u, v))
    with pytest.raises(ValueError):
        Material("x", "marble", (0.5, 0.5, 0.5))


def test_paint_varies_slowly_and_seamlessly_by_world_position():
    rng = np.random.Generator(np.random.PCG64(1))
    xyz = rng.uniform(0, 4, (4000, 3))
    m = Material("p", "paint", (0.8, 0.7, 0.6), scale_m=1.0, pattern_seed=3, variation=0.03)
    u, v = rng.uniform(0, 2, 4000), rng.uniform(0, 2, 4000)
    c = evaluate(m, u, v, xyz)
    ratio = c / np.array([0.8, 0.7, 0.6])
    assert ratio.min() >= 0.97 - 1e-12 and ratio.max() <= 1.03 + 1e-12 and np.ptp(ratio) > 0.02
    # a function of the world position only: another panel's (u, v) at the same points gives the same colour
    assert np.array_equal(c, evaluate(m, rng.uniform(0, 2, 4000), rng.uniform(0, 2, 4000), xyz))
    # slow: 1 cm away, the shade moves by well under one 8-bit level (what centimetre-scale features see)
    near = evaluate(m, u, v, xyz + np.array([0.01, 0.0, 0.0]))
    assert np.abs(near - c).max() * 255 < 0.5
    with pytest.raises(ValueError, match="world positions"):
        evaluate(m, u, v)
    with pytest.raises(ValueError, match="only paint varies"):
        Material("w", "wood", (0.5, 0.4, 0.3), variation=0.03)


def test_mesh_vertex_spacing_follows_material_detail(plans):
    plan = plans[0]
    mesh = build_mesh(plan.object_panels(), plan.materials, 0.05, 0.5)
    tri = mesh.vertices[mesh.faces].astype(np.float64)
    # Each triangle is half a grid cell: its two shorter edges run along the grid (u and v), the longest is the
    # cell's diagonal. Curved and turned parts (pipeline.shapes) are refined the same way.
    lengths = np.sort(np.linalg.norm(np.stack([tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 1], tri[:, 0] - tri[:, 2]], 1),
                                     axis=2), axis=1)
    edges = lengths[:, 1]
    textured = np.array([plan.materials[mesh.material_names[i]].textured for i in mesh.face_material])
    assert edges[textured].max() <= 0.05 + 1e-6
    assert edges[~textured].max() <= 0.5 + 1e-6
    assert edges[~textured].max() > 0.05  # plain surfaces really are coarser


def test_textureless_walls_have_nearly_constant_vertex_colours(plans):
    plan = plans[0]
    walls = {name: ps for name, ps in plan.object_panels().items() if name.endswith("-walls")}
    mesh = build_mesh(walls, plan.materials, 0.05, 0.5)
    plain_area = textured_area = 0.0
    for mi, name in enumerate(mesh.material_names):
        sel = np.unique(mesh.faces[mesh.face_material == mi])
        if len(sel) == 0:
            continue
        spread = np.ptp(mesh.colors[sel].astype(int), axis=0).max()
        area = sum(p.area for ps in walls.values() for p in ps if p.material == name)
        if plan.materials[name].textured:
            assert spread > 10, name
            textured_area += area
        else:
            # plain paint only drifts slowly in shade (scene.paint_variation): at most +-3 % of its colour
            assert spread <= 2 * 0.03 * 255 + 1, name
            plain_area += area
    assert plain_area / (plain_area + textured_area) == pytest.approx(plan_statistics(plan)["textureless_wall_fraction"], abs=1e-3)


def test_windows_on_exterior_walls_lit_inwards(plans):
    with_windows = [p for p in plans if p.floor.windows]
    assert with_windows
    for plan in with_windows:
        w, h = plan.floor.outer
        windows = [lt for lt in plan.lights if lt.kind == "window"]
        assert len(windows) == len(plan.floor.windows)
        for wd, lt in zip(plan.floor.windows, windows):
            room = plan.floor.rooms[wd.room]
            spans = plan.floor.exterior_intervals(room, wd.cell, wd.side)
            assert any(lo <= wd.s_lo and wd.s_hi <= hi for lo, hi in spans)  # on the building's outline
            assert 0 < wd.sill < wd.top < room.height
            c = room.cells[wd.cell]
            centre = np.array([(c.x0 + c.x1) / 2, (c.y0 + c.y1) / 2, lt.center[2]])
            assert np.dot(np.cross(lt.u_axis, lt.v_axis), centre - np.asarray(lt.center)) > 0  # faces into the room
            assert -1e-9 <= lt.center[0] <= w + 1e-9 and -1e-9 <= lt.center[1] <= h + 1e-9
        ceiling = [lt for lt in plan.lights if lt.kind == "ceiling"]
        assert all(np.allclose(np.cross(lt.u_axis, lt.v_axis), [0, 0, -1]) for lt in ceiling)


# ------------------------------------------------------------------ layouts beyond rectangles


LAYOUT = replace(PARAMS, l_shaped_room_probability=0.6, open_plan_probability=0.5, corridor_probability=0.7)


@pytest.fixture(scope="module")
def layouts():
    """Plans with many L-shaped and open-plan rooms and corridors (55 m^2, 2-4 rooms)."""
    return _plans(replace(LAYOUT, rooms_min=2), 55.0, range(24))


def _shoelace(poly) -> float:
    x, y = np.asarray(poly, float).T
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def test_layouts_hold_l_shaped_open_plan_rooms_and_corridors(layouts):
    assert len(layouts) >= 16
    rooms = [r for p in layouts for r in p.floor.rooms]
    assert sum(r.shape == "L" for r in rooms) >= 4
    assert sum(r.kind == "open-plan" for r in rooms) >= 2
    assert sum(r.kind == "corridor" for r in rooms) >= 3
    for plan in layouts:
        assert intersections(plan) == [] and outside_rooms(plan) == [] and doorway_obstructions(plan, LAYOUT) == []
        assert plan.floor.floor_area == pytest.approx(55.0, rel=0.03)


def test_an_l_shaped_room_s_footprint_is_its_floor(layouts):
    for plan in layouts:
        for r, fp in zip(plan.floor.rooms, room_footprints(plan)):
            poly = outline(r.rects)
            assert _shoelace(poly) == pytest.approx(r.area, rel=1e-9)  # counter-clockwise, no overlaps
            assert fp.area_m2 == pytest.approx(r.area, abs=1e-4) and fp.polygon == [list(p) for p in
                                                                                    np.round(poly, 6).tolist()]
            if r.kind == "open-plan":  # the wall stub notches the outline of its two cells (a rectangle or an L)
                assert len(poly) in (8, 10) and fp.shape == r.shape
            elif r.shape == "L":
                assert len(poly) == 6 and len(r.cells) == 2 and fp.shape == "L"  # not a rectangle
            else:
                assert len(poly) == 4


def test_every_door_lies_on_a_wall_its_rooms_share(layouts):
    for plan in layouts:
        t = plan.floor.wall_thickness
        for d in plan.floor.doorways:
            a = plan.floor.rooms[d.room_a].cells[d.cell_a]
            b = plan.floor.rooms[d.room_b].cells[d.cell_b]
            if d.axis == "x":
                assert (d.wall_lo, d.wall_hi) == (a.x1, b.x0) and b.x0 - a.x1 == pytest.approx(t)
                lo, hi = max(a.y0, b.y0), min(a.y1, b.y1)
            else:
                assert (d.wall_lo, d.wall_hi) == (a.y1, b.y0) and b.y0 - a.y1 == pytest.approx(t)
                lo, hi = max(a.x0, b.x0), min(a.x1, b.x1)
            half = d.width / 2 + DOOR_LINING_M
            assert lo + 0.2 < d.center - half and d.center + half < hi - 0.2  # inside the shared wall, off its ends
            assert d.room_a != d.room_b


def test_corridors_connect_the_rooms_beside_them(layouts):
    with_corridor = [p for p in layouts if any(r.kind == "corridor" for r in p.floor.rooms)]
    assert with_corridor
    for plan in with_corridor:
        (corr,) = [r for r in plan.floor.rooms if r.kind == "corridor"]
        c = corr.cells[0]
        width = min(c.x1 - c.x0, c.y1 - c.y0)
        assert LAYOUT.corridor_width_min_m - 1e-9 <= width <= LAYOUT.corridor_width_max_m + 1e-9
        assert max(c.x1 - c.x0, c.y1 - c.y0) > 2 * width  # a strip, not a room
        assert not [w for w in plan.floor.windows if w.room == corr.index]
        cells = [cc for r in plan.floor.rooms for cc in r.cells]
        owner = [r.index for r in plan.floor.rooms for _ in r.cells]
        ci = cells.index(c)
        margin = 0.34  # lining, casing and the end margin each side
        walls = adjacency(cells, plan.floor.wall_thickness, LAYOUT.doorway_width_min + 2 * margin)
        beside = {owner[j] for (i, j) in walls if i == ci} | {owner[i] for (i, j) in walls if j == ci}
        doors = {d.room_a if d.room_b == corr.index else d.room_b for d in plan.floor.doorways
                 if corr.index in (d.room_a, d.room_b)}
        assert len(doors) >= 2 and beside <= doors  # every room beside the corridor opens onto it
        assert [o for o in plan.objects if o.room == corr.index and o.mount in ("wall", "free")] == []


def test_every_room_with_an_exterior_wall_has_a_window(layouts):
    for plan in layouts:
        for r in plan.floor.rooms:
            long_walls = [s for ci in range(len(r.cells)) for side in "SENW"
                          for s in plan.floor.exterior_intervals(r, ci, side) if s[1] - s[0] >= WINDOW_MIN_WALL_M]
            has = [w for w in plan.floor.windows if w.room == r.index]
            assert bool(has) == (bool(long_walls) and r.kind != "corridor"), (r.index, r.kind)
            for w in has:  # centred on its wall, give or take a tenth of the spare length
                (lo, hi), = [s for s in plan.floor.exterior_intervals(r, w.cell, w.side) if s[0] <= w.s_lo]
                assert abs((w.s_lo + w.s_hi) / 2 - (lo + hi) / 2) <= 0.1 * (hi - lo) + 1e-9


def _gap_xy(a: Box, b: Box) -> float:
    dx = max(a.lo[0] - b.hi[0], b.lo[0] - a.hi[0], 0.0)
    dy = max(a.lo[1] - b.hi[1], b.lo[1] - a.hi[1], 0.0)
    return float(np.hypot(dx, dy))


def _centre(b: Box) -> np.ndarray:
    return np.array([(b.lo[0] + b.hi[0]) / 2, (b.lo[1] + b.hi[1]) / 2])


def _back_gap(plan, o) -> float:
    """Distance from an object's back (opposite its front) to the wall of its cell behind it."""
    c = plan.floor.rooms[o.room].cells[o.cell]
    fx, fy = o.front
    b = o.bounds
    if abs(fy) > 0.99:
        return b.lo[1] - c.y0 if fy > 0 else c.y1 - b.hi[1]
    return b.lo[0] - c.x0 if fx > 0 else c.x1 - b.hi[0]


def test_furniture_is_placed_by_function(plans, layouts):
    seen = {"bed": 0, "desk": 0, "lounge": 0, "armchair": 0}
    for plan in plans + layouts:
        groups: dict[str, list] = {}
        for o in plan.objects:
            groups.setdefault(o.group, []).append(o)
        for tag, members in groups.items():
            kind = tag.rsplit("-", 1)[0]
            by = {}
            for o in members:
                by.setdefault(o.kind, []).append(o)
            if kind == "bed":  # head against a wall, nightstands beside it against the same wall
                (bed,) = by["bed"]
                assert _back_gap(plan, bed) == pytest.approx(WALL_GAP_M, abs=1e-6)
                for n in by.get("nightstand", []):
                    assert n.front == bed.front and _back_gap(plan, n) == pytest.approx(WALL_GAP_M, abs=1e-6)
                    assert _gap_xy(n.bounds, bed.bounds) <= 0.1
                seen["bed"] += 1
            elif kind == "desk":  # the chair within reach of the desk, facing it
                (desk,), (chair,) = by["desk"], [o for k, v in by.items() if k != "desk" for o in v]
                assert _back_gap(plan, desk) == pytest.approx(WALL_GAP_M, abs=1e-6)
                to_desk = _centre(desk.bounds) - _centre(chair.bounds)
                assert np.dot(chair.front, to_desk / np.linalg.norm(to_desk)) > 0.5
                assert _gap_xy(chair.bounds, desk.bounds) <= 0.3
                seen["desk"] += 1
            elif kind == "lounge":  # the sofa against a wall facing its coffee table, 0.35-0.5 m away
                (sofa,), (table,) = by["sofa"], by["table"]
                assert _back_gap(plan, sofa) == pytest.approx(WALL_GAP_M, abs=1e-6)
                to_table = _centre(table.bounds) - _centre(sofa.bounds)
                assert np.dot(sofa.front, to_table / np.linalg.norm(to_table)) > 0.95
                assert 0.35 - 1e-6 <= _gap_xy(sofa.bounds, table.bounds) <= 0.5 + 1e-6
                for arm in by.get("armchair", []):
                    to_table = _centre(table.bounds) - _centre(arm.bounds)
                    assert np.dot(arm.front, to_table / np.linalg.norm(to_table)) > 0.5
                    seen["armchair"] += 1
                seen["lounge"] += 1
    assert min(seen.values()) >= 2, seen


def test_open_plan_rooms_get_a_kitchen_and_a_lounge(layouts):
    rooms = [(p, r) for p in layouts for r in p.floor.rooms if r.kind == "open-plan"]
    assert rooms
    kitchens = sofas = 0
    for plan, r in rooms:
        assert plan.room_programs[r.index] == "living-kitchen"
        kinds = {o.kind for o in plan.objects if o.room == r.index}
        kitchens += "kitchen" in kinds
        sofas += "sofa" in kinds
    assert kitchens >= len(rooms) - 1 and sofas >= len(rooms) / 2, (len(rooms), kitchens, sofas)


def test_same_seed_same_plan_with_every_layout():
    def plan(seed: int):
        return plan_scene(replace(LAYOUT, rooms_min=3), 55.0, np.random.Generator(np.random.PCG64(seed)), seed)

    for seed in range(40):  # the first accepted draw
        try:
            a = plan(seed)
        except ValueError:
            continue
        if len({r.kind for r in a.floor.rooms}) > 1:
            break
    b = plan(seed)
    assert room_footprints(a) == room_footprints(b)
    assert a.floor.doorways == b.floor.doorways and a.floor.windows == b.floor.windows
    assert [(o.name, o.bounds, o.front) for o in a.objects] == [(o.name, o.bounds, o.front) for o in b.objects]


def test_l_shaped_room_cells_are_traversable_on_the_built_map():
    """An L-shaped one-room flat through mesh and map: both its cells and their join are free."""
    from aclkit.recipe import MapParams, Recipe
    from pipeline.build_scene import generate

    scene = replace(PARAMS, rooms_min=1, rooms_max=1, l_shaped_room_probability=1.0, open_plan_probability=0.0,
                    texture_spacing_m=0.1)
    recipe = Recipe(name="l-room", scene=scene, map=MapParams(resolution_m=0.05, min_traversable_m2=3.0))
    built = generate(recipe, 3, 32.0)
    (room,) = built.plan.floor.rooms
    assert room.shape == "L" and len(outline(room.rects)) == 6 and built.plan.floor.voids
    tmap = built.map_result.tmap
    assert map_problems(built.plan, tmap, recipe.map) == []
    for c in room.cells:
        from pipeline.traversable import free_area_in

        assert free_area_in(tmap, c.x0, c.y0, c.x1, c.y1) >= 2.0
    x0, y0, x1, y1 = room.joins[0].rect
    assert tmap.is_free(np.array([[(x0 + x1) / 2, (y0 + y1) / 2]]))[0]
    # The cell outside the building has no floor: nothing there is traversable.
    v = built.plan.floor.voids[0]
    assert not tmap.is_free(np.array([[(v.x0 + v.x1) / 2, (v.y0 + v.y1) / 2]]))[0]
