"""Traversable maps, mesh export and scan import, without Blender (Open3D and Mitsuba only)."""

from __future__ import annotations

import math
import subprocess
import sys
from dataclasses import replace

import numpy as np
import open3d as o3d
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from aclkit.exchange import list_7scenes_frames, read_7scenes_frame
from aclkit.fileio import read_mesh_ply, write_mesh_ply
from aclkit.recipe import MapParams, Recipe, SceneParams, Splits
from aclkit.scene_format import SceneLayout, read_metadata, read_traversable_map, verify_manifest
from pipeline.build_scene import attempt_seed, generate
from pipeline.checks import map_problems
from pipeline.geometry import Box, Panel, box_panels
from pipeline.import_mesh import import_mesh, parse_up, read_mesh, rotation_to_z
from pipeline.materials import Material
from pipeline.meshing import build_mesh
from pipeline.scene_folder import emitters_from_lights, write_mesh_map_preview
from pipeline.traversable import _rasterise_band, clearance_by_rays, compute_map

MAP = MapParams(resolution_m=0.04, agent_radius_m=0.2)
BAND_HEIGHTS = np.array([0.06, 0.3, 0.75, 1.2, 1.6, 1.99])  # inside [step_height, body_height]


def _paint() -> dict[str, Material]:
    return {"paint": Material("paint", "paint", (0.8, 0.8, 0.8))}


def _room_with_obstacles() -> tuple[np.ndarray, np.ndarray]:
    """A closed 4 x 3 m room (floor, 4 walls) with a table, a wall cabinet and a closed pen of thin boxes."""
    z = (0.0, 0.0, 1.0)
    panels = [Panel((0, 0, 0), (1, 0, 0), (0, 1, 0), 4.0, 3.0, "paint"),
              Panel((4, 0, 0), (-1, 0, 0), z, 4.0, 2.5, "paint"), Panel((4, 3, 0), (0, -1, 0), z, 3.0, 2.5, "paint"),
              Panel((0, 3, 0), (1, 0, 0), z, 4.0, 2.5, "paint"), Panel((0, 0, 0), (0, 1, 0), z, 3.0, 2.5, "paint")]
    boxes = [Box((0.8, 0.9, 0.0), (1.6, 1.5, 0.75)),
             Box((0.0, 2.6, 1.0), (1.5, 3.0, 1.3)),  # a wall cabinet hung between 1.0 and 1.3 m
             # a 1.4 m square pen whose inside is clear but unreachable
             Box((2.3, 1.0, 0.0), (3.7, 1.05, 1.0)), Box((2.3, 2.35, 0.0), (3.7, 2.4, 1.0)),
             Box((2.3, 1.05, 0.0), (2.35, 2.35, 1.0)), Box((3.65, 1.05, 0.0), (3.7, 2.35, 1.0))]
    for b in boxes:
        panels += box_panels(b, "paint")
    m = build_mesh({"room": panels}, _paint(), 0.5, 0.5)
    return m.vertices, m.faces


def test_rasteriser_marks_exactly_the_cells_a_vertical_wall_crosses():
    res, x_wall = 0.05, 1.234
    m = build_mesh({"w": [Panel((x_wall, 0.5, 0.0), (0, 1, 0), (0, 0, 1), 2.0, 2.5, "paint")]}, _paint(), 0.3, 0.3)
    grid = _rasterise_band(m.vertices.astype(np.float64), m.faces.astype(np.int64), 0.05, 2.0, 0.0, 0.0, res, 80, 60)
    expected = np.zeros_like(grid)
    col = int(math.floor(x_wall / res))
    rows = [j for j in range(80) if j * res <= 2.5 and (j + 1) * res >= 0.5]
    expected[rows, col] = True
    assert np.array_equal(grid, expected)
    above = _rasterise_band(m.vertices.astype(np.float64), m.faces.astype(np.int64), 2.6, 3.0, 0.0, 0.0, res, 80, 60)
    assert not above.any()


def test_rasteriser_covers_a_clipped_slanted_triangle():
    res = 0.02
    tri = np.array([[0.1, 0.1, -0.5], [1.5, 0.3, 1.0], [0.4, 1.4, 3.0]])
    grid = _rasterise_band(tri, np.array([[0, 1, 2]]), 0.5, 2.0, 0.0, 0.0, res, 100, 100)
    rng = np.random.Generator(np.random.PCG64(0))
    w = rng.dirichlet(np.ones(3), 20000)
    p = w @ tri
    p = p[(p[:, 2] >= 0.5) & (p[:, 2] <= 2.0)]
    cells = np.floor(p[:, :2] / res).astype(int)
    assert grid[cells[:, 1], cells[:, 0]].all()  # conservative: every point's cell is marked
    # and tight: marked cells lie within one cell of the sampled clipped triangle
    marked = np.argwhere(grid)
    near = np.zeros_like(grid)
    for dj in (-1, 0, 1):
        for di in (-1, 0, 1):
            near[np.clip(cells[:, 1] + dj, 0, 99), np.clip(cells[:, 0] + di, 0, 99)] = True
    assert near[marked[:, 0], marked[:, 1]].all()


def test_map_keeps_agent_radius_from_band_geometry_and_drops_enclosed_pockets():
    v, f = _room_with_obstacles()
    result = compute_map(v, f, MAP)
    tmap = result.tmap
    dist = clearance_by_rays(tmap, v, f, BAND_HEIGHTS, np.random.Generator(np.random.PCG64(1)))
    assert len(dist) > 100 and dist.min() >= MAP.agent_radius_m
    assert tmap.is_free(np.array([[0.5, 2.0], [3.0, 0.5]])).all()  # open floor
    assert not tmap.is_free(np.array([[0.7, 2.5]])).any()  # under the wall cabinet
    assert not tmap.is_free(np.array([[1.2, 1.2]])).any()  # under the table
    (row, col), = tmap.world_to_cell(np.array([[3.0, 1.7]]))
    assert result.clear[row, col]
    assert not tmap.is_free(np.array([[3.0, 1.7]])).any()  # inside the pen: clear but not reachable
    assert not tmap.is_free(np.array([[-0.5, 1.0], [4.5, 1.0]])).any()  # outside the room


def test_map_radius_and_body_height_are_respected():
    v, f = _room_with_obstacles()
    small = compute_map(v, f, replace(MAP, agent_radius_m=0.1)).tmap.free.sum()
    large = compute_map(v, f, replace(MAP, agent_radius_m=0.35)).tmap.free.sum()
    assert small > large
    # An agent lower than the wall cabinet (bottom at 1.0 m) may pass under it.
    low = compute_map(v, f, replace(MAP, body_height_m=0.9)).tmap
    assert low.free.sum() > compute_map(v, f, MAP).tmap.free.sum()
    assert low.is_free(np.array([[0.7, 2.5]])).all()


@pytest.fixture(scope="module")
def two_room_scene():
    """A generated two-room scene (plan, mesh, map) with every acceptance check passed."""
    scene = SceneParams(rooms_min=2, rooms_max=2, area_min_m2=24.0, area_max_m2=24.0, area_mean_train_m2=24.0,
                        area_mean_test_m2=24.0, texture_spacing_m=0.05, similar_rooms_probability=1.0)
    recipe = Recipe(name="two-rooms", seed=3, splits=Splits(1, 0), scene=scene, map=replace(MAP, min_traversable_m2=4.0))
    return recipe, generate(recipe, 4242, 24.0)


def test_generated_scene_every_room_and_doorway_reachable(two_room_scene):
    recipe, built = two_room_scene
    assert len(built.plan.floor.rooms) == 2 and len(built.plan.floor.doorways) >= 1
    assert map_problems(built.plan, built.map_result.tmap, recipe.map) == []
    # The same check fails when a doorway is walled off: put a box across it and remap.
    d = built.plan.floor.doorways[0]
    o = d.opening_box()
    wall = build_mesh({"plug": box_panels(Box(o.lo, (o.hi[0], o.hi[1], 2.5)), "paint")}, _paint(), 0.1, 0.1)
    v = np.concatenate([built.mesh.vertices, wall.vertices])
    f = np.concatenate([built.mesh.faces, wall.faces + len(built.mesh.vertices)])
    blocked = compute_map(v, f, recipe.map).tmap
    assert any("unreachable" in p or "doorway" in p for p in map_problems(built.plan, blocked, recipe.map))


def test_generated_scene_map_consistent_with_mesh(two_room_scene):
    recipe, built = two_room_scene
    dist = clearance_by_rays(built.map_result.tmap, built.mesh.vertices, built.mesh.faces, BAND_HEIGHTS,
                             np.random.Generator(np.random.PCG64(2)))
    assert len(dist) == 500 and dist.min() >= recipe.map.agent_radius_m


def test_rejected_attempts_move_to_derived_seeds():
    scene = SceneParams(rooms_min=4, rooms_max=4, area_min_m2=25.0, area_max_m2=25.0, area_mean_train_m2=25.0,
                        area_mean_test_m2=25.0, texture_spacing_m=0.1, max_attempts=3)
    recipe = Recipe(name="cramped", scene=scene, map=replace(MAP, min_traversable_m2=1e4))  # nothing is big enough
    with pytest.raises(RuntimeError, match="no acceptable scene in 3 attempts"):
        generate(recipe, 7, 25.0)
    ok = Recipe(name="ok", scene=replace(scene, rooms_min=1, rooms_max=1), map=replace(MAP, min_traversable_m2=1.0))
    built = generate(ok, 7, 25.0)
    assert built.seed_used == attempt_seed(7, len(built.attempts) - 1)
    assert [a["seed"] for a in built.attempts] == [attempt_seed(7, k) for k in range(len(built.attempts))]


def test_written_mesh_reads_back_in_open3d_and_mitsuba(two_room_scene, tmp_path):
    from aclkit.runtime import import_mitsuba  # configures LLVM before mitsuba loads

    _, built = two_room_scene
    m, plan = built.mesh, built.plan
    layout = SceneLayout(tmp_path)
    write_mesh_map_preview(layout, m.vertices, m.colors, m.faces, emitters_from_lights(plan.lights), built.map_result,
                           2.4, "t", "test")
    v, f, c = read_mesh_ply(layout.mesh)
    assert np.array_equal(v, m.vertices) and np.array_equal(c, m.colors) and np.array_equal(f, m.faces)
    o3 = o3d.io.read_triangle_mesh(str(layout.mesh))
    assert np.allclose(np.asarray(o3.vertices), m.vertices)
    assert np.array_equal(np.asarray(o3.triangles), m.faces)
    assert np.allclose(np.asarray(o3.vertex_colors), m.colors / 255.0, atol=1e-6)
    tmap = read_traversable_map(layout.traversable_map)
    assert np.array_equal(tmap.free, built.map_result.tmap.free)

    mi = import_mitsuba("llvm_ad_rgb")
    scene = mi.load_file(str(layout.mitsuba_scene))
    assert len([s for s in scene.shapes() if s.is_emitter()]) == len(plan.lights)
    # Albedo seen by Mitsuba equals the vertex colours Open3D interpolates along the same rays.
    r = plan.floor.rooms[0].cells[0]
    eye = np.array([r.x0 + 0.6, r.y0 + 0.6, 1.0])
    target = np.array([r.x1, r.y1, 0.8])
    w, h = 40, 30
    sensor = mi.load_dict({"type": "perspective", "fov": 60, "fov_axis": "x",
                           "to_world": mi.ScalarTransform4f().look_at(origin=eye.tolist(), target=target.tolist(), up=[0, 0, 1]),
                           "film": {"type": "hdrfilm", "width": w, "height": h, "rfilter": {"type": "box"}},
                           "sampler": {"type": "stratified", "sample_count": 16}})
    albedo = np.array(mi.render(scene, sensor=sensor, integrator=mi.load_dict({"type": "aov", "aovs": "a:albedo"}), spp=16))[..., :3]
    fwd = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(fwd, [0, 0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    tan = math.tan(math.radians(30))
    u = ((np.arange(w) + 0.5) / w * 2 - 1) * tan
    vv = (1 - (np.arange(h) + 0.5) / h * 2) * tan * h / w
    uu, vg = np.meshgrid(u, vv)
    dirs = fwd + uu[..., None] * right + vg[..., None] * up
    rays = np.concatenate([np.broadcast_to(eye, dirs.shape), dirs], -1).reshape(-1, 6).astype(np.float32)
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.core.Tensor(m.vertices), o3d.core.Tensor(m.faces.astype(np.uint32)))
    hit = rc.cast_rays(o3d.core.Tensor(rays))
    prim = hit["primitive_ids"].numpy().astype(np.int64)
    ok = prim != rc.INVALID_ID
    bary = hit["primitive_uvs"].numpy()
    tri = m.faces[prim[ok]]
    cols = m.colors.astype(np.float64) / 255.0
    ref = (cols[tri[:, 0]] * (1 - bary[ok, :1] - bary[ok, 1:]) + cols[tri[:, 1]] * bary[ok, :1] + cols[tri[:, 2]] * bary[ok, 1:])
    diff = np.abs(albedo.reshape(-1, 3)[ok] - ref)
    assert ok.mean() > 0.95
    assert np.median(diff) < 0.02 and np.mean(diff) < 0.06


@settings(max_examples=50, deadline=None)
@given(st.tuples(*[st.floats(-1, 1, allow_nan=False) for _ in range(3)]).filter(lambda t: np.linalg.norm(t) > 1e-3))
def test_rotation_to_z_takes_up_to_z(up):
    u = np.array(up) / np.linalg.norm(up)
    r = rotation_to_z(u)
    assert np.allclose(r @ u, [0, 0, 1], atol=1e-9)
    assert np.allclose(r.T @ r, np.eye(3), atol=1e-9) and np.linalg.det(r) == pytest.approx(1.0)


def test_parse_up_names_and_errors():
    assert np.array_equal(parse_up("-y"), [0, -1, 0]) and np.array_equal(parse_up("z"), [0, 0, 1])
    assert np.allclose(parse_up("0,2,0"), [0, 1, 0])
    for bad in ("up", "0,0", "0,0,0", "nan,1,0"):
        with pytest.raises(ValueError):
            parse_up(bad)


def test_import_undoes_up_axis_and_scale(two_room_scene, tmp_path):
    recipe, built = two_room_scene
    m = built.mesh
    # Store the scene y-up in millimetres, as many scanners do: (x, y, z) -> (x, z, -y) * 1000.
    v = np.stack([m.vertices[:, 0], m.vertices[:, 2], -m.vertices[:, 1]], 1) * 1000.0
    src = tmp_path / "scan.ply"
    write_mesh_ply(src, v.astype(np.float32), m.faces, m.colors)
    meta = import_mesh(src, tmp_path / "scene", "scan", up="+y", scale=0.001, map_params=recipe.map)
    layout = SceneLayout(tmp_path / "scene")
    assert verify_manifest(layout.root) == []
    assert read_metadata(layout).scene_id == "scan"
    assert abs(meta.statistics["floor_z_input_frame_m"]) < 0.01
    iv, _, ic = read_mesh_ply(layout.mesh)
    assert np.allclose(iv, m.vertices, atol=2e-4) and np.array_equal(ic, m.colors)
    free = read_traversable_map(layout.traversable_map).free.sum()
    assert free == pytest.approx(built.map_result.tmap.free.sum(), rel=0.02)


def test_import_command_line(two_room_scene, tmp_path):
    _, built = two_room_scene
    src = tmp_path / "scan.ply"
    write_mesh_ply(src, built.mesh.vertices, built.mesh.faces, built.mesh.colors)
    cmd = [sys.executable, "-m", "pipeline.import_mesh", "--mesh", str(src), "--out", str(tmp_path / "scene"),
           "--scene-id", "cli-scan", "--resolution", "0.05", "--floor-fill", "0"]
    ok = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0, ok.stderr[-2000:]
    assert verify_manifest(tmp_path / "scene") == []
    assert read_metadata(SceneLayout(tmp_path / "scene")).statistics["map_resolution_m"] == 0.05
    missing = subprocess.run(cmd[:4] + [str(tmp_path / "none.ply")] + cmd[5:], capture_output=True, text=True, timeout=120)
    assert missing.returncode == 2 and "mesh file not found" in missing.stderr


def test_textured_obj_import_samples_texture(tmp_path):
    # A quad textured with a 2x2 image: its four corners take the four texel colours.
    mesh = o3d.geometry.TriangleMesh()
    mesh.vertices = o3d.utility.Vector3dVector(np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float))
    mesh.triangles = o3d.utility.Vector3iVector(np.array([[0, 1, 2], [0, 2, 3]]))
    uv = np.array([[0.01, 0.01], [0.99, 0.01], [0.99, 0.99], [0.01, 0.01], [0.99, 0.99], [0.01, 0.99]])
    mesh.triangle_uvs = o3d.utility.Vector2dVector(uv)
    mesh.triangle_material_ids = o3d.utility.IntVector([0, 0])
    tex = np.array([[[255, 0, 0], [0, 255, 0]], [[0, 0, 255], [255, 255, 0]]], np.uint8)  # rows from the top
    mesh.textures = [o3d.geometry.Image(tex)]
    path = tmp_path / "quad.obj"
    assert o3d.io.write_triangle_mesh(str(path), mesh)
    v, c, f, source = read_mesh(path)
    assert source == "texture sampled at vertices"
    by_pos = {tuple(np.round(p).astype(int)): tuple(col) for p, col in zip(v, c)}
    # uv (0, 0) is the image's lower-left texel.
    assert by_pos[(0, 0, 0)] == (0, 0, 255) and by_pos[(1, 0, 0)] == (255, 255, 0)
    assert by_pos[(1, 1, 0)] == (0, 255, 0) and by_pos[(0, 1, 0)] == (255, 0, 0)


def test_import_fused_7scenes_kitchen(tmp_path, seven_scenes):
    from pipeline.scan_fusion import fuse_7scenes

    names = list_7scenes_frames(seven_scenes)[::12]
    v, c, f = fuse_7scenes(seven_scenes, names, voxel_m=0.03)
    src = tmp_path / "kitchen.ply"
    write_mesh_ply(src, v.astype(np.float32), f, c)
    gravity = np.loadtxt(seven_scenes / "gravity-direction.txt")
    params = MapParams(resolution_m=0.03, agent_radius_m=0.15, step_height_m=0.12, floor_tolerance_m=0.1,
                       floor_fill_radius_m=0.3)
    up = ",".join(repr(float(x)) for x in -gravity)
    meta = import_mesh(src, tmp_path / "scene", "redkitchen", up=up, map_params=params)
    layout = SceneLayout(tmp_path / "scene")
    assert verify_manifest(layout.root) == []
    assert o3d.io.read_triangle_mesh(str(layout.mesh)).has_vertex_colors()
    # The handheld camera was carried 0.5-2.2 m above the floor the importer found.
    rot = np.array(meta.statistics["rotation_to_z_up"])
    floor = meta.statistics["floor_z_input_frame_m"]
    heights = [float((rot @ read_7scenes_frame(seven_scenes, n)[0].world_from_cam[:3, 3])[2] - floor) for n in names]
    assert 0.5 < min(heights) and max(heights) < 2.2
    tmap = read_traversable_map(layout.traversable_map)
    assert tmap.free.sum() > 0
    iv, fi, _ = read_mesh_ply(layout.mesh)
    dist = clearance_by_rays(tmap, iv, fi, np.array([0.15, 0.6, 1.2, 1.9]), np.random.Generator(np.random.PCG64(3)))
    assert dist.min() >= params.agent_radius_m


def test_gltf_import_keeps_geometry_and_colours(two_room_scene, tmp_path):
    import open3d as o3d

    recipe, built = two_room_scene
    m = built.mesh
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(m.vertices.astype(np.float64)),
                                     o3d.utility.Vector3iVector(m.faces.astype(np.int32)))
    mesh.vertex_colors = o3d.utility.Vector3dVector(m.colors / 255.0)
    src = tmp_path / "scan.gltf"  # (Open3D 0.20 writes .glb files that it cannot read back itself)
    assert o3d.io.write_triangle_mesh(str(src), mesh)
    meta = import_mesh(src, tmp_path / "scene", "gltf-scan", map_params=recipe.map)
    layout = SceneLayout(tmp_path / "scene")
    assert verify_manifest(layout.root) == [] and meta.scene_id == "gltf-scan"
    iv, it, ic = read_mesh_ply(layout.mesh)
    assert len(it) == len(m.faces)
    # glTF may reorder vertices: compare the sets of (position, colour) rows.
    key = lambda v, c: {tuple(np.round(p, 3)) + tuple(int(x) for x in col) for p, col in zip(v, c)}  # noqa: E731
    assert key(iv, ic) == key(m.vertices, m.colors)
    free = read_traversable_map(layout.traversable_map).free.sum()
    assert free == pytest.approx(built.map_result.tmap.free.sum(), rel=0.02)
