"""A real scanned scene (``aclkit real-scene``): a handful of the shared 7-Scenes frames, halved to 320 x 240,
become a complete one-scene dataset that the evaluation runs on unchanged."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from aclkit import fileio
from aclkit.fileio import FormatError
from aclkit.recipe import UncertaintyParams
from aclkit.scene_format import SceneLayout, frame_paths, list_frames, read_metadata
from aclkit.stages import SCENE_STAGES
from orchestrate.build import verify_dataset
from orchestrate import cli
from orchestrate.real_scene import build_real_dataset, scene_record
from pipeline.real_scene import RealSource, estimate_up, read_sequence, read_source, real_recipe

# Frames copied: blocks 0, 2, 4 and 6 map (even), 1 and 7 query; 150-199 left out here, 250-299 withheld upstream.
PICKED = [*range(0, 50, 10), 60, 90, *range(100, 150, 10), *range(200, 250, 10), *range(300, 350, 10), 360, 390]
ABSENT = [[1, 9], [11, 19], [21, 29], [31, 39], [41, 59], [61, 89], [91, 99], [101, 109], [111, 119], [121, 129],
          [131, 139], [141, 199], [201, 209], [211, 219], [221, 229], [231, 239], [241, 299], [301, 309],
          [311, 319], [321, 329], [331, 339], [341, 359], [361, 389]]
PATCH = (slice(40, 80), slice(60, 120))  # rows, columns of frame-000000 (320 x 240) set to 65535: invalid


def _halved_copy(src: Path, dst: Path, indices) -> Path:
    """``indices`` of the 7-Scenes folder ``src`` at half resolution (colour PNG, nearest-pixel depth)."""
    dst.mkdir(parents=True)
    for i in indices:
        name = f"frame-{i:06d}"
        with Image.open(src / f"{name}.color.jpg") as im:
            im.resize((320, 240), Image.BILINEAR).save(dst / f"{name}.color.png")
        depth = fileio.read_depth_png(src / f"{name}.depth.png")[::2, ::2].copy()
        if i == 0:
            depth[PATCH] = 65535  # the original release's invalid code
        fileio.write_depth_png(dst / f"{name}.depth.png", depth)
        shutil.copyfile(src / f"{name}.pose.txt", dst / f"{name}.pose.txt")
    K = fileio.read_matrix(src / "camera-intrinsics.txt", (3, 3))
    K[:2] *= 0.5
    fileio.write_text(dst / "camera-intrinsics.txt", fileio.format_matrix(K))
    shutil.copyfile(src / "gravity-direction.txt", dst / "gravity-direction.txt")
    return dst


def _tiny_recipe(frames: Path):
    r = real_recipe("real-tiny", read_sequence(frames))
    return dataclasses.replace(
        r, map=dataclasses.replace(r.map, resolution_m=0.04, min_traversable_m2=0.2),
        uncertainty=UncertaintyParams(lattice_spacing_m=0.5, n_cd=4, n_wd_r=8, n_wd_p=256, wd_chunk_frames=8,
                                      test_starts=3, workers=1))


@pytest.fixture(scope="module")
def real_dataset(tmp_path_factory, seven_scenes):
    root = tmp_path_factory.mktemp("real")
    frames = _halved_copy(seven_scenes, root / "frames", PICKED)
    source = RealSource(frames=str(frames), world_voxel_m=0.03)
    first = ("scene", "scan", "render", "shade", "model", "relocaliser")  # then the rest, as a resumed build
    assert build_real_dataset(source, root / "data", recipe=_tiny_recipe(frames), stages=first).status == "complete"
    layout = SceneLayout(root / "data" / "scenes" / "real-tiny-test-00")
    world = layout.mesh.stat().st_mtime_ns
    result = build_real_dataset(source, root / "data", recipe=_tiny_recipe(frames))
    assert result.status == "upgraded", result.detail
    assert layout.mesh.stat().st_mtime_ns == world  # the finished stages were kept, not rerun
    return root, source, layout


def test_a_real_sequence_becomes_a_complete_evaluable_dataset(real_dataset, tmp_path):
    from eval.cli import evaluate
    from eval.protocol import EvalConfig

    root, source, layout = real_dataset
    data = root / "data"
    assert verify_dataset(data) == []
    assert fileio.read_yaml(data / "splits.yaml") == {"train": [], "val": [], "test": [layout.name]}
    manifest = fileio.read_json(layout.manifest)
    assert manifest["stages"] == list(SCENE_STAGES) and manifest["real_scene"]["version"] == 1
    # The basis stream is the mapping blocks' keyframes, the sparse one every other keyframe, posed in the world.
    plan = fileio.read_json(layout.scan_plan)
    keys = [k["name"] for k in plan["keyframes"]]
    assert list_frames(layout.stream(plan["stream"])) == keys and len(keys) >= 2
    assert list_frames(layout.stream(plan["sparse_stream"])) == keys[::2] == plan["sparse_keyframes"]
    assert all((int(n[-6:]) // 50) % 2 == 0 for n in keys)
    world = np.asarray(read_metadata(layout).statistics["world_from_input"])
    gravity = np.loadtxt(Path(source.frames) / "gravity-direction.txt")
    assert np.allclose(world[:3, :3] @ (gravity / np.linalg.norm(gravity)), [0, 0, -1], atol=1e-9)
    for k in plan["keyframes"]:
        given = fileio.read_pose(frame_paths(layout.stream(plan["stream"]), k["name"])["pose"])
        assert np.allclose(given, world @ fileio.read_pose(Path(source.frames) / f"{k['name']}.pose.txt"))
        assert np.allclose(given, k["world_from_cam"])
    assert fileio.read_json(layout.lit_mesh.with_suffix(".json"))["source"] == "captured"
    assert fileio.sha256_file(layout.lit_mesh) == fileio.sha256_file(layout.mesh)
    assert fileio.read_json(layout.qa / "report.json")["passed"]
    # The evaluation runs on it unchanged.
    facts = evaluate(data, "no-movement,turn-around", tmp_path / "eval",
                     EvalConfig(workers=1, max_steps=5, max_starts=2), frames=False, progress=False)
    assert facts["scenes"] == [layout.name] and facts["episodes_run"] == 4 and facts["notes"] == []
    record = scene_record(layout.root)  # what --summary-out commits: numbers and names only
    assert record["basis"]["keyframes"] == keys and record["qa"]["passed"]
    assert set(record["stages_s"]) == set(SCENE_STAGES)
    assert record["lattice"]["nodes"] >= 1 and record["floor"]["traversable_m2"] >= 0.2
    # A rerun finds it complete; another split of the frames into the same folder is refused.
    assert build_real_dataset(source, data, recipe=_tiny_recipe(Path(source.frames))).status == "skipped"
    with pytest.raises(FormatError, match="real_source.yaml.*mapping_blocks"):
        build_real_dataset(dataclasses.replace(source, mapping_blocks="odd"), data,
                           recipe=_tiny_recipe(Path(source.frames)))


def test_withheld_frame_indices_are_not_required(real_dataset):
    root, source, layout = real_dataset
    stats = read_metadata(layout).statistics
    assert stats["absent_frame_ranges"] == ABSENT  # gaps, 250-299 among them, are recorded, never filled in
    assert stats["frames_available"] == stats["frames_fused"] == len(PICKED)
    assert stats["mapping_frames"] + stats["query_frames"] == len(PICKED)
    present = {f"frame-{i:06d}" for i in PICKED}
    for stream in (layout.root / "basis").iterdir():
        if stream.is_dir():
            assert set(list_frames(stream)) <= present


def test_invalid_depth_is_excluded(real_dataset):
    root, source, layout = real_dataset
    plan = fileio.read_json(layout.scan_plan)
    assert plan["keyframes"][0]["name"] == "frame-000000"
    paths = frame_paths(layout.stream(plan["stream"]), "frame-000000")
    exr, png = fileio.read_depth_exr(paths["depth_exr"]), fileio.read_depth_png(paths["depth_png"])
    captured = fileio.read_depth_png(Path(source.frames) / "frame-000000.depth.png")
    invalid = (captured == 0) | (captured == 65535)
    assert invalid[PATCH].all() and (captured == 0).any()
    assert (exr[invalid] == 0).all() and (png[invalid] == 0).all()  # not 65.535 m, not 0 m
    assert np.array_equal(png[~invalid], captured[~invalid])  # valid millimetres pass through
    # Nothing of the world mesh was fused from an invalid pixel: no surface at a camera, none past the range.
    v, _, _ = fileio.read_mesh_ply(layout.mesh)
    world = np.asarray(read_metadata(layout).statistics["world_from_input"])
    seq = read_sequence(source.frames)
    centres = np.stack([(world @ p)[:3, 3] for p in seq.poses.values()])
    dist = np.linalg.norm(v[:, None, :] - centres[None], axis=2)
    assert dist.min() > 0.3 and dist.min(axis=1).max() < source.world_depth_max_m * 1.3


def test_without_a_gravity_file_up_comes_from_the_floor(real_dataset):
    root, source, layout = real_dataset
    seq = read_sequence(source.frames)
    world = np.asarray(read_metadata(layout).statistics["world_from_input"])
    v, f, _ = fileio.read_mesh_ply(layout.mesh)
    v_input = (np.c_[v, np.ones(len(v))] @ np.linalg.inv(world).T)[:, :3]  # the mesh back in the frames' frame
    up = estimate_up(v_input, f, list(seq.poses.values()))
    assert np.degrees(np.arccos(np.clip(up @ -seq.gravity, -1, 1))) < 3.0


def test_the_map_counts_the_floor_under_the_camera_path_but_keeps_the_obstacles():
    from aclkit.recipe import MapParams
    from pipeline.traversable import compute_map

    # A 0.5 m box standing on the floor (sides and top) and no floor surface at all: nothing was seen below
    # the cameras.
    c = np.array([[x, y, z] for z in (0, 0.5) for y in (1, 1.5) for x in (1, 1.5)], float)
    faces = np.array([[4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4],
                      [1, 5, 7], [1, 7, 3]])
    params = MapParams(resolution_m=0.02, agent_radius_m=0.2)
    assert compute_map(c, faces, params).tmap.free.sum() == 0
    path = np.array([[x, 0.4] for x in np.linspace(0.2, 2.3, 30)])
    result = compute_map(c, faces, params, known_floor_xy=path, known_floor_radius_m=0.4)
    free = result.tmap.cell_to_world(np.argwhere(result.tmap.free))
    assert len(free) and result.known_floor.any() and not result.observed_floor.any()
    gap = np.maximum(np.maximum(1.0 - free, free - 1.5), 0)  # per-axis distance of free cell centres to the cube
    assert np.hypot(gap[:, 0], gap[:, 1]).min() >= 0.2
    assert np.abs(free[:, 1] - 0.4).max() <= 0.4 + 0.02


def test_bad_input_names_the_file_and_the_field(seven_scenes, tmp_path):
    frames = _halved_copy(seven_scenes, tmp_path / "frames", [0, 1, 2])
    out = tmp_path / "data"

    def refused(match: str) -> None:
        with pytest.raises(FormatError, match=match):
            build_real_dataset(RealSource(frames=str(frames)), out)
        assert not out.exists()  # nothing written before the input is checked

    pose = frames / "frame-000001.pose.txt"
    good = pose.read_text()
    m = fileio.read_matrix(pose, (4, 4))
    m[0, 0] *= 1.5
    fileio.write_text(pose, fileio.format_matrix(m))
    refused(r"frame-000001\.pose\.txt: field 'world_from_cam'.*not rigid")
    assert cli.main(["real-scene", "--frames", str(frames), "--out", str(out)]) == 2 and not out.exists()
    pose.write_text(good)
    K = fileio.read_matrix(frames / "camera-intrinsics.txt", (3, 3))
    fileio.write_text(frames / "camera-intrinsics.txt", fileio.format_matrix(np.diag([0.0, 292.5, 1.0])))
    refused(r"camera-intrinsics\.txt: field 'fx'")
    fileio.write_text(frames / "camera-intrinsics.txt", fileio.format_matrix(K))
    (frames / "gravity-direction.txt").write_text("0.0 0.9\n")
    refused(r"gravity-direction\.txt: field 'gravity'")
    (frames / "gravity-direction.txt").unlink()
    (frames / "frame-000002.depth.png").unlink()
    refused(r"frame-000002\.depth\.png: depth image not found")
    with pytest.raises(FormatError, match=r"real_source\.yaml: key 'block_frames'"):
        build_real_dataset(RealSource(frames=str(frames), block_frames=0), out)
    (out / "real_source.yaml").parent.mkdir(parents=True)
    fileio.write_yaml(out / "real_source.yaml", {"frames": str(frames), "blocks": 50})
    with pytest.raises(FormatError, match=r"real_source\.yaml: unknown key 'blocks'"):
        read_source(out / "real_source.yaml")
    assert not (out / "recipe.yaml").exists()
