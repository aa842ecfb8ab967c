"""Scene plans without Blender: determinism, geometry rules, the challenge knobs, area statistics."""

from __future__ import annotations

from collections import deque
from dataclasses import replace

import numpy as np
import pytest

from aclkit.fileio import write_mesh_ply
from aclkit.recipe import SceneParams, derive_seed, load_recipe, scene_specs
from pipeline.checks import doorway_obstructions, intersections, outside_rooms
from pipeline.floorplan import DOOR_LINING_M
from pipeline.geometry import Box, quarter_turn_box
from pipeline.materials import Material, evaluate
from pipeline.meshing import build_mesh
from pipeline.scene_plan import plan_scene, plan_statistics, stratified_quantile, target_area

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


def test_textureless_walls_have_constant_vertex_colours(plans):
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
            assert spread == 0, name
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
            assert wd.side in plan.floor.exterior_sides(room)
            assert 0 < wd.sill < wd.top < room.height
            centre = np.array([(room.x0 + room.x1) / 2, (room.y0 + room.y1) / 2, lt.center[2]])
            assert np.dot(np.cross(lt.u_axis, lt.v_axis), centre - np.asarray(lt.center)) > 0  # faces into the room
            assert -1e-9 <= lt.center[0] <= w + 1e-9 and -1e-9 <= lt.center[1] <= h + 1e-9
        ceiling = [lt for lt in plan.lights if lt.kind == "ceiling"]
        assert all(np.allclose(np.cross(lt.u_axis, lt.v_axis), [0, 0, -1]) for lt in ceiling)
