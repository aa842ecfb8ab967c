"""Dataset QA with pycolmap on real 7-Scenes frames: true poses pass, wrong conventions fail.

The test stream is 26 real redkitchen frames (frame-000040 .. frame-000240,
every 8th, full 640x480, fx = fy = 585) imported with ``import_7scenes``.
Every 8th frame keeps consecutive frames overlapping (<= 9 cm, <= 6 deg apart)
while the whole path (about 70 cm, 20 deg) gives the mapper a usable baseline.

The wrong-convention streams are copies with rewritten pose files and the
same colour bytes, so they share one work folder: features, matches and the
SfM model are computed once (the fingerprint covers colours, intrinsics and
settings, not poses) and each copy repeats only triangulation and alignment.
"""

from __future__ import annotations

import argparse
import copy
import json
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from aclkit import fileio
from aclkit import qa, qa_verdict
from aclkit.conventions import BLENDER_FROM_OPENCV
from aclkit.exchange import import_7scenes
from aclkit.fileio import FormatError
from aclkit.recipe import QAParams, load_recipe
from aclkit.scene_format import frame_paths, list_frames, read_intrinsics

FRAMES = [f"frame-{i:06d}" for i in range(40, 241, 8)]
MIRROR_Y = np.diag([1.0, -1.0, 1.0, 1.0])  # flips the world (and camera) y axis


def _copy_with_poses(src: Path, dst: Path, transform) -> Path:
    """Copy a stream folder, replacing its list of poses by ``transform(poses)``."""
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("qa"))
    names = list_frames(dst)
    poses = transform([fileio.read_pose(frame_paths(dst, n)["pose"]) for n in names])
    for n, p in zip(names, poses):
        fileio.write_pose(frame_paths(dst, n)["pose"], p)
    return dst


def _replace_middle(poses: list[np.ndarray]) -> list[np.ndarray]:
    out = list(poses)
    out[len(out) // 2] = poses[0].copy()
    return out


WRONG = {
    # Blender camera axes (y up, looking down -z) used as OpenCV ones: centres right, cameras turned 180 deg.
    "blender": lambda ps: [p @ BLENDER_FROM_OPENCV for p in ps],
    # One world axis flipped, handled consistently (p -> F p F keeps rotations proper): a mirrored world.
    "mirror": lambda ps: [MIRROR_Y @ p @ MIRROR_Y for p in ps],
    # Poses assigned to the wrong frames.
    "shuffled": lambda ps: [ps[i] for i in np.random.default_rng(7).permutation(len(ps))],
    # One frame carries another frame's pose (70 cm away).
    "replaced": _replace_middle,
    # Positions in feet, depth in metres: every scale-free check still passes.
    "feet": lambda ps: [np.block([[p[:3, :3], p[:3, 3:] / 0.3048], [p[3:]]]) for p in ps],
}


@pytest.fixture(scope="module")
def workspace(tmp_path_factory, seven_scenes) -> dict:
    root = tmp_path_factory.mktemp("qa")
    stream = root / "stream"
    import_7scenes(seven_scenes, stream, FRAMES)
    return {"root": root, "stream": stream, "work": root / "work", "reports": {}, "wall_s": {}}


def _qa(ws: dict, kind: str):
    """The report of the true stream (``kind == 'true'``) or of a wrong-convention copy, once per module."""
    if kind not in ws["reports"]:
        stream = ws["stream"] if kind == "true" else _copy_with_poses(ws["stream"], ws["root"] / kind, WRONG[kind])
        t0 = time.perf_counter()
        ws["reports"][kind] = qa.run_qa(stream, ws["root"] / f"qa-{kind}", QAParams(), work_dir=ws["work"])
        ws["wall_s"][kind] = time.perf_counter() - t0
        print(f"\nQA {kind}: {ws['wall_s'][kind]:.1f} s")
    return ws["reports"][kind]


def _any(reasons: list[str], text: str) -> bool:
    return any(text in r for r in reasons)


# ----------------------------------------------------------------- true poses


def test_true_poses_pass_with_tight_numbers(workspace):
    r = _qa(workspace, "true")
    assert r.passed and r.reasons == [] and r.warnings == [], (r.reasons, r.warnings)
    assert r.num_frames == len(FRAMES) and [f.name for f in r.frames] == FRAMES
    # Real video: pycolmap on the frames alone vouches (no scene mesh, so no tracking stream).
    assert r.vouched_by == ["depth consistency", "pycolmap, keyframes"] and r.tracking is None
    t, m, k = r.triangulation, r.mapping, r.trackability
    assert t.mean_reprojection_error_px < 2.0 and t.num_points3d > 1000
    assert t.median_triangulated_fraction > 0.2 and t.frames_with_observations_fraction == 1.0
    assert m.registered_fraction == 1.0 and m.sim3_inliers == len(FRAMES)
    assert m.ate_cm < 5.0 and m.max_position_error_cm < 10.0
    assert m.max_rotation_error_deg < 15.0
    assert m.rpe_translation_cm < 3.0 and m.rpe_rotation_deg < 3.0 and m.rpe_pairs == len(FRAMES) - 1
    assert k.weak_pairs == [] and len(r.pairs) == len(FRAMES) - 1 and k.median_pair_inliers > 100
    # The aligned SfM scale is metres per SfM unit: positive and finite.
    assert m.sim3_scale is not None and 0 < m.sim3_scale < np.inf


def test_report_files_are_written_and_read_back(workspace):
    r = _qa(workspace, "true")
    out = workspace["root"] / "qa-true"
    data = json.loads((out / qa.REPORT).read_text())
    assert data["passed"] is True and data["thresholds"] == QAParams().__dict__
    assert data["qa_version"] == qa.QA_VERSION and len(data["frames"]) == len(FRAMES)
    assert qa.read_report(out / qa.REPORT) == r
    summary = (out / qa.SUMMARY).read_text()
    assert "**PASSED**" in summary and "| ATE (cm) |" in summary and f"{r.mapping.ate_cm:.2f}" in summary
    assert not list(out.glob(".*tmp*")), "atomic writes left temporary files"


def test_existing_report_is_skipped_and_rerun_is_identical(workspace):
    r = _qa(workspace, "true")
    out = workspace["root"] / "qa-true"
    stamp = (out / qa.REPORT).stat().st_mtime_ns
    assert qa.run_qa(workspace["stream"], out, QAParams(), work_dir=workspace["work"]) == r
    assert (out / qa.REPORT).stat().st_mtime_ns == stamp  # skipped, not rewritten
    # Force the incremental mapping to run again: seeds and single threads make it reproduce the report.
    (workspace["work"] / "sfm.txt").unlink()
    again = workspace["root"] / "qa-true-again"
    r2 = qa.run_qa(workspace["stream"], again, QAParams(), work_dir=workspace["work"])
    assert (again / qa.REPORT).read_bytes() == (out / qa.REPORT).read_bytes()
    assert r2 == r


def test_changed_thresholds_recompute_the_report(workspace):
    _qa(workspace, "true")
    out = workspace["root"] / "qa-strict"
    shutil.copytree(workspace["root"] / "qa-true", out)  # a report made with the default thresholds
    strict = QAParams(max_ate_cm=0.5)
    r = qa.run_qa(workspace["stream"], out, strict, work_dir=workspace["work"])
    assert not r.passed and _any(r.reasons, "ATE") and r.thresholds == strict
    assert r.mapping.ate_cm == _qa(workspace, "true").mapping.ate_cm


# ---------------------------------------------------------------- wrong poses


def test_blender_camera_convention_fails_on_rotation_and_triangulation(workspace):
    r, true = _qa(workspace, "blender"), _qa(workspace, "true")
    assert not r.passed and "pycolmap, keyframes" in r.vouched_by  # pycolmap's verdict counts, and fails
    # Centres are untouched, so ATE agrees with the true stream's; every camera is turned about 180 deg.
    assert r.mapping.ate_cm == pytest.approx(true.mapping.ate_cm, abs=0.01)
    assert r.mapping.median_rotation_error_deg > 150.0
    assert _any(r.reasons, "rotation error > 20.0 deg") and _any(r.reasons, "axis convention")
    assert r.triangulation.median_triangulated_fraction < 0.05
    assert _any(r.reasons, "wrong pose convention")


def test_mirrored_world_axis_fails(workspace):
    r = _qa(workspace, "mirror")
    assert not r.passed and "pycolmap, keyframes" in r.vouched_by
    assert r.triangulation.median_triangulated_fraction < 0.05 and _any(r.reasons, "wrong pose convention")
    assert r.mapping.median_rotation_error_deg > 45.0 and _any(r.reasons, "rotation error")


def test_shuffled_poses_fail(workspace):
    r = _qa(workspace, "shuffled")
    assert not r.passed and "pycolmap, keyframes" in r.vouched_by
    assert r.mapping.ate_cm > 20.0 and _any(r.reasons, "ATE")
    assert r.mapping.rpe_translation_cm > 10.0 and _any(r.reasons, "RPE translation")
    assert r.triangulation.median_triangulated_fraction < 0.05


def test_one_replaced_pose_fails_naming_that_frame(workspace):
    r = _qa(workspace, "replaced")
    bad = FRAMES[len(FRAMES) // 2]
    assert not r.passed
    far = [f.name for f in r.frames if (f.position_error_cm or 0.0) > QAParams().max_frame_position_error_cm]
    assert far == [bad]
    assert _any(r.reasons, f"centre error > 25.0 cm after alignment: {bad}")
    assert not next(f for f in r.frames if f.name == bad).sim3_inlier  # the robust fit ignored it
    # Its given pose triangulates nothing; SfM registered it, so that is a warning beside the failure.
    low = [f.name for f in r.frames if f.triangulated_fraction < QAParams().min_frame_triangulated_fraction]
    assert low == [bad] and _any(r.warnings, "but SfM registers them") and bad in r.warnings[-1]
    # The texture-free depth check names the same frame on its own.
    assert r.depth.bad_frames == [bad] and _any(r.reasons, f"agrees with no overlapping frame")
    # Everything else about the stream is still fine.
    assert r.mapping.registered_fraction == 1.0 and r.trackability.weak_pairs == []


SHIFT_72CM = np.array([0.6, -0.4, 0.0])  # 72 cm


@pytest.mark.parametrize("moved", [FRAMES[13:14], FRAMES[12:14], FRAMES[12:15]], ids=["one", "two", "three"])
def test_poses_moved_72cm_fail_naming_each_moved_frame(workspace, moved):
    """Frames moved together agree with each other in depth (frame-000144 best, between the other two): the
    depth check must still name each of them, as it decides alone where SfM cannot vouch (our keyframes)."""
    kind = f"moved-{len(moved)}"

    def shift(poses: list[np.ndarray]) -> list[np.ndarray]:
        out = [p.copy() for p in poses]
        for i in (FRAMES.index(n) for n in moved):
            out[i][:3, 3] += SHIFT_72CM
        return out

    stream = _copy_with_poses(workspace["stream"], workspace["root"] / kind, shift)
    r = qa.run_qa(stream, workspace["root"] / f"qa-{kind}", QAParams(), work_dir=workspace["work"])
    assert not r.passed
    assert r.depth.bad_frames == moved, r.depth.bad_frames  # each moved frame, and no other
    depth_reasons = [x for x in r.reasons if "depth agrees" in x]
    for name in moved:
        assert any(name in x for x in depth_reasons), (name, r.reasons)
    assert all(f.depth_support == 0.0 for f in r.frames if f.name in moved)
    assert all(f.depth_support == 1.0 for f in r.frames if f.name not in moved)
    # Where SfM cannot vouch for a stream, the depth verdict alone names them.
    alone = copy.deepcopy(r)
    alone.sfm_applicable = False
    for name in moved:
        assert _any(qa_verdict.judge(alone), name), (name, qa_verdict.judge(alone))


def test_a_frame_that_triangulates_nothing_fails_only_if_sfm_cannot_vouch_for_it(workspace):
    r = copy.deepcopy(_qa(workspace, "true"))
    f = r.frames[3]
    f.triangulated_fraction = 0.0
    assert qa_verdict.judge(r) == [] and len(qa_verdict.advise(r)) == 1 and f.name in qa_verdict.advise(r)[0]
    f.registered, f.position_error_cm, f.rotation_error_deg = False, None, None
    reasons = qa_verdict.judge(r)
    assert len(reasons) == 1 and "not in the SfM model" in reasons[0] and f.name in reasons[0]
    assert qa_verdict.advise(r) == []


def test_poses_in_other_units_than_depth_fail_on_the_depth_ratio(workspace):
    r, true = _qa(workspace, "feet"), _qa(workspace, "true")
    assert "pycolmap, keyframes" in r.vouched_by
    # 7-Scenes' true ratio is about 1.13: colour is not registered to depth and its focal length is not 585 px.
    assert abs(true.triangulation.depth_ratio_median - 1.0) < 0.2 and true.triangulation.depth_samples > 1000
    assert r.triangulation.depth_ratio_median == pytest.approx(true.triangulation.depth_ratio_median / 0.3048, rel=0.05)
    assert not r.passed and _any(r.reasons, "x the measured depth"), r.reasons
    # Depth needs no texture to see the same error: the frames' surfaces no longer meet.
    assert _any(r.reasons, "land on the surface") and true.depth.agreement_median > 0.85


# --------------------------------------------------------------- trackability


def test_textureless_stretch_is_flagged(workspace, tmp_path):
    stream = tmp_path / "grey"
    stream.mkdir()
    names = FRAMES[:8]
    shutil.copy(workspace["stream"] / "intrinsics.yaml", stream)
    for n in names:
        for p in frame_paths(workspace["stream"], n).values():
            shutil.copy(p, stream)
    intr = read_intrinsics(stream / "intrinsics.yaml")
    for n in names[3:5]:  # two plain grey frames: no keypoints, so no verified matches
        fileio.write_color_png(frame_paths(stream, n)["color"], np.full((intr.height, intr.width, 3), 128, np.uint8))
    r = qa.run_qa(stream, tmp_path / "qa", QAParams())
    assert [(p.a, p.b) for p in r.trackability.weak_pairs] == list(zip(names[2:5], names[3:6]))
    assert all(p.inliers == 0 for p in r.trackability.weak_pairs)
    # SfM cannot reconstruct across the grey frames, so it cannot vouch for the stream: the stretch is
    # flagged, and the poses (which are right) are judged by depth.
    assert not r.sfm_applicable and r.passed, r.reasons
    assert _any(r.warnings, "textureless") and _any(r.warnings, f"{names[2]}->{names[3]} (0)")
    assert {f.name for f in r.frames if f.keypoints == 0} == set(names[3:5])


# ------------------------------------------------------------- inputs and CLI


def test_fingerprint_follows_colours_and_settings_not_poses(workspace, tmp_path):
    stream = workspace["stream"]
    names, intr = list_frames(stream), read_intrinsics(stream / "intrinsics.yaml")
    base = qa.stream_fingerprint(stream, names, intr, QAParams())
    assert qa.stream_fingerprint(stream, names, intr, QAParams(max_ate_cm=1.0)) == base  # thresholds only
    assert qa.stream_fingerprint(stream, names, intr, QAParams(max_num_features=1000)) != base
    assert qa.stream_fingerprint(stream, names[1:], intr, QAParams()) != base
    copy = _copy_with_poses(stream, tmp_path / "copy", WRONG["blender"])
    assert qa.stream_fingerprint(copy, names, intr, QAParams()) == base
    fileio.write_color_png(frame_paths(copy, names[0])["color"], np.zeros((intr.height, intr.width, 3), np.uint8))
    assert qa.stream_fingerprint(copy, names, intr, QAParams()) != base


def test_stale_work_folder_is_cleared_but_foreign_files_are_kept(tmp_path):
    work = tmp_path / "work"
    (work / "sfm").mkdir(parents=True)
    (work / "database.db").write_bytes(b"stale")
    (work / "fingerprint.txt").write_text("old\n")
    (work / "notes.txt").write_text("mine")
    assert not qa._prepare_work(work, "new")
    assert sorted(p.name for p in work.iterdir()) == ["notes.txt"]
    (work / "database.db").write_bytes(b"fresh")
    (work / "fingerprint.txt").write_text("new\n")
    assert qa._prepare_work(work, "new") and (work / "database.db").read_bytes() == b"fresh"


def test_bad_streams_are_rejected(tmp_path, workspace):
    with pytest.raises(FormatError, match="stream folder not found"):
        qa.run_qa(tmp_path / "missing", tmp_path / "qa")
    few = tmp_path / "few"
    few.mkdir()
    shutil.copy(workspace["stream"] / "intrinsics.yaml", few)
    for n in FRAMES[:2]:
        for p in frame_paths(workspace["stream"], n).values():
            shutil.copy(p, few)
    with pytest.raises(ValueError, match="2 frame"):
        qa.run_qa(few, tmp_path / "qa")
    with pytest.raises(FormatError, match="qa.max_ate_cm"):
        qa.run_qa(few, tmp_path / "qa", QAParams(max_ate_cm=-1.0))


def test_world_axis_flipped_without_fixing_rotation_is_rejected(tmp_path, workspace):
    """Negating one world axis of the whole matrix makes det R = -1: the pose reader refuses it."""
    stream = tmp_path / "flipped"
    stream.mkdir()
    shutil.copy(workspace["stream"] / "intrinsics.yaml", stream)
    for n in FRAMES[:3]:
        for p in frame_paths(workspace["stream"], n).values():
            shutil.copy(p, stream)
    bad = frame_paths(stream, FRAMES[1])["pose"]
    bad.write_text(fileio.format_matrix(MIRROR_Y @ fileio.read_pose(bad)))
    with pytest.raises(FormatError, match="not rigid") as err:
        qa.run_qa(stream, tmp_path / "qa")
    assert err.value.path == bad


def test_default_report_folder_is_the_scenes_qa_slot(tmp_path):
    assert qa.default_out_dir(tmp_path / "scene" / "basis" / "seq-50cm-60deg") == tmp_path / "scene" / "qa"
    assert qa.default_out_dir(tmp_path / "stream") == tmp_path / "stream" / "qa"


def test_recipe_qa_section_is_typed_and_range_checked(tmp_path):
    p = tmp_path / "r.yaml"
    p.write_text(yaml.safe_dump({"name": "x", "qa": {"max_ate_cm": 3.0, "min_pair_inliers": 80}}))
    r = load_recipe(p)
    assert r.qa.max_ate_cm == 3.0 and r.qa.min_pair_inliers == 80 and r.qa.seed == QAParams().seed
    for bad, message in [({"min_registered_fraction": 1.5}, "qa.min_registered_fraction"),
                         ({"max_rotation_error_deg": 0}, "qa.max_rotation_error_deg"),
                         ({"max_ate": 3.0}, r"unknown key\(s\) \['qa.max_ate'\]")]:
        p.write_text(yaml.safe_dump({"name": "x", "qa": bad}))
        with pytest.raises(FormatError, match=message):
            load_recipe(p)


def test_cli_subcommand_reports_and_sets_the_exit_status(workspace, capsys):
    _qa(workspace, "true")
    _qa(workspace, "blender")
    from pipeline.qa_stage import add_parser

    parser = argparse.ArgumentParser(prog="aclkit")
    add_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["qa", str(workspace["stream"]), "--out", str(workspace["root"] / "qa-true")])
    assert args.func(args) == 0  # the existing report is reused
    assert "**PASSED**" in capsys.readouterr().out
    args = parser.parse_args(["qa", str(workspace["root"] / "blender"), "--out", str(workspace["root"] / "qa-blender")])
    assert args.func(args) == 1
    assert "**FAILED**" in capsys.readouterr().out
