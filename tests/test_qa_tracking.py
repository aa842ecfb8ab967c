"""QA with a tracking stream (``aclkit.qa_tracking``, ``pipeline.qa_stage``): pycolmap vouches for a scene's
keyframes, and wrong poses fail on its verdict as well as on the depth check's.

The scene is a textured box room (``aclkit.synthetic``; 6 x 4 x 2.5 m) whose
keyframes, rendered by the fast renderer at 320 x 240, walk a loop 1.2 m from
the walls with a turn at each corner, as ``basis/scan.json`` plans them.
Wrong-pose copies rewrite the stream's pose files and keep the plan, the mesh
and the colour bytes, so they share one work folder: the keyframe database,
the tracking stream's rig and its model are made once.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from aclkit import fileio, qa, qa_tracking, qa_verdict
from aclkit.conventions import BLENDER_FROM_OPENCV, Intrinsics, rotation_error_deg, world_from_cam_look
from aclkit.qa_tracking import interpolate_path, match_pairs, rig_from_params, tracking_image
from aclkit.recipe import QAParams
from aclkit.scene_format import Frame, SceneLayout, frame_name, frame_paths, list_frames, write_frame, write_intrinsics
from aclkit.synthetic import box_room, noise_color

STREAM = "seq-50cm-60deg"
INTR = Intrinsics(320, 240, 240.0, 240.0, 160.0, 120.0)
SIZE = (6.0, 4.0, 2.5)
MIRROR_Y = np.diag([1.0, -1.0, 1.0, 1.0])
# Coarser than the defaults (acl-synthetic's plain walls need those; this room is textured everywhere), so the
# module's one mapping stays short on two cores.
PARAMS = QAParams(tracking_step_m=0.3, tracking_step_deg=30.0, tracking_max_num_features=256)

WRONG = {
    "blender": lambda ps: [p @ BLENDER_FROM_OPENCV for p in ps],  # Blender camera axes read as OpenCV ones
    "mirror": lambda ps: [MIRROR_Y @ p @ MIRROR_Y for p in ps],  # one world axis flipped, rotations kept proper
    "shuffled": lambda ps: [ps[i] for i in np.random.default_rng(7).permutation(len(ps))],
    "feet": lambda ps: [np.block([[p[:3, :3], p[:3, 3:] / 0.3048], [p[3:]]]) for p in ps],  # depth stays metres
}


def _colours(p: np.ndarray) -> np.ndarray:
    """Two scales of smooth colour noise: blobs that SIFT finds at 320 x 240 from 1-3 m."""
    coarse, fine = noise_color(3, min_period=0.3), noise_color(4, min_period=0.12, max_period=0.4)
    return ((coarse(p).astype(np.int32) + fine(p).astype(np.int32)) // 2).astype(np.uint8)


def loop_poses() -> list[np.ndarray]:
    """Keyframes of a walk round the room 1.2 m from the walls: every 0.5 m, three 30-degree turns per corner."""
    corners = [(1.2, 1.2), (4.8, 1.2), (4.8, 2.8), (1.2, 2.8)]
    poses = []
    for k, (a, b) in enumerate(zip(corners, corners[1:] + corners[:1])):
        a, b = np.array(a), np.array(b)
        yaw = math.atan2(-(b - a)[0], (b - a)[1])  # conventions: yaw 0 looks along +y, positive turns left
        steps = max(1, round(np.linalg.norm(b - a) / 0.5))
        for s in range(steps):
            xy = a + (b - a) * s / steps
            poses.append(world_from_cam_look(np.array([*xy, 1.4]), yaw, -0.1))
        for turn in (1, 2):  # at the next corner, turn left 90 degrees in three steps
            poses.append(world_from_cam_look(np.array([*b, 1.4]), yaw + turn * math.pi / 6, -0.1))
    return poses


def write_loop_scene(root: Path) -> SceneLayout:
    """A scene folder with what the qa stage reads: mesh, scan plan, the basis stream (colour, depth, poses)."""
    from policy.scene.renderer import MitsubaRenderer

    layout = SceneLayout(root)
    verts, tris, cols = box_room(SIZE, spacing=0.04, color_fn=_colours)
    fileio.write_mesh_ply(layout.mesh, verts, tris, cols)
    stream = layout.stream(STREAM)
    write_intrinsics(stream / "intrinsics.yaml", INTR)
    renderer = MitsubaRenderer(layout.mesh, INTR)
    keyframes = []
    for i, pose in enumerate(loop_poses()):
        f = renderer.render(pose)
        write_frame(stream, Frame(frame_name(i), f.color, f.depth, pose))
        keyframes.append({"name": frame_name(i), "trajectory_index": i, "world_from_cam": pose.tolist()})
    fileio.write_json(layout.scan_plan, {"stream": STREAM, "intrinsics": dataclasses.asdict(INTR),
                                         "keyframes": keyframes})
    return layout


def _rewrite_poses(scene: Path, transform) -> None:
    stream = SceneLayout(scene).stream(STREAM)
    names = list_frames(stream)
    for n, p in zip(names, transform([fileio.read_pose(frame_paths(stream, n)["pose"]) for n in names])):
        fileio.write_pose(frame_paths(stream, n)["pose"], p)


@pytest.fixture(scope="module")
def ws(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("qa-tracking")
    layout = write_loop_scene(root / "scene")
    return {"root": root, "scene": layout.root, "work": root / "work", "reports": {}}


def _qa(ws: dict, kind: str):
    """The report of the true scene or of a wrong-pose copy (pipeline.qa_stage.qa_stream), once per module."""
    from pipeline.qa_stage import qa_stream

    if kind not in ws["reports"]:
        scene = ws["scene"]
        if kind != "true":
            scene = Path(shutil.copytree(ws["scene"], ws["root"] / kind))
            _rewrite_poses(scene, WRONG[kind])
        layout = SceneLayout(scene)
        ws["reports"][kind] = qa_stream(layout.stream(STREAM), layout.qa, PARAMS, work_dir=ws["work"])
    return ws["reports"][kind]


def _any(reasons: list[str], text: str) -> bool:
    return any(text in r for r in reasons)


# ------------------------------------------------------------------ the path


def test_the_path_steps_at_most_the_step_and_passes_through_every_keyframe():
    poses = loop_poses()
    instants, at = interpolate_path(poses, 0.15, 15.0)  # finer than the defaults: more steps to check
    assert at[0] == 0 and len(at) == len(poses) and at == sorted(set(at))
    for k, i in enumerate(at):
        np.testing.assert_array_equal(instants[i], poses[k])
    for a, b in zip(instants, instants[1:]):
        assert np.linalg.norm(a[:3, 3] - b[:3, 3]) <= 0.15 + 1e-9
        assert rotation_error_deg(a[:3, :3], b[:3, :3]) <= 15.0 + 1e-6
        assert abs(np.linalg.det(b[:3, :3]) - 1.0) < 1e-9
    # The fewest equal steps: a 0.5 m stretch takes four instants, a 30-degree turn in place two.
    assert at[1] - at[0] == 4 and at[8] - at[7] == 2
    assert interpolate_path([], 0.15, 15.0) == ([], [])


def test_the_rig_turns_about_the_camera_y_axis_and_pairs_cover_the_stream():
    params = QAParams()
    rig = rig_from_params(params)
    assert rig.cameras == 4 and (rig.intrinsics.width, rig.intrinsics.height) == (320, 240)
    assert math.degrees(2 * math.atan(rig.intrinsics.cx / rig.intrinsics.fx)) == pytest.approx(100.0)
    for c in range(rig.cameras):
        r = rig.rig_from_cam(c)[:3, :3]
        np.testing.assert_allclose(r[:, 1], [0.0, 1.0, 0.0], atol=1e-12)  # the vertical stays
        assert rotation_error_deg(np.eye(3), r) == pytest.approx(min(90.0 * c, 360.0 - 90.0 * c))
    instants, at = interpolate_path(loop_poses()[:4], 0.15, 15.0)
    stream = qa_tracking.TrackingStream(tuple(instants), tuple(at), "scan plan", "x", lambda intr: None)
    keys = [f"{frame_name(k)}.color.png" for k in range(4)]
    pairs = match_pairs(keys, stream, rig, params)
    assert pairs == sorted(set(pairs))
    assert (tracking_image(2, 0), tracking_image(2, 5)) in pairs and (tracking_image(2, 0), tracking_image(2, 6)) not in pairs
    assert (tracking_image(0, 0), tracking_image(1, 2)) in pairs and (tracking_image(0, 0), tracking_image(1, 3)) not in pairs
    assert (keys[1], tracking_image(0, at[1] + 3)) in pairs and (keys[1], tracking_image(2, at[1])) not in pairs
    assert (keys[0], keys[2]) in pairs and (keys[0], keys[3]) not in pairs


def test_the_tracking_path_is_the_plans_where_the_stream_matches_it(tmp_path):
    from pipeline.qa_stage import tracking_for_stream

    scene = tmp_path / "scene"
    layout = SceneLayout(scene)
    stream = layout.stream(STREAM)
    poses = loop_poses()[:5]
    write_intrinsics(stream / "intrinsics.yaml", INTR)
    for i, p in enumerate(poses):
        write_frame(stream, Frame(frame_name(i), np.zeros((240, 320, 3), np.uint8), np.ones((240, 320), np.float32), p))
    assert tracking_for_stream(stream, QAParams()) is None  # no mesh: nothing to render
    verts, tris, cols = box_room(SIZE, spacing=0.5)
    fileio.write_mesh_ply(layout.mesh, verts, tris, cols)
    plain = tracking_for_stream(stream, QAParams())
    assert plain.source == "given poses" and len(plain.keyframe_instants) == 5
    # A plan listing the frames (and one more between them): its poses make the path, not the pose files.
    plan = [poses[0], poses[1], world_from_cam_look(np.array([2.0, 2.0, 1.4]), 0.3), *poses[2:]]
    names = [frame_name(0), frame_name(1), "frame-000099", *[frame_name(i) for i in range(2, 5)]]
    fileio.write_json(layout.scan_plan, {"stream": STREAM, "keyframes": [
        {"name": n, "world_from_cam": p.tolist()} for n, p in zip(names, plan)]})
    planned = tracking_for_stream(stream, QAParams())
    assert planned.source == "scan plan" and planned.checksum != plain.checksum
    np.testing.assert_array_equal(planned.instants[planned.keyframe_instants[2]], poses[2])
    assert any(np.allclose(i, plan[2]) for i in planned.instants)
    _rewrite_poses(scene, WRONG["shuffled"])
    again = tracking_for_stream(stream, QAParams())
    assert again.checksum == planned.checksum  # the pose files under test do not move the path
    colour = again.make_renderer(rig_from_params(QAParams()).intrinsics)(poses[0])
    assert colour.shape == (240, 320, 3) and colour.dtype == np.uint8


# --------------------------------------------------------------- true poses


def test_true_poses_pass_and_pycolmap_vouches_with_the_tracking_stream(ws):
    r = _qa(ws, "true")
    assert r.passed, r.reasons
    t = r.tracking
    assert t is not None and t.source == "scan plan" and t.could_vouch, t
    assert t.num_models == 1 and t.registered_instants_fraction >= 0.9 and t.registered_images_fraction >= 0.9
    assert t.keyframes_registered_fraction >= 0.9
    assert t.tracking_ate_cm < 5.0 and t.ate_cm < 5.0 and t.max_rotation_error_deg < 5.0
    assert t.rpe_translation_cm < 3.0 and t.rpe_rotation_deg < 3.0
    assert abs(t.scale_ratio - 1.0) < 0.03
    assert "pycolmap, tracking stream" in r.vouched_by and "depth consistency" in r.vouched_by
    assert all(f.tracked is not None for f in r.frames)
    summary = (SceneLayout(ws["scene"]).qa / qa.SUMMARY).read_text()
    assert "Checks that could vouch: " in summary and "pycolmap, tracking stream" in summary
    assert "| tracking: keyframe ATE (cm) |" in summary
    print(f"\ntracking: {t.instants} instants, registered {t.registered_instants_fraction:.2f} / images "
          f"{t.registered_images_fraction:.2f} / keyframes {t.keyframes_registered_fraction:.2f}; ATE path "
          f"{t.tracking_ate_cm:.2f} cm, keyframes {t.ate_cm:.2f} cm; RPE {t.rpe_translation_cm:.2f} cm "
          f"{t.rpe_rotation_deg:.2f} deg; scale {t.scale_ratio:.4f}")


def test_the_report_is_reused_until_the_tracking_stream_changes(ws):
    r = _qa(ws, "true")
    layout = SceneLayout(ws["scene"])
    report = layout.qa / qa.REPORT
    stamp = report.stat().st_mtime_ns
    from pipeline.qa_stage import qa_stream

    assert qa_stream(layout.stream(STREAM), layout.qa, PARAMS, work_dir=ws["work"]) == r
    assert report.stat().st_mtime_ns == stamp
    assert qa.read_report(report).tracking_checksum == r.tracking_checksum != ""
    # Without the tracking stream the same stream is judged again (the checksum of what was judged differs).
    plain = qa_stream(layout.stream(STREAM), ws["root"] / "qa-plain",
                      dataclasses.replace(PARAMS, tracking=False), work_dir=ws["work"])
    assert plain.tracking is None and plain.tracking_checksum == "" and "pycolmap, tracking stream" not in plain.vouched_by


# --------------------------------------------------------------- wrong poses


@pytest.mark.parametrize("kind, tracking_says, depth_says", [
    ("blender", "rotation error", "land on the surface"),
    # A planar path's mirror image is the path flipped over (a proper rotation), so centres alone fit; the
    # keyframes' relative motions or orientations do not. A box room is mirror-symmetric, so its depth frames
    # agree under mirrored poses too: here pycolmap alone sees it (tests/test_qa.py: the depth check on real data).
    ("mirror", "tracking stream: keyframe", None),
    ("shuffled", "keyframe ATE", "land on the surface"),
    ("feet", "scale", "land on the surface"),
])
def test_wrong_poses_fail_on_pycolmaps_verdict_and_the_depth_checks(ws, kind, tracking_says, depth_says):
    r = _qa(ws, kind)
    assert not r.passed
    t = r.tracking
    # The path comes from the plan, so the mapping is the true stream's, and it still vouches.
    assert t.could_vouch and t.registered_instants == _qa(ws, "true").tracking.registered_instants
    tracking_reasons = [x for x in r.reasons if x.startswith("tracking stream:")]
    assert _any(tracking_reasons, tracking_says), r.reasons
    assert depth_says is None or _any(r.reasons, depth_says), r.reasons
    assert "pycolmap, tracking stream" in r.vouched_by
    # The tracking verdict alone fails it: with the depth check and the keyframe-only SfM taken away, judge
    # still says why.
    alone = copy.deepcopy(r)
    alone.depth.agreement_median, alone.depth.violation_median = 1.0, 0.0
    alone.depth.bad_frames, alone.depth.outvoted_frames = [], []
    alone.sfm_applicable = False
    assert qa_verdict.judge_depth(alone) == [] and _any(qa_verdict.judge(alone), tracking_says)


def test_a_tracking_stream_that_cannot_vouch_only_warns(ws):
    r = copy.deepcopy(_qa(ws, "shuffled"))
    r.tracking.could_vouch, r.tracking.why_not = False, "incremental mapping registered 3/200 tracking instants"
    assert not _any(qa_verdict.judge(r), "tracking stream:")
    notes = qa_verdict.advise(r)
    assert _any(notes, "cannot vouch") and _any(notes, "tracking stream: keyframe ATE")
    assert "pycolmap, tracking stream" not in qa_verdict.vouched_by(r)
