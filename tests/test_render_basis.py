"""Cycles rendering of a planned basis scan: planar depth that matches the fast renderer, resume, sparse stream."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from aclkit import fileio
from aclkit.recipe import load_recipe
from aclkit.scene_format import SceneLayout, TraversableMap, frame_paths, list_frames, read_stream, write_traversable_map
from pipeline.basis_scan import plan_basis_scan
from policy.scene.renderer import MitsubaRenderer

pytestmark = pytest.mark.blender
HERE = Path(__file__).resolve().parent


def render(scene: Path, recipe: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pipeline.render_basis", "--scene", str(scene), "--recipe", str(recipe)],
                          capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    root = tmp_path_factory.mktemp("basis") / "scene"
    layout = SceneLayout(root)
    proc = subprocess.run([sys.executable, str(HERE / "blender_box_scene.py"), str(root)], capture_output=True,
                          text=True, timeout=300)
    assert layout.blend.is_file(), proc.stderr[-2000:]
    free = np.zeros((60, 80), bool)
    free[8:52, 8:72] = True
    write_traversable_map(layout.traversable_map, TraversableMap(free, 0.05, (0.0, 0.0)))
    recipe = root.parent / "recipe.yaml"
    recipe.write_text(yaml.safe_dump({
        "name": "render-test",
        "render": {"width": 160, "height": 120, "focal_px": 120.0, "samples": 4},
        "scan": {"coverage_target": 0.35, "coverage_samples": 2000, "look_around_deg": 0.0},
    }))
    plan = plan_basis_scan(root, load_recipe(recipe), seed=5)
    proc = render(root, recipe)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return layout, recipe, plan, proc


def test_every_keyframe_is_rendered_with_its_pose(rendered):
    layout, _, plan, proc = rendered
    intr, frames = read_stream(layout.stream(plan["stream"]))
    assert (intr.width, intr.height, intr.fx) == (160, 120, 120.0)
    assert [f.name for f in frames] == [k["name"] for k in plan["keyframes"]]
    for f, k in zip(frames, plan["keyframes"]):
        np.testing.assert_array_equal(f.world_from_cam, np.array(k["world_from_cam"]))
        assert f.color.std() > 5  # a lit, textured room, not a blank frame
    assert "s per frame" in proc.stdout


def test_cycles_depth_is_planar_and_matches_the_fast_renderer(rendered):
    layout, _, plan, _ = rendered
    intr, frames = read_stream(layout.stream(plan["stream"]))
    fast = MitsubaRenderer(layout.mesh, intr)
    for f in frames:
        ref = fast.render(f.world_from_cam).depth
        valid = (f.depth > 0) & (ref > 0)
        assert valid.mean() > 0.99  # a closed room: every pixel sees a wall
        assert np.mean(np.abs(f.depth[valid] - ref[valid]) < 0.01) >= 0.99


def test_rerun_resumes_and_sparse_stream_links_every_other_frame(rendered):
    layout, recipe, plan, _ = rendered
    dense = layout.stream(plan["stream"])
    last = plan["keyframes"][-1]["name"]
    frame_paths(dense, last)["pose"].unlink()
    proc = render(layout.root, recipe)
    assert proc.returncode == 0 and f"rendered 1 frames, skipped {len(plan['keyframes']) - 1}" in proc.stdout
    sparse = layout.stream(plan["sparse_stream"])
    assert list_frames(sparse) == plan["sparse_keyframes"] == list_frames(dense)[::2]
    a = frame_paths(dense, plan["sparse_keyframes"][0])["color"]
    b = frame_paths(sparse, plan["sparse_keyframes"][0])["color"]
    assert a.read_bytes() == b.read_bytes()
    assert not any(p.name.startswith(".render-") for p in dense.iterdir())  # scratch folder removed


def test_sensor_model_records_drifted_poses_and_keeps_the_truth(rendered, tmp_path):
    import shutil

    layout, recipe, plan, _ = rendered
    root = tmp_path / "noisy"
    shutil.copytree(layout.root, root, ignore=shutil.ignore_patterns("seq-*"))
    small = dict(plan, keyframes=plan["keyframes"][:3], sparse_keyframes=[plan["keyframes"][0]["name"]])
    fileio.write_json(SceneLayout(root).scan_plan, small)
    noisy_recipe = tmp_path / "noisy.yaml"
    data = yaml.safe_load(recipe.read_text())
    data["sensor"] = {"enabled": True, "drift_translation_per_m": 0.05}
    noisy_recipe.write_text(yaml.safe_dump(data))
    proc = render(root, noisy_recipe)
    assert proc.returncode == 0, proc.stderr[-3000:]
    stream = SceneLayout(root).stream(plan["stream"])
    truth = fileio.read_json(stream / "truth.json")["world_from_cam_true"]
    intr, frames = read_stream(stream)
    assert [f.name for f in frames] == list(truth)
    np.testing.assert_array_equal(frames[0].world_from_cam, np.array(truth[frames[0].name]))  # SLAM origin
    assert any(not np.allclose(f.world_from_cam, np.array(truth[f.name])) for f in frames[1:])
    clean = read_stream(layout.stream(plan["stream"]))[1]
    assert all(((f.depth == 0).mean() > (c.depth == 0).mean()) for f, c in zip(frames, clean))  # holes
    assert set(fileio.read_json(SceneLayout(root).stream(plan["sparse_stream"]) / "truth.json")
               ["world_from_cam_true"]) == {plan["keyframes"][0]["name"]}
