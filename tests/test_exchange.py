"""Import from and export to the 7-Scenes and ACE layouts, on real 7-Scenes frames."""

from __future__ import annotations

import numpy as np
import pytest

from aclkit import fileio
from aclkit.exchange import (ace_calibration_text, export_7scenes, export_ace, import_7scenes, is_7scenes_folder,
                             list_7scenes_frames, read_posed_folder)
from aclkit.conventions import Intrinsics
from aclkit.fileio import FormatError
from aclkit.scene_format import list_frames, read_frame, read_intrinsics

NAMES = ["frame-000000", "frame-000001", "frame-000400"]


@pytest.fixture(scope="module")
def imported(seven_scenes, tmp_path_factory):
    out = tmp_path_factory.mktemp("stream")
    import_7scenes(seven_scenes, out, NAMES)
    return out


def test_import_reads_calibration_and_all_files(imported, seven_scenes):
    assert is_7scenes_folder(seven_scenes) and not is_7scenes_folder(imported)
    intr = read_intrinsics(imported / "intrinsics.yaml")
    assert intr == Intrinsics(640, 480, 585.0, 585.0, 320.0, 240.0)
    assert list_frames(imported) == NAMES
    f = read_frame(imported, "frame-000400", intr)
    raw = fileio.read_depth_png(seven_scenes / "frame-000400.depth.png")
    valid = raw > 0
    assert valid.mean() > 0.5  # a real Kinect frame is mostly valid
    np.testing.assert_allclose(f.depth[valid], raw[valid] / 1000.0, rtol=1e-6)
    assert (f.depth[~valid] == 0).all()
    np.testing.assert_array_equal(f.world_from_cam, np.loadtxt(seven_scenes / "frame-000400.pose.txt"))


def test_round_trip_back_to_7scenes_is_bit_exact(imported, seven_scenes, tmp_path):
    export_7scenes(imported, tmp_path, invalid_depth=0)  # this copy of 7-Scenes uses 0 for invalid
    for name in NAMES:
        assert (tmp_path / f"{name}.depth.png").read_bytes() != b""
        np.testing.assert_array_equal(fileio.read_depth_png(tmp_path / f"{name}.depth.png"),
                                      fileio.read_depth_png(seven_scenes / f"{name}.depth.png"))
        np.testing.assert_array_equal(fileio.read_color(tmp_path / f"{name}.color.png"),
                                      fileio.read_color(seven_scenes / f"{name}.color.jpg"))
        np.testing.assert_array_equal(np.loadtxt(tmp_path / f"{name}.pose.txt"),
                                      np.loadtxt(seven_scenes / f"{name}.pose.txt"))
    np.testing.assert_array_equal(np.loadtxt(tmp_path / "camera-intrinsics.txt"),
                                  np.loadtxt(seven_scenes / "camera-intrinsics.txt"))
    # And the exported folder reads back as a 7-Scenes folder with the same frames.
    intr, frames = read_posed_folder(tmp_path)
    assert intr.fx == 585.0 and [f.name for f in frames] == NAMES


def test_export_with_original_invalid_code(imported, tmp_path):
    export_7scenes(imported, tmp_path)
    raw = fileio.read_depth_png(tmp_path / "frame-000000.depth.png")
    ours = fileio.read_depth_png(imported / "frame-000000.depth.png")
    assert (ours == 0).any()
    np.testing.assert_array_equal(raw == 65535, ours == 0)


def test_ace_layout(imported, tmp_path):
    counts = export_ace(tmp_path, imported, imported)
    assert counts == {"train": 3, "test": 3}
    for split in ("train", "test"):
        for sub, suffix in (("rgb", "color.png"), ("depth", "depth.png"), ("poses", "pose.txt"),
                            ("calibration", "calibration.txt")):
            files = sorted(p.name for p in (tmp_path / split / sub).iterdir())
            assert files == [f"{n}.{suffix}" for n in NAMES]
    assert float((tmp_path / "train" / "calibration" / "frame-000000.calibration.txt").read_text()) == 585.0


def test_ace_calibration_falls_back_to_a_matrix():
    assert ace_calibration_text(Intrinsics()) == "480.0\n"
    off_centre = Intrinsics(640, 480, 480.0, 480.0, 318.5, 241.0)
    np.testing.assert_array_equal(np.array([l.split() for l in ace_calibration_text(off_centre).splitlines()],
                                           float), off_centre.K)


def test_missing_calibration_needs_a_focal_length(seven_scenes, tmp_path):
    for ext in ("color.jpg", "depth.png", "pose.txt"):
        (tmp_path / f"frame-000000.{ext}").write_bytes((seven_scenes / f"frame-000000.{ext}").read_bytes())
    with pytest.raises(FormatError, match="pass the focal length"):
        import_7scenes(tmp_path, tmp_path / "out")
    import_7scenes(tmp_path, tmp_path / "out", focal=500.0)
    assert read_intrinsics(tmp_path / "out" / "intrinsics.yaml").cx == 320.0


def test_empty_or_missing_folders(tmp_path):
    with pytest.raises(FormatError, match="no 7-Scenes frames"):
        import_7scenes(tmp_path, tmp_path / "out")
    with pytest.raises(FormatError, match="folder not found"):
        list_7scenes_frames(tmp_path / "nope")
