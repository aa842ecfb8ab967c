"""The texture-free QA check: depths of overlapping frames agree under right poses, not under wrong ones."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from aclkit import qa
from aclkit.conventions import BLENDER_FROM_OPENCV, Intrinsics, PlanarPose, world_from_cam_planar
from aclkit.depth_consistency import DepthPair, check_stream, consecutive_overlap, inconsistent_frames, own_agreement
from aclkit.fileio import write_pose
from aclkit.recipe import QAParams
from aclkit.scene_format import frame_paths, read_stream
from policy.fixtures.synthetic_scene import SyntheticRoom, write_synthetic_scene

# A plain room: no texture at all, so SfM cannot check it and the depth check must.
ROOM = SyntheticRoom(textured="none", scan_spacing_m=1.5, scan_headings=6)


@pytest.fixture(scope="module")
def plain_stream(tmp_path_factory):
    layout = write_synthetic_scene(tmp_path_factory.mktemp("dc") / "plain", ROOM)
    return layout.stream("seq-50cm-60deg")


@pytest.fixture(scope="module")
def frames(plain_stream):
    intr, frames = read_stream(plain_stream)
    names = [f.name for f in frames]
    return intr, names, {f.name: f.world_from_cam for f in frames}, {f.name: f.depth for f in frames}


def test_right_poses_agree_and_wrong_conventions_see_through_surfaces(frames):
    intr, names, poses, depths = frames
    right = check_stream(names, poses, depths, intr)
    assert len(right) > 10
    assert np.median([p.violation for p in right]) < 0.005
    assert np.median([p.overlap for p in right]) > 0.1 and np.median([p.agreement for p in right]) > 0.95
    flipped = check_stream(names, {n: p @ BLENDER_FROM_OPENCV for n, p in poses.items()}, depths, intr)
    assert not flipped or np.median([p.agreement for p in flipped]) < 0.2
    scaled = {n: p.copy() for n, p in poses.items()}
    for p in scaled.values():
        p[:3, 3] = 1.3 * p[:3, 3] - 1.0
    assert np.median([p.agreement for p in check_stream(names, scaled, depths, intr)]) < 0.3


def _facing_z_depth(centre: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """Depth of a camera looking along +z (identity rotation) at a wall z = 4 behind a plate z = 2.5, |x| <= 0.4, |y| <= 0.3."""
    u, v = np.meshgrid(np.arange(intr.width) + 0.5, np.arange(intr.height) + 0.5)
    rx, ry = (u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy
    depth = np.full(u.shape, 4.0 - centre[2])
    z = 2.5 - centre[2]
    on_plate = (np.abs(centre[0] + z * rx) <= 0.4) & (np.abs(centre[1] + z * ry) <= 0.3)
    depth[on_plate] = z
    return depth.astype(np.float32)


def test_a_camera_behind_an_occluder_is_judged_by_its_own_points():
    # B stands close to the plate: the others' wall points are occluded in B (their agreement with B is
    # low, as it must be), while everything B sees the others see too. B is right, and must pass.
    intr = Intrinsics(width=64, height=48, fx=48.0, fy=48.0, cx=32.0, cy=24.0)
    centres = {"a": np.array([0.0, 0.0, 0.0]), "a2": np.array([0.2, 0.0, 0.0]), "b": np.array([0.0, 0.0, 2.0])}
    poses = {n: np.eye(4) for n in centres}
    for n, c in centres.items():
        poses[n][:3, 3] = c
    depths = {n: _facing_z_depth(c, intr) for n, c in centres.items()}
    names = list(centres)
    pairs = {(p.a, p.b): p for p in check_stream(names, poses, depths, intr, stride=1)}
    assert pairs["a", "b"].agreement < 0.3 and pairs["a", "b"].violation < 0.01  # occluded, not seen through
    assert pairs["b", "a"].agreement > 0.95
    own = own_agreement(names, list(pairs.values()))
    assert min(own.values()) > 0.9, own
    # B moved 0.6 m sideways: its plate points now float in front of the wall the others see.
    moved = {n: p.copy() for n, p in poses.items()}
    moved["b"][0, 3] += 0.6
    own = own_agreement(names, check_stream(names, moved, depths, intr, stride=1))
    assert own["b"] < 0.5 and own["a"] > 0.9 and own["a2"] > 0.9, own


def _voting_pairs(names: list[str], moved: set[str], reach: int = 3) -> list[DepthPair]:
    """Both directions of every pair up to ``reach`` frames apart: agreeing unless exactly one of them moved,
    then seeing through 40 % of each other's points."""
    return [DepthPair(a, b, 1000, 0.5, 0.0, 0.97) if (a in moved) == (b in moved) else DepthPair(a, b, 1000, 0.0, 0.4, 0.05)
            for i, a in enumerate(names) for j, b in enumerate(names) if a != b and abs(i - j) <= reach]


def test_frames_moved_together_are_outvoted_and_their_neighbours_are_not():
    # A chain (each frame overlaps the three before and after it, like keyframes 60 degrees apart) with a
    # block of three moved together: f6 and f7, at the end, see more moved frames than right ones.
    names = [f"f{i}" for i in range(8)]
    moved = {"f3", "f4", "f5"}  # the same shift: they agree with each other, f4 (between the others) best
    pairs = _voting_pairs(names, moved)
    own = own_agreement(names, pairs)
    assert own["f4"] > 0.9  # "its own points agree with some frame" vouches for all three
    wrong, support = inconsistent_frames(names, pairs, min_agreement=0.5)
    assert wrong == ["f3", "f4", "f5"]
    assert all(support[n] == 0.0 for n in moved)
    assert all(support[n] == 1.0 for n in names if n not in moved)  # wrong neighbours have no vote
    # A moved frame that overlaps only the moved frames beside it agrees with them alone: it moved with them.
    names = [f"f{i}" for i in range(10)]
    moved = {"f4", "f5", "f6"}
    pairs = [pr for pr in _voting_pairs(names, moved) if "f5" not in (pr.a, pr.b) or {pr.a, pr.b} <= moved]
    wrong, support = inconsistent_frames(names, pairs, min_agreement=0.5)
    assert wrong == ["f4", "f5", "f6"] and support["f5"] is None
    assert inconsistent_frames(names, _voting_pairs(names, set()), 0.5) == ([], {n: 1.0 for n in names})
    # Occlusion lowers one direction only: a pair agrees when either direction does.
    one_way = [pr for pr in _voting_pairs(names, set()) if not (pr.a == "f0" and pr.b in ("f1", "f2"))]
    one_way += [DepthPair("f0", b, 1000, 0.1, 0.0, 0.2) for b in ("f1", "f2")]
    assert inconsistent_frames(names, one_way, 0.5)[0] == []
    # A frame with no overlapping frame has no votes: nothing judges it.
    far = inconsistent_frames(names + ["alone"], _voting_pairs(names, set()), 0.5)
    assert far[0] == [] and far[1]["alone"] is None


def test_frames_hidden_from_each_other_by_a_wall_are_no_evidence():
    # Two rooms along z, a wall at z = 2 between them (far wall of the second at z = 5), cameras facing +z
    # within 3 m of each other across it: the second room's points are hidden behind the wall in the first
    # room's frames (agreement 0, and nothing seen through). Occlusion, not a contradiction.
    intr = Intrinsics(width=64, height=48, fx=48.0, fy=48.0, cx=32.0, cy=24.0)
    centres = {"a": [0.0, 0.0, 0.0], "a2": [0.3, 0.0, 0.0], "b": [0.0, 0.0, 2.5], "b2": [0.3, 0.0, 2.5],
               "b3": [-0.3, 0.0, 2.5]}
    poses = {n: np.eye(4) for n in centres}
    for n, c in centres.items():
        poses[n][:3, 3] = c
    depths = {n: np.full((intr.height, intr.width), (2.0 if c[2] < 2.0 else 5.0) - c[2], np.float32)
              for n, c in centres.items()}
    names = list(centres)
    pairs = check_stream(names, poses, depths, intr, stride=1)
    across = [pr for pr in pairs if pr.a.startswith("b") and pr.b.startswith("a")]
    assert across and all(pr.agreement == 0.0 and pr.violation == 0.0 for pr in across)
    wrong, support = inconsistent_frames(names, pairs, 0.5)
    assert wrong == [] and all(s == 1.0 for s in support.values()), support
    # The wall hides no error in either room: b2 moved 72 cm towards the far wall sees through b's and b3's.
    moved = {n: p.copy() for n, p in poses.items()}
    moved["b2"][2, 3] += 0.72
    assert inconsistent_frames(names, check_stream(names, moved, depths, intr, stride=1), 0.5)[0] == ["b2"]


def test_consecutive_overlap_is_high_for_a_turn_and_zero_for_opposite_views(frames):
    intr, names, poses, depths = frames
    co = consecutive_overlap(names[:3], poses, depths, intr)  # 60 degree turns on one spot
    assert all(0.05 < c < 1.0 for c in co)
    far = {"a": world_from_cam_planar(PlanarPose(1.0, 1.5, 0.0)), "b": world_from_cam_planar(PlanarPose(1.0, 1.5, np.pi))}
    d = {k: depths[names[0]] for k in far}
    assert consecutive_overlap(["a", "b"], far, d, intr) == [0.0]


def test_qa_passes_a_textureless_stream_on_depth_and_catches_a_flip(plain_stream, tmp_path):
    report = qa.run_qa(plain_stream, tmp_path / "qa-right", QAParams())
    assert not report.sfm_applicable  # plain paint: no features to match
    assert report.passed, report.reasons
    assert any("SfM cannot vouch" in w for w in report.warnings)
    bad = tmp_path / "flipped"
    shutil.copytree(plain_stream, bad)
    _, fr = read_stream(bad)
    for f in fr:
        write_pose(frame_paths(bad, f.name)["pose"], f.world_from_cam @ BLENDER_FROM_OPENCV)
    report = qa.run_qa(bad, tmp_path / "qa-flipped", QAParams())
    assert not report.passed
    assert any("land on the surface" in r for r in report.reasons)


def test_one_wrong_pose_is_named(plain_stream, tmp_path):
    bad = tmp_path / "one-wrong"
    shutil.copytree(plain_stream, bad)
    _, fr = read_stream(bad)
    wrong = fr[4]
    moved = wrong.world_from_cam.copy()
    moved[:3, 3] += [0.6, -0.4, 0.0]
    write_pose(frame_paths(bad, wrong.name)["pose"], moved)
    report = qa.run_qa(bad, tmp_path / "qa", QAParams())
    assert not report.passed
    assert wrong.name in report.depth.bad_frames
