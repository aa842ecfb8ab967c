"""The fast renderer: exact depth on analytic geometry, Mitsuba and Open3D agree, one kernel for all poses."""

from __future__ import annotations

import math

import numpy as np
import pytest

from aclkit.conventions import Intrinsics, PlanarPose, world_from_cam_planar
from aclkit.fileio import FormatError, read_mesh_ply, write_mesh_ply
from aclkit.synthetic import box_room, checker_color
from policy.scene.renderer import MitsubaRenderer, Open3DRenderer

INTR = Intrinsics(160, 120, 120.0, 120.0, 80.0, 60.0)
ROOM = (4.0, 3.0, 2.5)
# A checker period that no wall position is a multiple of, so float noise on a
# wall cannot flip the checker parity between vertex and test point.
CHECKER = checker_color(0.35)


@pytest.fixture(scope="module")
def room_mesh(tmp_path_factory):
    path = tmp_path_factory.mktemp("mesh") / "room.ply"
    write_mesh_ply(path, *box_room(ROOM, spacing=0.05, color_fn=CHECKER))
    return path


@pytest.fixture(scope="module")
def renderers(room_mesh):
    return MitsubaRenderer(room_mesh, INTR), Open3DRenderer(room_mesh, INTR)


def analytic_depth(pose: np.ndarray) -> np.ndarray:
    """Planar depth of the inside of the box room, by intersecting each pixel ray with the six planes."""
    rays = INTR.pixel_rays().reshape(-1, 3) @ pose[:3, :3].T  # z=1 camera rays in the world: t is z-depth
    o = pose[:3, 3]
    best = np.full(len(rays), np.inf)
    for axis, size in enumerate(ROOM):
        for plane in (0.0, size):
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (plane - o[axis]) / rays[:, axis]
            best = np.where((t > 0) & (t < best), t, best)
    return best.reshape(INTR.height, INTR.width)


POSES = [PlanarPose(2.0, 1.5, 0.0), PlanarPose(0.7, 2.2, 2.0), PlanarPose(3.1, 0.6, 4.4)]


@pytest.mark.parametrize("pose", POSES)
def test_depth_is_planar_z_and_exact(renderers, pose):
    world_from_cam = world_from_cam_planar(pose)
    expected = analytic_depth(world_from_cam)
    for r in renderers:
        frame = r.render(world_from_cam)
        assert frame.depth.dtype == np.float32 and frame.depth.shape == (INTR.height, INTR.width)
        assert frame.color.dtype == np.uint8 and frame.color.shape == (INTR.height, INTR.width, 3)
        err = np.abs(frame.depth - expected)
        assert np.mean(err < 1e-3) > 0.999, type(r).__name__


def test_colour_is_the_interpolated_vertex_colour(renderers):
    pose = world_from_cam_planar(POSES[0])
    frame = renderers[0].render(pose)
    points = (INTR.backproject(frame.depth).reshape(-1, 3) @ pose[:3, :3].T) + pose[:3, 3]
    truth = CHECKER(points).reshape(frame.color.shape).astype(int)
    err = np.abs(frame.color.astype(int) - truth).max(axis=2)
    # Away from checker edges (more than one 5 cm mesh cell) the linear
    # interpolation of vertex colours reproduces the smooth colour function.
    frac = (points / 0.35) % 1.0
    margin = 0.05 / 0.35 + 0.01
    far_from_edges = ((frac > margin) & (frac < 1 - margin)).all(axis=1).reshape(err.shape)
    assert far_from_edges.mean() > 0.3
    assert np.mean(err[far_from_edges] <= 2) > 0.99


@pytest.mark.parametrize("pose", POSES)
def test_mitsuba_and_open3d_agree(renderers, pose):
    a, b = (r.render(world_from_cam_planar(pose)) for r in renderers)
    assert np.mean(np.abs(a.depth - b.depth) < 0.01) > 0.999
    assert np.mean(np.abs(a.color.astype(int) - b.color).max(axis=2) <= 2) > 0.99


def test_one_compiled_kernel_serves_every_pose(renderers):
    import drjit as dr

    mitsuba = renderers[0]
    mitsuba.render(world_from_cam_planar(POSES[0]))  # warm-up compiles the kernel
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        dr.kernel_history()  # clear
        for pose in POSES:
            mitsuba.render(world_from_cam_planar(pose))
        jit = [k for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT]
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    assert jit and all(k["cache_hit"] for k in jit)


def test_looking_out_of_an_open_mesh_gives_invalid_depth(tmp_path):
    verts, tris, cols = box_room(ROOM, spacing=0.5)
    floor_only = tris[(verts[tris][:, :, 2] == 0).all(axis=1)]
    write_mesh_ply(tmp_path / "floor.ply", verts, floor_only, cols)
    pose = world_from_cam_planar(PlanarPose(2.0, 0.5, 0.0))  # the lowest rays meet the floor 2 m ahead
    for r in (MitsubaRenderer(tmp_path / "floor.ply", INTR), Open3DRenderer(tmp_path / "floor.ply", INTR)):
        frame = r.render(pose)
        assert (frame.depth[: INTR.height // 2] == 0).all()  # above the horizon: nothing
        assert (frame.depth[-5:] > 0).all()  # the floor below the camera
        assert (frame.color[: INTR.height // 2] == 0).all()


def test_max_depth_and_supersampling(room_mesh):
    pose = world_from_cam_planar(POSES[1])
    full = MitsubaRenderer(room_mesh, INTR).render(pose)
    limit = float(np.median(full.depth))
    near = MitsubaRenderer(room_mesh, INTR, max_depth=limit).render(pose)
    assert full.depth.max() > limit >= near.depth.max()
    np.testing.assert_array_equal(near.depth == 0, full.depth > limit)
    smooth = MitsubaRenderer(room_mesh, INTR, supersample=3).render(pose)
    plain = MitsubaRenderer(room_mesh, INTR).render(pose)
    np.testing.assert_array_equal(smooth.depth, plain.depth)  # depth from the centre ray either way
    assert (smooth.color != plain.color).any()  # colour averaged over the pixel footprint


def test_bad_inputs(room_mesh, tmp_path):
    r = MitsubaRenderer(room_mesh, INTR)
    with pytest.raises(ValueError, match="NaN"):
        r.render(np.full((4, 4), np.nan))
    (tmp_path / "bad.ply").write_bytes(b"ply\nformat ascii 1.0\nend_header\n")
    with pytest.raises(FormatError, match="bad.ply"):
        MitsubaRenderer(tmp_path / "bad.ply", INTR)
    with pytest.raises(ValueError, match="supersample"):
        Open3DRenderer(room_mesh, INTR, supersample=0)


def test_mesh_ply_round_trip_is_deterministic(tmp_path):
    mesh = box_room(ROOM, spacing=0.5)
    write_mesh_ply(tmp_path / "a.ply", *mesh)
    write_mesh_ply(tmp_path / "b.ply", *mesh)
    assert (tmp_path / "a.ply").read_bytes() == (tmp_path / "b.ply").read_bytes()
    v, t, c = read_mesh_ply(tmp_path / "a.ply")
    np.testing.assert_array_equal(v, mesh[0].astype(np.float32))
    np.testing.assert_array_equal(t, mesh[1])
    np.testing.assert_array_equal(c, mesh[2])
    import open3d as o3d

    o3d_mesh = o3d.io.read_triangle_mesh(str(tmp_path / "a.ply"))
    assert len(o3d_mesh.triangles) == len(t) and o3d_mesh.has_vertex_colors()
    np.testing.assert_allclose(np.asarray(o3d_mesh.vertex_colors), c / 255.0, atol=1e-6)
    with pytest.raises(FormatError, match="uint8"):
        write_mesh_ply(tmp_path / "c.ply", v, t, c.astype(float))
    with pytest.raises(FormatError, match="indices"):
        write_mesh_ply(tmp_path / "c.ply", v, t + len(v), c)


def test_scene_renderer_prefers_the_lit_mesh_and_falls_back_to_the_albedo_mesh(tmp_path):
    from aclkit.scene_format import SceneLayout
    from pipeline.shading_mesh import subdivide_long_edges
    from policy.scene.renderer import scene_mesh_for_rendering, scene_renderer

    layout = SceneLayout(tmp_path / "scene")
    verts, tris, cols = box_room(ROOM, spacing=0.5, color_fn=CHECKER)
    write_mesh_ply(layout.mesh, verts, tris, cols)
    pose = world_from_cam_planar(POSES[0])
    albedo = scene_renderer(layout.root, INTR).render(pose)
    assert scene_mesh_for_rendering(layout.root) == layout.mesh
    # A lit mesh is the same surface, finer: a uniform colour tells which mesh was rendered.
    v2, t2, _ = subdivide_long_edges(verts, tris, np.zeros((len(verts), 1)), 0.2)
    write_mesh_ply(layout.lit_mesh, v2, t2, np.full((len(v2), 3), 77, np.uint8))
    lit = scene_renderer(layout.root, INTR).render(pose)
    assert scene_mesh_for_rendering(layout.root) == layout.lit_mesh
    assert (lit.color[lit.depth > 0] == 77).all() and not (albedo.color == 77).all()
    # Subdividing moved no surface. Mitsuba's ray-triangle test is not watertight, though: in this
    # axis-aligned room seen from an axis-aligned pose a few rays meet an edge exactly and slip through.
    both = (lit.depth > 0) & (albedo.depth > 0)
    np.testing.assert_allclose(lit.depth[both], albedo.depth[both], atol=1e-4)
    assert both.mean() > 0.998


def test_a_colour_that_cannot_be_interpolated_is_black_without_a_warning():
    import warnings

    from policy.scene.renderer import _assemble

    intr = Intrinsics(width=2, height=1, fx=1.0, fy=1.0, cx=1.0, cy=0.5)
    color = np.array([[np.nan, np.nan, np.nan], [10.4, 200.0, 300.0]])  # a hit whose colour came back NaN, a normal one
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        frame = _assemble(color, np.array([2.0, 3.0]), np.array([1.0, 0.5]), intr, 1, 10.0)
    np.testing.assert_array_equal(frame.color, [[[0, 0, 0], [10, 200, 255]]])
    np.testing.assert_allclose(frame.depth, [[2.0, 1.5]])  # the depth of the hit stays
