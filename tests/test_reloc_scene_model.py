"""TSDF fusion of real frames into the scene model, and depth rendering from it."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from aclkit import fileio
from aclkit.exchange import read_7scenes_frame, read_7scenes_intrinsics
from policy.scene.renderer import Open3DRenderer
from policy.scene.model import FusionConfig, build_scene_model, compare_depth, read_mesh


@pytest.fixture(scope="module")
def frames(seven_scenes):
    intr = read_7scenes_intrinsics(seven_scenes, 640, 480)
    return intr, [read_7scenes_frame(seven_scenes, f"frame-{i:06d}")[0] for i in (0, 10, 20, 30)]


def test_fused_model_is_written_and_reproduces_depth(frames, tmp_path):
    intr, fs = frames
    skipped = dataclasses.replace(fs[3], world_from_cam=np.full((4, 4), np.nan))
    info = build_scene_model([fs[0], fs[2], skipped], intr, tmp_path / "model", FusionConfig(voxel_size=0.02))
    assert info["frames"] == [fs[0].name, fs[2].name]  # the NaN-pose frame is not fused
    for name in ("mesh.ply", "points.ply", "model.json"):
        assert (tmp_path / "model" / name).is_file()
    assert json.loads((tmp_path / "model" / "model.json").read_text())["fusion"]["voxel_size"] == 0.02
    mesh = read_mesh(tmp_path / "model" / "mesh.ply")
    assert len(mesh.triangles) > 10_000 and mesh.has_vertex_colors()
    # A pose between the fused ones: the partial model should explain most of its depth.
    rendered = Open3DRenderer.from_mesh(mesh, intr).render(fs[1].world_from_cam).depth
    stats = compare_depth(rendered, fs[1].depth)
    assert stats["coverage"] > 0.7 and stats["median_abs_cm"] < 3.0


def test_renderer_gives_planar_depth_of_a_plane():
    import open3d as o3d

    from aclkit.conventions import Intrinsics

    plane = o3d.geometry.TriangleMesh.create_box(4.0, 4.0, 0.01)
    plane.translate([-2.0, -2.0, 2.0])  # a slab whose near face is z = 2 in the camera frame
    intr = Intrinsics(64, 48, 40.0, 40.0, 32.0, 24.0)
    depth = Open3DRenderer.from_mesh(plane, intr).render(np.eye(4)).depth
    np.testing.assert_allclose(depth, 2.0, atol=1e-5)  # z-depth, not distance along the ray


def test_nothing_to_fuse_raises(frames, tmp_path):
    intr, fs = frames
    empty = dataclasses.replace(fs[0], depth=np.zeros_like(fs[0].depth))
    with pytest.raises(ValueError):
        build_scene_model([empty], intr, tmp_path / "model")
    with pytest.raises(ValueError):
        FusionConfig(voxel_size=0.0)


def test_model_from_a_7scenes_folder(seven_scenes, tmp_path):
    import shutil

    from policy.scene.model import build_scene_model_from_folder

    src = tmp_path / "stream"
    src.mkdir()
    shutil.copy(seven_scenes / "camera-intrinsics.txt", src)
    for n in ("frame-000000", "frame-000010"):
        for part in ("color.jpg", "depth.png", "pose.txt"):
            (src / f"{n}.{part}").symlink_to(seven_scenes / f"{n}.{part}")
    info = build_scene_model_from_folder(src, tmp_path / "model", FusionConfig(voxel_size=0.03))
    assert info["frames"] == ["frame-000000", "frame-000010"] and info["triangles"] > 1000


def test_the_same_frames_give_the_same_model_bytes_whatever_the_threads(frames, tmp_path):
    """Open3D's TSDF extraction orders vertices by thread scheduling; the files are written in a canonical order."""
    import open3d as o3d

    intr, fs = frames
    threads = o3d.utility.get_max_threads()
    digests = []
    try:
        for i, n in enumerate((1, threads, threads)):  # one thread, then all of them twice (their order varies)
            o3d.utility.set_max_threads(n)
            build_scene_model(fs, intr, tmp_path / f"model-{i}", FusionConfig(voxel_size=0.02))
            digests.append({f: fileio.sha256_file(tmp_path / f"model-{i}" / f) for f in ("mesh.ply", "points.ply",
                                                                                       "model.json")})
    finally:
        o3d.utility.set_max_threads(threads)
    assert digests[0] == digests[1] == digests[2]
    # Canonical order: vertices and points by position, x first.
    mesh = read_mesh(tmp_path / "model-0" / "mesh.ply")
    xs = np.asarray(mesh.vertices)[:, 0]
    assert len(xs) > 10_000 and np.all(np.diff(xs) >= -1e-5 * np.ptp(xs))
    pts = np.asarray(o3d.io.read_point_cloud(str(tmp_path / "model-0" / "points.ply")).points)[:, 0]
    assert np.all(np.diff(pts) >= -1e-5 * np.ptp(pts))


def test_canonical_mesh_and_points_do_not_depend_on_the_input_order():
    import open3d as o3d

    from policy.scene.model import canonical_mesh, canonical_points

    rng = np.random.default_rng(3)
    v = rng.integers(0, 4, (60, 3)).astype(np.float64) * 0.5  # many equal positions: ties broken by colour
    c = rng.integers(0, 2, (60, 3)).astype(np.float64)
    v[7], c[7] = v[3], c[3]  # an exact duplicate vertex: merged
    n = rng.normal(size=(60, 3))
    n[7] = n[3]
    t = np.array([[a, b, d] for a, b, d in rng.integers(0, 60, (200, 3)) if len({a, b, d}) == 3])
    t = np.vstack([t, [[3, 7, 10], [10, 3, 7], [7, 5, 3]]])  # degenerate once 3 and 7 are merged: kept

    def mesh(perm, rot, tri_perm):
        inv = np.argsort(perm)
        m = o3d.geometry.TriangleMesh()
        m.vertices, m.vertex_normals = o3d.utility.Vector3dVector(v[perm]), o3d.utility.Vector3dVector(n[perm])
        m.vertex_colors = o3d.utility.Vector3dVector(c[perm])
        tris = np.roll(inv[t], rot, axis=1)[tri_perm]  # rotating a triangle keeps its winding
        m.triangles = o3d.utility.Vector3iVector(tris.astype(np.int32))
        return m

    def arrays(m):
        return [np.asarray(a).copy() for a in (m.vertices, m.vertex_normals, m.vertex_colors, m.triangles)]

    ident = np.arange(60)
    want = arrays(canonical_mesh(mesh(ident, 0, np.arange(len(t)))))
    assert len(want[0]) == 59 and len(want[3]) == len(t)  # the duplicate merged, no triangle dropped
    for k in range(3):
        got = arrays(canonical_mesh(mesh(rng.permutation(60), k, rng.permutation(len(t)))))
        for a, b in zip(want, got):
            np.testing.assert_array_equal(a, b)
    # The same surface: every triangle's corners (position, colour) in the same cyclic order.
    out = canonical_mesh(mesh(ident, 0, np.arange(len(t))))
    ov, oc, ot = np.asarray(out.vertices), np.asarray(out.vertex_colors), np.asarray(out.triangles)

    def corners(verts, cols, tris):
        keys = [tuple(np.column_stack([verts[tri], cols[tri]]).ravel()) for tri in tris]
        return sorted(min(k[i * 6:] + k[:i * 6] for i in range(3)) for k in keys)

    assert corners(ov, oc, ot) == corners(v, c, t)

    pc = o3d.geometry.PointCloud()
    pc.points, pc.colors = o3d.utility.Vector3dVector(v), o3d.utility.Vector3dVector(c)
    perm = rng.permutation(60)
    pp = o3d.geometry.PointCloud()
    pp.points, pp.colors = o3d.utility.Vector3dVector(v[perm]), o3d.utility.Vector3dVector(c[perm])
    a, b = canonical_points(pc), canonical_points(pp)
    np.testing.assert_array_equal(np.asarray(a.points), np.asarray(b.points))
    np.testing.assert_array_equal(np.asarray(a.colors), np.asarray(b.colors))
    assert len(a.points) == 60  # points are only sorted, never merged
