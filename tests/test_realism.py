"""eval.realism on frames whose statistics are known by construction."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from aclkit.conventions import Intrinsics
from eval.realism import (FrameStatistics, angle_bin_edges, camera_up, depth_edges, frame_statistics, sift_keypoints,
                          summarise, window_normals)

INTR = Intrinsics(160, 120, 120.0, 120.0, 80.0, 60.0)
GREY = np.full((120, 160, 3), 128, np.uint8)
DOWN = np.array([0.0, 0.0, -1.0])  # up, in a camera looking straight down at the floor (OpenCV: z forward)
LEVEL_UP = np.array([0.0, -1.0, 0.0])  # up, in a level camera (y down)
REPO = Path(__file__).resolve().parents[1]


def test_a_flat_wall_has_no_edges_and_one_normal():
    depth = np.full((120, 160), 2.0, np.float32)
    s = frame_statistics(GREY, depth, INTR, DOWN)  # the "wall" is the floor seen from above: normal along up
    assert s.valid_depth_share == 1.0
    assert s.depth_edge_density == 0.0 and s.hole_boundary_density == 0.0
    normals = window_normals(depth, INTR, np.zeros(depth.shape, bool))
    assert len(normals) == s.normals_measured > 500
    np.testing.assert_allclose(normals, np.tile([0.0, 0.0, -1.0], (len(normals), 1)), atol=1e-6)
    assert s.up_angle_histogram[0] == pytest.approx(1.0)  # every normal within the first bin of up
    assert s.off_axis_normal_share == 0.0
    # The same plane before a level camera is a wall: every normal at 90 degrees from up, in the one bin there.
    wall = frame_statistics(GREY, depth, INTR, LEVEL_UP)
    assert wall.up_angle_histogram[np.searchsorted(angle_bin_edges(), 90.0) - 1] == pytest.approx(1.0)
    assert wall.off_axis_normal_share == 0.0


def test_a_floor_seen_by_a_level_camera_faces_up():
    # The floor 1 m below a level camera: y = 1, so z = fy / (v + 0.5 - cy); rows near the horizon are left
    # invalid, where one row's step in depth passes the edge threshold.
    v = np.arange(120)[:, None] + 0.5 - INTR.cy
    depth = np.where(v > 25, INTR.fy / np.maximum(v, 1e-9), 0.0) * np.ones((1, 160))
    s = frame_statistics(GREY, depth.astype(np.float64), INTR, LEVEL_UP)
    assert s.depth_edge_density == 0.0
    assert s.normals_measured > 50
    assert s.up_angle_histogram[0] == pytest.approx(1.0)
    # Tilted by 30 degrees about x (a bin's centre), up is 30 degrees from the floor's normal.
    tilt = np.radians(30)
    up = np.array([0.0, -np.cos(tilt), np.sin(tilt)])
    s30 = frame_statistics(GREY, depth.astype(np.float64), INTR, up)
    assert s30.up_angle_histogram[np.searchsorted(angle_bin_edges(), 30.0) - 1] == pytest.approx(1.0)
    assert s30.off_axis_normal_share == 1.0


def test_a_box_edge_marks_the_two_columns_at_the_step():
    depth = np.full((120, 160), 2.0)
    depth[:, 80:] = 1.0  # a box face 1 m nearer than the wall behind it
    edge, hole = depth_edges(depth)
    assert edge[:, [79, 80]].all() and edge.sum() == 2 * 120
    s = frame_statistics(GREY, depth, INTR, DOWN)
    assert s.depth_edge_density == pytest.approx(2 / 160)
    # Windows across the step are left out; the rest are the two fronto-parallel planes.
    assert s.up_angle_histogram[0] == pytest.approx(1.0)


def test_a_slope_below_the_threshold_is_not_an_edge_and_a_hole_is_not_an_edge():
    depth = np.geomspace(1.0, 1.04 ** 159, 160)[None, :] * np.ones((120, 1))  # 4 % steps: under the 5 %
    depth[60, 100] = 0.0
    edge, hole = depth_edges(depth)
    assert not edge.any()
    assert hole.sum() == 4 and hole[59, 100] and hole[61, 100] and hole[60, 99] and hole[60, 101]
    s = frame_statistics(GREY, depth, INTR, DOWN)
    assert s.hole_boundary_density == pytest.approx(4 / (depth.size - 1))
    assert s.valid_depth_share == pytest.approx(1 - 1 / depth.size)


def test_sift_finds_nothing_on_a_blank_image_and_many_keypoints_on_a_checkerboard():
    assert sift_keypoints(np.full((240, 320), 128, np.uint8)) == 0
    yy, xx = np.mgrid[0:240, 0:320]
    board = (((yy // 12) + (xx // 12)) % 2 * 200 + 28).astype(np.uint8)
    assert sift_keypoints(board) > 100


def test_colour_statistics_of_known_images():
    depth = np.full((120, 160), 2.0)
    s = frame_statistics(GREY, depth, INTR, DOWN)
    assert s.luminance_mean == pytest.approx(128.0) and s.luminance_std == pytest.approx(0.0)
    assert s.gradient_mean == 0.0 and s.saturation_mean == 0.0 and s.sift_keypoints == 0
    red = np.zeros_like(GREY)
    red[..., 0] = 255
    assert frame_statistics(red, depth, INTR, DOWN).saturation_mean == pytest.approx(1.0)


def test_bad_input_raises_a_clear_error():
    depth = np.full((120, 160), 2.0)
    with pytest.raises(ValueError, match="uint8"):
        frame_statistics(GREY.astype(np.float32), depth, INTR, DOWN)
    with pytest.raises(ValueError, match="H x W x 3"):
        frame_statistics(GREY[..., 0], depth, INTR, DOWN)
    with pytest.raises(ValueError, match="differ in size"):
        frame_statistics(GREY, depth[:100], INTR, DOWN)
    with pytest.raises(ValueError, match="intrinsics are 640x480"):
        frame_statistics(GREY, depth, Intrinsics(), DOWN)
    with pytest.raises(ValueError, match="float array"):
        frame_statistics(GREY, (depth * 1000).astype(np.uint16), INTR, DOWN)
    bad = depth.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="finite"):
        frame_statistics(GREY, bad, INTR, DOWN)
    with pytest.raises(ValueError, match="up_cam"):
        frame_statistics(GREY, depth, INTR, np.zeros(3))
    with pytest.raises(ValueError, match="4x4"):
        camera_up(np.eye(3), np.array([0.0, 0.0, 1.0]))
    with pytest.raises(ValueError, match="H x W uint8"):
        sift_keypoints(np.zeros((10, 10, 3), np.uint8))


def test_camera_up_turns_world_up_into_the_camera_frame():
    # A level camera looking along +y (the agent's yaw 0): x right, y down = -z world, z forward = +y world.
    pose = np.eye(4)
    pose[:3, :3] = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
    np.testing.assert_allclose(camera_up(pose, np.array([0.0, 0.0, 2.0])), LEVEL_UP, atol=1e-12)


def test_summarise_pools_histograms_by_normal_count():
    hist_a, hist_b = np.zeros(37), np.zeros(37)
    hist_a[0], hist_b[18] = 1.0, 1.0
    common = dict(valid_depth_share=1.0, depth_edge_density=0.0, hole_boundary_density=0.0, luminance_mean=0.0,
                  luminance_std=0.0, gradient_mean=0.0, saturation_mean=0.0)
    a = FrameStatistics(sift_keypoints=10, normals_measured=300, off_axis_normal_share=0.0, up_angle_histogram=hist_a,
                        **common)
    b = FrameStatistics(sift_keypoints=30, normals_measured=100, off_axis_normal_share=float("nan"),
                        up_angle_histogram=hist_b, **common)
    out = summarise([a, b, b])
    assert out["sift_keypoints"] == {"mean": pytest.approx(70 / 3), "median": 30.0}
    assert out["off_axis_normal_share"]["mean"] == 0.0  # NaN (no normals) is left out, not counted as zero
    assert out["up_angle_histogram"]["share"][0] == pytest.approx(0.6)
    assert out["up_angle_histogram"]["share"][18] == pytest.approx(0.4)
    with pytest.raises(ValueError):
        summarise([])


def test_the_benchmark_never_reads_the_withheld_real_frames(seven_scenes):
    spec = importlib.util.spec_from_file_location("bench_realism", REPO / "benchmarks" / "bench_realism.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    assert bench.REAL.resolve() == seven_scenes.resolve()
    names = bench.real_names()
    assert len(names) == bench.REAL_FRAMES == len(set(names))
    indices = [int(n.split("-")[1]) for n in names]
    assert not any(lo <= i <= hi for i in indices for lo, hi in bench.WITHHELD)
