"""The MAP / QUERY / OUT relocalisation tool on a few real frames, through its command line."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from aclkit import fileio
from policy.relocaliser.tool import main, read_query_folder


def _link(src: Path, dst: Path, names: list[str], pose: bool = True) -> None:
    dst.mkdir(parents=True, exist_ok=True)
    shutil.copy(src / "camera-intrinsics.txt", dst)
    for n in names:
        for part in ("color.jpg", "depth.png") + (("pose.txt",) if pose else ()):
            (dst / f"{n}.{part}").symlink_to(src / f"{n}.{part}")


def test_tool_writes_a_pose_per_query_frame(seven_scenes, tmp_path, capsys):
    mp, q, out = tmp_path / "map", tmp_path / "query", tmp_path / "out"
    _link(seven_scenes, mp, [f"frame-{i:06d}" for i in range(0, 50, 5)])
    _link(seven_scenes, q, ["frame-000012", "frame-000027"])
    _link(seven_scenes, q, ["frame-000043"], pose=False)  # a query frame without ground truth
    # A query frame with no valid depth at all: the tool must write a NaN pose.
    shutil.copy(seven_scenes / "frame-000033.color.jpg", q / "frame-000033.color.jpg")
    fileio.write_depth_png(q / "frame-000033.depth.png", np.zeros((480, 640), np.uint16))
    rc = main(["relocalise", "--map", str(mp), "--query", str(q), "--out", str(out), "--seed", "3",
               "--save-model", str(tmp_path / "model.npz")])
    assert rc == 0
    assert "within 5 cm / 5 deg" in capsys.readouterr().out
    names = ["frame-000012", "frame-000027", "frame-000033", "frame-000043"]
    assert sorted(p.name for p in out.glob("*.pose.txt")) == [f"{n}.pose.txt" for n in names]
    assert np.isnan(fileio.read_pose(out / "frame-000033.pose.txt", allow_nan=True)).all()
    good = fileio.read_pose(out / "frame-000012.pose.txt")
    truth = fileio.read_pose(seven_scenes / "frame-000012.pose.txt")
    assert np.linalg.norm(good[:3, 3] - truth[:3, 3]) < 0.05
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 4 and summary["estimates"] == 3
    assert summary["accuracy"]["graded_frames"] == 2  # frames with a pose file
    assert summary["accuracy"]["within_5cm_5deg"] == 1.0
    assert (tmp_path / "model.npz").is_file()


def test_query_folder_without_calibration_needs_a_focal(seven_scenes, tmp_path):
    q = tmp_path / "q"
    _link(seven_scenes, q, ["frame-000012"])
    (q / "camera-intrinsics.txt").unlink()
    with pytest.raises(fileio.FormatError):
        read_query_folder(q)
    intr, frames = read_query_folder(q, focal=585.0)
    assert intr.fx == 585.0 and intr.cx == 320.0 and frames[0].world_from_cam is not None
    with pytest.raises(fileio.FormatError):
        read_query_folder(tmp_path / "missing")


def test_tool_reports_unusable_input_cleanly(seven_scenes, tmp_path):
    mp, q = tmp_path / "map", tmp_path / "query"
    _link(seven_scenes, q, ["frame-000012"])
    mp.mkdir()  # no frames at all
    assert main(["relocalise", "--map", str(mp), "--query", str(q), "--out", str(tmp_path / "out")]) == 2
