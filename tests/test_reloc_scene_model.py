"""TSDF fusion of real frames into the scene model, and depth rendering from it."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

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
