"""Dataset format v1: round trips, atomic writes, manifests and bad input."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from aclkit import fileio
from aclkit.conventions import Intrinsics, PlanarPose, world_from_cam_planar
from aclkit.fileio import FormatError
from aclkit.scene_format import (Frame, SceneLayout, SceneMetadata, TraversableMap, frame_paths, is_complete,
                                 list_frames, read_frame, read_intrinsics, read_metadata, read_stream,
                                 read_traversable_map, verify_manifest, write_frame, write_intrinsics,
                                 write_manifest, write_metadata, write_traversable_map)

INTR = Intrinsics(64, 48, 48.0, 48.0, 32.0, 24.0)


def make_frame(i: int, rng: np.random.Generator) -> Frame:
    depth = rng.uniform(0.3, 6.0, (INTR.height, INTR.width)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.1] = 0.0
    color = rng.integers(0, 256, (INTR.height, INTR.width, 3), dtype=np.uint8)
    return Frame(f"frame-{i:06d}", color, depth, world_from_cam_planar(PlanarPose(0.3 * i, -0.2 * i, 0.7 * i)))


def test_frame_round_trip_is_exact(tmp_path):
    rng = np.random.default_rng(0)
    write_intrinsics(tmp_path / "intrinsics.yaml", INTR)
    frames = [make_frame(i, rng) for i in range(3)]
    for f in frames:
        write_frame(tmp_path, f)
    intr, back = read_stream(tmp_path)
    assert intr == INTR
    assert [f.name for f in back] == [f.name for f in frames]
    for a, b in zip(frames, back):
        np.testing.assert_array_equal(a.color, b.color)
        np.testing.assert_array_equal(a.depth, b.depth)  # float32 EXR is lossless
        np.testing.assert_array_equal(a.world_from_cam, b.world_from_cam)  # repr floats are exact
        mm = fileio.read_depth_png(frame_paths(tmp_path, a.name)["depth_png"])
        np.testing.assert_array_equal(mm, np.rint(a.depth.astype(np.float64) * 1000).astype(np.uint16))
        assert ((mm == 0) == (a.depth == 0)).all()


def test_depth_png_clips_too_deep_to_invalid():
    # float32(1.2345) is 1.23450005..., so it rounds to 1235 mm.
    depth = np.array([[0.0, 1.2345, 65.534, 70.0]], dtype=np.float32)
    np.testing.assert_array_equal(fileio.depth_to_mm(depth), [[0, 1235, 65534, 0]])


def test_mm_to_depth_treats_both_invalid_codes():
    np.testing.assert_array_equal(fileio.mm_to_depth(np.array([[0, 1500, 65535]], np.uint16)), [[0.0, 1.5, 0.0]])


def test_no_temporary_files_are_left_and_failed_writes_keep_the_old_file(tmp_path):
    target = tmp_path / "x.yaml"
    fileio.write_yaml(target, {"a": 1})
    with pytest.raises(RuntimeError):
        with fileio.atomic_open(target) as f:
            f.write("half")
            raise RuntimeError("disk went away")
    assert fileio.read_yaml(target) == {"a": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.yaml"]


def test_failed_frame_write_leaves_no_pose(tmp_path):
    rng = np.random.default_rng(0)
    f = make_frame(0, rng)
    f.depth[0, 0] = np.nan
    with pytest.raises(FormatError, match="NaN"):
        write_frame(tmp_path, f)
    assert list_frames(tmp_path) == []  # no pose file: the frame does not exist


@pytest.mark.parametrize("mutate, message", [
    (lambda p: p["pose"].write_text("1 0 0\n0 1 0\n0 0 1\n"), "4x4"),
    (lambda p: p["pose"].write_text("nan nan nan nan\n" * 4), "NaN"),
    (lambda p: p["pose"].write_text("2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n"), "not rigid"),
    (lambda p: p["pose"].write_text("a b c d\n"), "numeric"),
    (lambda p: p["color"].unlink(), "not found"),
    (lambda p: p["color"].write_bytes(b"not a png"), "unreadable"),
    (lambda p: fileio.write_depth_exr(p["depth_exr"], np.zeros((5, 5), np.float32)), "expected 64x48"),
])
def test_bad_frames_raise_one_clear_error_naming_the_file(tmp_path, mutate, message):
    write_intrinsics(tmp_path / "intrinsics.yaml", INTR)
    f = make_frame(0, np.random.default_rng(0))
    write_frame(tmp_path, f)
    paths = frame_paths(tmp_path, f.name)
    mutate(paths)
    with pytest.raises(FormatError, match=message) as err:
        read_frame(tmp_path, f.name, INTR)
    assert str(err.value.path).startswith(str(tmp_path))


def test_writers_reject_wrong_dtypes(tmp_path):
    with pytest.raises(FormatError, match="uint8"):
        fileio.write_color_png(tmp_path / "c.png", np.zeros((4, 4, 3), np.float32))
    with pytest.raises(FormatError, match="float32"):
        fileio.write_depth_exr(tmp_path / "d.exr", np.zeros((4, 4), np.float64))
    with pytest.raises(FormatError, match="uint16"):
        fileio.write_depth_png(tmp_path / "d.png", np.zeros((4, 4), np.int32))
    with pytest.raises(FormatError, match="not rigid"):
        fileio.write_pose(tmp_path / "p.txt", np.diag([1.0, 1.0, 3.0, 1.0]))
    assert list(tmp_path.iterdir()) == []


def test_nan_pose_only_where_allowed(tmp_path):
    fileio.write_pose(tmp_path / "none.txt", np.full((4, 4), np.nan), allow_nan=True)
    assert np.isnan(fileio.read_pose(tmp_path / "none.txt", allow_nan=True)).all()
    with pytest.raises(FormatError, match="NaN"):
        fileio.read_pose(tmp_path / "none.txt")


def test_metadata_round_trip_and_validation(tmp_path):
    layout = SceneLayout(tmp_path)
    meta = SceneMetadata("mini-train-00", 7, "mini", "test 0", split="train", area_m2=23.5, rooms=2,
                         object_counts={"chair": 4}, statistics={"textureless_fraction": 0.7})
    write_metadata(layout, meta)
    assert read_metadata(layout) == meta
    data = fileio.read_yaml(layout.metadata)
    data["colour"] = "red"
    fileio.write_yaml(layout.metadata, data)
    with pytest.raises(FormatError, match=r"scene.yaml: unknown field\(s\) \['colour'\]"):
        read_metadata(layout)
    with pytest.raises(FormatError, match="field 'split'"):
        write_metadata(layout, SceneMetadata("a", 1, "r", "g", split="validation"))
    with pytest.raises(FormatError, match="field 'scene_id'"):
        write_metadata(layout, SceneMetadata("../escape", 1, "r", "g"))


def test_intrinsics_file_validation(tmp_path):
    fileio.write_yaml(tmp_path / "intrinsics.yaml", {"width": 640, "height": 480, "fx": 480})
    with pytest.raises(FormatError, match="intrinsics.yaml: expected exactly the fields"):
        read_intrinsics(tmp_path / "intrinsics.yaml")


def test_traversable_map_round_trip_and_ros_convention(tmp_path):
    free = np.zeros((4, 6), dtype=bool)
    free[3, 0] = True  # bottom-left cell
    free[0, 5] = True  # top-right cell
    tmap = TraversableMap(free, 0.05, (1.0, -2.0))
    write_traversable_map(tmp_path / "maps" / "traversable.yaml", tmap)
    back = read_traversable_map(tmp_path / "maps" / "traversable.yaml")
    np.testing.assert_array_equal(back.free, free)
    assert back.resolution == 0.05 and back.origin == (1.0, -2.0)
    # The lower-left cell's centre is origin + half a cell, as map_server defines it.
    np.testing.assert_allclose(back.cell_to_world(np.array([[3, 0]])), [[1.025, -1.975]])
    np.testing.assert_array_equal(back.world_to_cell(np.array([[1.29, -1.81]])), [[0, 5]])
    assert back.is_free(np.array([[1.01, -1.99], [1.29, -1.81], [1.1, -1.9], [-5.0, 0.0]])).tolist() == [
        True, True, False, False]
    text = fileio.read_yaml(tmp_path / "maps" / "traversable.yaml")
    assert text["image"] == "traversable.png" and text["origin"] == [1.0, -2.0, 0.0]


def test_traversable_map_bad_yaml(tmp_path):
    fileio.write_yaml(tmp_path / "m.yaml", {"image": "m.png", "resolution": -1, "origin": [0, 0, 0]})
    with pytest.raises(FormatError, match="field 'resolution'"):
        read_traversable_map(tmp_path / "m.yaml")


def test_manifest_detects_corruption_missing_and_extra_files(tmp_path):
    rng = np.random.default_rng(0)
    stream = SceneLayout(tmp_path).stream("seq-test")
    write_intrinsics(stream / "intrinsics.yaml", INTR)
    write_frame(stream, make_frame(0, rng))
    assert not is_complete(tmp_path)  # no manifest yet
    manifest = write_manifest(tmp_path)
    assert len(manifest["files"]) == 5 and is_complete(tmp_path)
    png = frame_paths(stream, "frame-000000")["color"]
    data = bytearray(png.read_bytes())
    data[-20] ^= 0xFF
    png.write_bytes(bytes(data))
    assert any("checksum differs" in p for p in verify_manifest(tmp_path))
    png.unlink()
    (tmp_path / "stray.txt").write_text("x")
    problems = verify_manifest(tmp_path)
    assert any("missing" in p for p in problems) and any("not listed" in p for p in problems)
    (tmp_path / "manifest.json").write_text("{")
    assert "unreadable manifest" in verify_manifest(tmp_path)[0]


def test_temporaries_are_named_by_exact_patterns_and_a_complete_folder_holds_none(tmp_path):
    rng = np.random.default_rng(0)
    stream = SceneLayout(tmp_path).stream("seq-test")
    write_intrinsics(stream / "intrinsics.yaml", INTR)
    write_frame(stream, make_frame(0, rng))
    # What killed writers leave, made by the writers themselves: atomic_path's file (never renamed into
    # place), Blender saving to that name ("@" appended), the renderer's work folder with its colour.png.
    writing = [fileio.atomic_path(tmp_path / "model" / "mesh.ply"), fileio.atomic_path(tmp_path / "scene.blend")]
    half = writing[0].__enter__()
    half.write_bytes(b"ply\n")
    blend = writing[1].__enter__()
    blend.rename(f"{blend}@")
    work = fileio.temporary_folder(stream, "render")
    (work / "colour.png").write_bytes(b"png")
    # Hidden files of other names are not ours: never taken for temporaries.
    for name in (".notes", ".mesh.tmp.ply", ".mesh.abc.tmp.ply", ".render-mine", ".stage-model.done"):
        (tmp_path / name).write_text("mine")
    (tmp_path / ".render-cache").mkdir()
    assert fileio.find_temporaries(tmp_path) == sorted([half, Path(f"{blend}@"), work])
    manifest = write_manifest(tmp_path)
    assert not any(rel.startswith(".") or "/." in rel for rel in manifest["files"])  # hidden files never listed
    problems = verify_manifest(tmp_path)
    assert len(problems) == 3 and all("a temporary left by an interrupted write" in p for p in problems)
    assert fileio.remove_temporaries(tmp_path) == sorted([half, Path(f"{blend}@"), work])
    assert verify_manifest(tmp_path) == [] and fileio.find_temporaries(tmp_path) == []
    assert (tmp_path / ".mesh.abc.tmp.ply").is_file() and (tmp_path / ".render-cache").is_dir()
    with pytest.raises(ValueError):
        fileio.temporary_folder(tmp_path, "scratch")  # only the tags the patterns name


def test_partial_manifest_ignores_unlisted_files(tmp_path):
    (tmp_path / "a.txt").write_text("a")
    (tmp_path / "b.txt").write_text("b")
    write_manifest(tmp_path, {"kind": "dataset"}, files=[tmp_path / "a.txt"])
    assert is_complete(tmp_path)
    assert json.loads((tmp_path / "manifest.json").read_text())["kind"] == "dataset"
    (tmp_path / "a.txt").write_text("changed")
    assert not is_complete(tmp_path)


def test_written_files_get_the_usual_permissions(tmp_path):
    fileio.write_text(tmp_path / "a.txt", "x")
    umask = os.umask(0)
    os.umask(umask)
    assert (tmp_path / "a.txt").stat().st_mode & 0o777 == 0o666 & ~umask


def test_layout_accepts_string_paths(tmp_path):
    layout = SceneLayout(str(tmp_path))
    assert layout.stream("seq-50cm-60deg") == tmp_path / "basis" / "seq-50cm-60deg"
    assert layout.mesh == tmp_path / "mesh" / "scene.ply"


def test_a_scene_keeps_its_id_while_built_in_its_partial_folder(tmp_path):
    from aclkit.scene_format import partial_folder, scene_name

    work = partial_folder(tmp_path / "scenes" / "acl-synthetic-test-00")
    assert work == tmp_path / "scenes" / ".acl-synthetic-test-00.partial"
    # Pictures, info records and file headers written during the build name the scene, not the hidden folder.
    assert SceneLayout(work).name == scene_name(work) == "acl-synthetic-test-00"
    assert SceneLayout(tmp_path / "scenes" / "acl-synthetic-test-00").name == "acl-synthetic-test-00"
    assert scene_name(tmp_path / ".hidden") == ".hidden"
