"""Dataset QA: check with pycolmap that a posed RGB-D stream's poses are right and SLAM-like.

One resumable stage, ``run_qa(stream_dir, out_dir, params)``, thin over pycolmap:

1. SIFT features on the colour frames (one shared PINHOLE camera with the
   stream's known intrinsics) and sequential matching with geometric
   verification, into ``<work>/database.db``.
2. (a) Triangulation with the GIVEN poses (COLMAP stores ``cam_from_world``,
   the inverse of our ``world_from_cam``): mean reprojection error, points,
   track length and, per frame, the fraction of its verified-matched
   keypoints that became 3D points. Wrong poses triangulate few points
   (tracks fail the angle and reprojection tests), whatever the texture; the
   median fraction is the convention check, a frame far below it is
   cross-checked against SfM in (b).
3. (b) Incremental mapping on the same database; the largest model's camera
   centres are aligned to the given ones with a robust Sim3. ATE (RMSE of
   centres, cm), per-frame rotation error after that alignment (a missing
   Blender camera flip keeps the centres but turns every camera by 180
   degrees), RPE between consecutive frames (cm, degrees) and the
   registered fraction. Only centres enter the fit, so on a short, nearly
   planar path the alignment itself is a few degrees off: the rotation
   threshold separates "a few degrees" from "a convention error", it is
   not a precision measure (RPE is).
4. (c) Trackability: verified inlier matches between consecutive frames;
   pairs below ``min_pair_inliers`` (textureless or non-overlapping
   stretches) are flagged and fail the stream.
5. (d) Depth consistency (``aclkit.depth_consistency``, no texture needed):
   every overlapping pair's depths must agree under the given poses (no
   seeing through surfaces), checked both ways; a frame whose own points
   agree with no other frame is named, and so is one that agrees with fewer
   than half of the frames it overlaps (poses moved together agree with each
   other). Consecutive keyframes that
   re-observe little of each other are flagged.

6. (e) Tracking stream (``aclkit.qa_tracking``), where the caller passes one
   (``pipeline.qa_stage`` does for a scene with a mesh): the keyframes are
   mapped together with a rig of cameras rendered at instants along the scan
   path; where the mapper reconstructs the path, the keyframes it registers
   by their own images are Sim3-aligned to their given poses (ATE, rotation,
   RPE, and the scale of the given poses against the metric path).

SfM needs matchable texture and overlap. When fewer than
``sfm_min_frames_fraction`` of the frames have ``sfm_min_matched_keypoints``
verified-matched keypoints, or incremental mapping (which ignores the given
poses) cannot register ``min_registered_fraction`` of the frames (our
synthetic keyframe streams of plain walls and periodic patterns, 60 degrees
apart), SfM on the keyframes cannot vouch for the stream either way: the SfM
verdicts (a)-(c) become warnings, and (d) and, where it reconstructs the path,
(e) decide. Both catch the convention errors (flipped axes, mirrored worlds,
wrong scale, a misplaced frame) on their own. The report's ``vouched_by``
names the checks that decided.

Outputs in ``out_dir`` (``SceneLayout(root).qa`` for a scene): ``report.json``
(every number, the thresholds, pass/fail with reasons, warnings, and the
checksum of the stream it judged) and ``summary.md``, both written
atomically, and ``colmap.log``, COLMAP's own log lines of the run (glog
writes them to file descriptor 2; they are sent there instead of the
terminal, see ``qa_colmap.colmap_output_to``). An existing report is reused
only when it was made by this QA version, with the same thresholds, for a
stream with the same checksum (``stream_checksum``: every byte QA reads);
an edited or re-rendered stream is judged again. A work folder (temporary
unless one is given) holds the database and the SfM model under a
fingerprint of the colour files, intrinsics and settings
(``stream_fingerprint``), so a rerun after a pose fix repeats only
triangulation and alignment. Reruns give the same report: single-threaded
pycolmap with fixed seeds, and no timings in the report.

Frames and units: poses are (4, 4) float64 ``world_from_cam`` (OpenCV
camera axes, metres; ``aclkit.conventions``); errors in centimetres and
degrees; reprojection errors in pixels.

This module runs QA (the work folder, the run, the depth check); the parts
live beside it: ``qa_colmap`` (the pycolmap steps and the Sim3 alignment),
``qa_tracking`` (the tracking stream's path, rig, mapping and numbers; the
renderer is passed in), ``qa_report`` (``report.json``'s classes and
``summary.md``) and ``qa_verdict`` (pass/fail reasons, warnings, which checks
vouched). The ``aclkit qa`` command and the dataset stage are in
``pipeline.qa_stage``, which gives a scene's stream its tracking stream.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import shutil
import tempfile
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from aclkit import depth_consistency, fileio, qa_tracking
from aclkit.conventions import Intrinsics, rotation_error_deg
from aclkit.fileio import FormatError
from aclkit.qa_colmap import (MIN_FRAMES, align_to_given, colmap_output_to, depth_ratios, extract_and_match,
                              map_incrementally, read_matches, relative_errors, triangulate_given)
from aclkit.qa_report import (COLMAP_LOG, MIN_DEPTH_SAMPLES, QA_VERSION, REPORT, SUMMARY, DepthQA, FrameQA,
                              MappingQA, PairQA, QAReport, TrackQA, TriangulationQA, read_report, render_summary,
                              sfm_coverage)
from aclkit.qa_tracking import TrackedFrame, TrackingQA, TrackingStream
from aclkit.qa_verdict import advise, judge, vouched_by
from aclkit.recipe import QAParams, validate_qa
from aclkit.scene_format import SceneLayout, frame_paths, list_frames, read_intrinsics

log = logging.getLogger("aclkit.qa")


# ------------------------------------------------------------------ the stream


def _read_given_poses(stream_dir: Path, names: list[str]) -> dict[str, np.ndarray]:
    """The stream's ``world_from_cam`` poses (4, 4) by colour file name."""
    return {frame_paths(stream_dir, n)["color"].name: fileio.read_pose(frame_paths(stream_dir, n)["pose"])
            for n in names}


def stream_fingerprint(stream_dir: Path | str, names: list[str], intr: Intrinsics, params: QAParams) -> str:
    """SHA-256 of what the feature database depends on: colour bytes, intrinsics, settings.

    Poses are deliberately left out: they only enter triangulation and
    alignment, which are always recomputed. It keys the work folder only;
    a report is keyed by ``stream_checksum``.
    """
    h = hashlib.sha256()
    settings = {"intrinsics": asdict(intr), "max_num_features": params.max_num_features,
                "match_overlap": params.match_overlap, "seed": params.seed,
                "pycolmap": pycolmap.__version__, "qa_version": QA_VERSION}
    h.update(json.dumps(settings, sort_keys=True).encode())
    for n in names:
        color = frame_paths(Path(stream_dir), n)["color"]
        h.update(color.name.encode())
        h.update(fileio.sha256_file(color).encode())
    return h.hexdigest()


def stream_checksum(stream_dir: Path | str, names: list[str]) -> str:
    """SHA-256 over every byte QA reads from the stream: what a report judged.

    The frame names, ``intrinsics.yaml`` and each frame's colour, depth (EXR
    and PNG; QA reads the EXR where there is one, the PNG otherwise) and pose
    files, each by its SHA-256, a missing one marked as missing. Whole
    contents rather than sizes and modification times: a re-rendered frame or
    an edited pose has the same size, and copies keep times (``cp -p``,
    rsync), so only contents are sound; hashing a stream costs well under a
    second against the minutes QA takes.
    """
    stream_dir = Path(stream_dir)
    h = hashlib.sha256()
    files = [stream_dir / "intrinsics.yaml"] + [p for n in names for p in frame_paths(stream_dir, n).values()]
    for path in files:
        h.update(f"{path.name}\0{fileio.sha256_file(path) if path.is_file() else 'missing'}\n".encode())
    return h.hexdigest()


# ---------------------------------------------------------------------- stage


# What a QA work folder holds; only these are ever deleted from it (a --work folder may hold other files).
_WORK_ENTRIES = ("fingerprint.txt", "database.db", "database.db-wal", "database.db-shm",
                 "sfm.txt", "sfm.json", "sfm", "triangulated", "tracking")


def _prepare_work(work: Path, fingerprint: str) -> bool:
    """Make ``work`` ready for a database of ``fingerprint``; True if the existing one can be reused."""
    stamp = work / "fingerprint.txt"
    if stamp.is_file() and stamp.read_text().strip() == fingerprint and (work / "database.db").is_file():
        return True
    # Made from other images or settings, or left by an interrupted run: start afresh.
    for name in _WORK_ENTRIES:
        path = work / name
        if path.is_dir():
            shutil.rmtree(path)
        else:
            path.unlink(missing_ok=True)
    work.mkdir(parents=True, exist_ok=True)
    return False


def _mapping_fingerprint(fingerprint: str, params: QAParams) -> str:
    """The SfM model depends on the database and on the mapper's settings."""
    settings = {"database": fingerprint, "init_min_tri_angle_deg": params.init_min_tri_angle_deg,
                "seed": params.seed}
    return hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()


def run_qa(stream_dir: Path | str, out_dir: Path | str, params: QAParams | None = None,
           overwrite: bool = False, work_dir: Path | str | None = None,
           tracking: TrackingStream | None = None) -> QAReport:
    """Validate a stream folder's poses with pycolmap; write ``report.json`` and ``summary.md`` to ``out_dir``.

    Skips and returns the existing report unless ``overwrite``, or unless it
    was made with other thresholds, by another QA version or for a stream
    with another ``stream_checksum`` (frames, poses or intrinsics edited or
    re-rendered since). COLMAP's log goes to ``out_dir/colmap.log``, not the
    terminal. ``work_dir`` keeps
    the database and SfM model, reused while the colour frames, intrinsics
    and settings are unchanged; by default a temporary folder is used and
    removed, so a scene's ``qa/`` slot holds only the two report files and
    the log. ``tracking`` (ignored when ``params.tracking`` is off) adds
    check (e); its ``checksum`` keys the report too, so the path or mesh
    changed since is judged again.
    Raises FormatError for a missing or malformed stream (including poses
    that are not rigid, e.g. a world axis flipped without fixing the
    rotation) and ValueError for fewer than ``MIN_FRAMES`` frames. A stream
    that fails the thresholds is not an error: the report says
    ``passed: false`` with the reasons.
    """
    stream_dir, out_dir = Path(stream_dir), Path(out_dir)
    params = validate_qa(params if params is not None else QAParams(), "QAParams")
    report_path = out_dir / REPORT
    names = list_frames(stream_dir)
    checksum = stream_checksum(stream_dir, names)  # before anything is read: a later edit makes it stale
    tracking = tracking if params.tracking else None
    if tracking is not None and len(tracking.keyframe_instants) != len(names):
        raise ValueError(f"{stream_dir}: the tracking stream places {len(tracking.keyframe_instants)} keyframes, "
                         f"the stream has {len(names)} frames")
    tracking_checksum = "" if tracking is None else tracking.checksum
    if report_path.is_file() and not overwrite:
        try:
            old = read_report(report_path)
        except FormatError as e:
            log.info("recomputing QA: %s", e)
        else:
            stale = [why for why, differs in [("QA version", old.qa_version != QA_VERSION),
                                              ("thresholds", old.thresholds != params),
                                              ("stream", old.stream_checksum != checksum),
                                              ("tracking stream", old.tracking_checksum != tracking_checksum)]
                     if differs]
            if not stale:
                log.info("QA report exists, skipping: %s", report_path)
                return old
            log.info("recomputing QA: the report in %s was made for another %s", out_dir, " and ".join(stale))
    if work_dir is not None:
        return _run_qa(stream_dir, out_dir, params, Path(work_dir), names, checksum, tracking)
    with tempfile.TemporaryDirectory(prefix="aclkit-qa-") as tmp:
        return _run_qa(stream_dir, out_dir, params, Path(tmp) / "work", names, checksum, tracking)


def _run_tracking(work: Path, keyframe_db: Path, keyframe_fingerprint: str, stream_dir: Path,
                  image_names: list[str], given: dict[str, np.ndarray], tracking: TrackingStream,
                  params: QAParams) -> tuple[TrackingQA, dict[str, TrackedFrame]]:
    """(e): render the rig, map it with the keyframes (cached under a fingerprint in ``work/tracking``), judge."""
    folder = work / "tracking"
    fingerprint = qa_tracking.tracking_fingerprint(keyframe_fingerprint, tracking, params)
    stamp = folder / "fingerprint.txt"
    if stamp.is_file() and stamp.read_text().strip() == fingerprint:
        best = folder / "sfm" / "best"
        rec = pycolmap.Reconstruction(best) if best.is_dir() else None
        num_models = int(fileio.read_json(folder / "sfm.json")["num_models"])
        log.info("reusing the tracking stream's model in %s", folder)
    else:
        shutil.rmtree(folder, ignore_errors=True)
        folder.mkdir(parents=True)
        t0 = time.perf_counter()
        images = folder / "images"
        qa_tracking.build_database(keyframe_db, folder / "database.db", images, stream_dir, image_names, tracking,
                                   params)
        rec, num_models = qa_tracking.map_tracking(folder / "database.db", images, folder / "sfm" / "models", params)
        if rec is not None:
            (folder / "sfm" / "best").mkdir(parents=True)
            rec.write(folder / "sfm" / "best")
        shutil.rmtree(images)  # the model is what a rerun reuses; the rendered frames are ~1 MB a second of path
        fileio.write_json(folder / "sfm.json", {"num_models": num_models})
        fileio.write_text(stamp, fingerprint + "\n")  # last: an interrupted run leaves no stamp
        log.info("tracking stream: %d instants x %d cameras rendered and mapped in %.1f s", len(tracking.instants),
                 params.tracking_cameras, time.perf_counter() - t0)
    return qa_tracking.tracking_qa(rec, num_models, tracking, given, image_names, params)


def _run_qa(stream_dir: Path, out_dir: Path, params: QAParams, work: Path, names: list[str],
            checksum: str, tracking: TrackingStream | None) -> QAReport:
    """``run_qa`` after the skip check, with the work folder decided."""
    report_path = out_dir / REPORT
    t0 = time.perf_counter()
    if len(names) < MIN_FRAMES:
        raise ValueError(f"{stream_dir}: {len(names)} frame(s); QA needs at least {MIN_FRAMES}")
    intr = read_intrinsics(stream_dir / "intrinsics.yaml")
    for n in names:
        if not frame_paths(stream_dir, n)["color"].is_file():
            raise FormatError(frame_paths(stream_dir, n)["color"], "colour frame not found")
    given = _read_given_poses(stream_dir, names)
    image_names = [frame_paths(stream_dir, n)["color"].name for n in names]

    # COLMAP logs hundreds of lines a stream straight to file descriptor 2: into the log beside the report.
    log_path = out_dir / COLMAP_LOG
    fileio.write_text(log_path, f"# COLMAP's log of the QA of {stream_dir} (pycolmap {pycolmap.__version__})\n")
    with colmap_output_to(log_path):
        database = work / "database.db"
        fingerprint = stream_fingerprint(stream_dir, names, intr, params)
        if _prepare_work(work, fingerprint):
            log.info("reusing features and matches in %s", database)
        else:
            log.info("extracting and matching features of %d frames", len(names))
            extract_and_match(database, stream_dir, image_names, intr, params)
            fileio.write_text(work / "fingerprint.txt", fingerprint + "\n")
        ids, keypoints, matched, pair_inliers = read_matches(database)
        if sorted(ids) != sorted(image_names):
            raise FormatError(database, "database images differ from the stream's colour frames")

        # (a) triangulation with the given poses
        tri = triangulate_given(database, stream_dir, given, work / "triangulated", params)
        triangulated = {tri.images[i].name: tri.images[i].num_points3D for i in tri.reg_image_ids()}
        fractions = {n: (triangulated.get(n, 0) / matched[n] if matched[n] else 0.0) for n in image_names}
        ratios = depth_ratios(tri, stream_dir, intr)
        tri_qa = TriangulationQA(
            num_points3d=tri.num_points3D(),
            mean_reprojection_error_px=float(tri.compute_mean_reprojection_error()) if tri.num_points3D() else None,
            mean_track_length=float(tri.compute_mean_track_length()) if tri.num_points3D() else 0.0,
            median_triangulated_fraction=float(np.median(list(fractions.values()))),
            frames_with_observations_fraction=sum(triangulated.get(n, 0) > 0 for n in image_names) / len(image_names),
            depth_samples=len(ratios),
            depth_ratio_median=float(np.median(ratios)) if len(ratios) >= MIN_DEPTH_SAMPLES else None,
            depth_within_10pct_fraction=(float(np.mean(np.abs(ratios - 1.0) <= 0.1))
                                         if len(ratios) >= MIN_DEPTH_SAMPLES else None),
        )

        # (b) incremental mapping, cached with the database: it does not depend on the given poses
        sfm_dir = work / "sfm"
        sfm_stamp = work / "sfm.txt"
        sfm_fingerprint = _mapping_fingerprint(fingerprint, params)
        if sfm_stamp.is_file() and sfm_stamp.read_text().strip() == sfm_fingerprint:
            rec = pycolmap.Reconstruction(sfm_dir / "best") if (sfm_dir / "best").is_dir() else None
            num_models = int(fileio.read_json(work / "sfm.json")["num_models"])
            log.info("reusing the SfM model in %s", sfm_dir)
        else:
            shutil.rmtree(sfm_dir, ignore_errors=True)
            rec, num_models = map_incrementally(database, stream_dir, sfm_dir / "models", params)
            if rec is not None:
                (sfm_dir / "best").mkdir(parents=True)
                rec.write(sfm_dir / "best")
            fileio.write_json(work / "sfm.json", {"num_models": num_models})
            fileio.write_text(sfm_stamp, sfm_fingerprint + "\n")
        sim, aligned, inliers = (None, {}, set()) if rec is None else align_to_given(rec, given, params)
        registered = set() if rec is None else {rec.images[i].name for i in rec.reg_image_ids()}

        # (e) the mapping with the tracking stream
        tracking_qa, tracked = None, {}
        if tracking is not None:
            tracking_qa, tracked = _run_tracking(work, database, fingerprint, stream_dir, image_names, given,
                                                 tracking, params)
    pos_err = {n: 100.0 * float(np.linalg.norm(p[:3, 3] - given[n][:3, 3])) for n, p in aligned.items()}
    rot_err = {n: rotation_error_deg(p[:3, :3], given[n][:3, :3]) for n, p in aligned.items()}
    rpe = [relative_errors([given[a], given[b]], [aligned[a], aligned[b]])
           for a, b in zip(image_names, image_names[1:]) if a in aligned and b in aligned]
    map_qa = MappingQA(
        num_models=num_models,
        registered=len(registered),
        registered_fraction=len(registered) / len(image_names),
        sim3_inliers=len(inliers),
        sim3_scale=None if sim is None else float(sim.scale),
        ate_cm=float(math.sqrt(np.mean(np.square(list(pos_err.values()))))) if pos_err else None,
        max_position_error_cm=max(pos_err.values()) if pos_err else None,
        median_rotation_error_deg=float(np.median(list(rot_err.values()))) if rot_err else None,
        max_rotation_error_deg=max(rot_err.values()) if rot_err else None,
        rpe_translation_cm=float(np.mean([r[0] for r in rpe])) if rpe else None,
        rpe_rotation_deg=float(np.mean([r[1] for r in rpe])) if rpe else None,
        rpe_pairs=len(rpe),
        sfm_mean_reprojection_error_px=(float(rec.compute_mean_reprojection_error())
                                        if rec is not None and rec.num_points3D() else None),
    )

    # (c) trackability of consecutive frames
    pairs = []
    for a, b in zip(image_names, image_names[1:]):
        key = (min(ids[a], ids[b]), max(ids[a], ids[b]))
        pairs.append(PairQA(a.removesuffix(".color.png"), b.removesuffix(".color.png"), pair_inliers.get(key, 0)))
    track_qa = TrackQA(
        min_pair_inliers=params.min_pair_inliers,
        median_pair_inliers=float(np.median([p.inliers for p in pairs])),
        weak_pairs=[p for p in pairs if p.inliers < params.min_pair_inliers],
    )

    depth_qa, own, support = check_depth(stream_dir, names, {n: given[img] for n, img in zip(names, image_names)},
                                         intr, params)

    frames = [FrameQA(name=n, keypoints=keypoints[img], matched_keypoints=matched[img],
                      triangulated=triangulated.get(img, 0), triangulated_fraction=fractions[img],
                      registered=img in registered, position_error_cm=pos_err.get(img),
                      rotation_error_deg=rot_err.get(img), sim3_inlier=img in inliers,
                      depth_agreement=own[n], depth_support=support[n],
                      tracked=tracked[img].registered if tracked else None,
                      tracked_position_error_cm=tracked[img].position_error_cm if tracked else None,
                      tracked_rotation_error_deg=tracked[img].rotation_error_deg if tracked else None)
              for n, img in zip(names, image_names)]
    report = QAReport(stream=stream_dir.name, num_frames=len(names), passed=False, reasons=[], warnings=[],
                      thresholds=params, intrinsics=asdict(intr), triangulation=tri_qa, mapping=map_qa,
                      trackability=track_qa, depth=depth_qa, sfm_applicable=False, pairs=pairs, frames=frames,
                      stream_checksum=checksum, colmap_log=COLMAP_LOG, tracking=tracking_qa,
                      tracking_checksum="" if tracking is None else tracking.checksum)
    report.sfm_applicable = (sfm_coverage(report) >= params.sfm_min_frames_fraction
                             and map_qa.registered_fraction >= params.min_registered_fraction)
    report.reasons = judge(report)
    report.warnings = advise(report)
    report.vouched_by = vouched_by(report)
    report.passed = not report.reasons
    # Round-trip through JSON so the returned report equals what a later run reads back.
    fileio.write_json(report_path, report.to_dict())
    fileio.write_text(out_dir / SUMMARY, render_summary(report))
    log.info("QA %s: %s in %.1f s%s", stream_dir, "passed" if report.passed else "FAILED",
             time.perf_counter() - t0, "" if report.passed else " - " + "; ".join(report.reasons))
    return read_report(report_path)


def check_depth(stream_dir: Path, names: list[str], given: dict[str, np.ndarray], intr: Intrinsics,
                params: QAParams) -> tuple[DepthQA, dict[str, float | None], dict[str, float | None]]:
    """(d): every overlapping pair's depths under the given poses; also each frame's own agreement and support.

    A frame is wrong when its own points agree with no frame, or when it
    agrees with fewer than half of the frames it overlaps
    (``depth_consistency.inconsistent_frames``: frames moved together agree
    with each other, so "agrees with some frame" cannot vouch for them).
    """
    from aclkit.fileio import read_depth_exr, read_depth_png

    depths = {}
    for n in names:
        p = frame_paths(stream_dir, n)
        depths[n] = read_depth_exr(p["depth_exr"]) if p["depth_exr"].is_file() else read_depth_png(p["depth_png"])
    kw = dict(stride=params.depth_stride, tolerance_m=params.depth_tolerance_m,
              tolerance_rel=params.depth_tolerance_rel)
    checked = depth_consistency.check_stream(names, given, depths, intr, max_pair_distance_m=params.depth_max_pair_distance_m,
                                             min_projected=params.depth_min_projected, **kw)
    own = depth_consistency.own_agreement(names, checked)  # a frame's own points must agree with some frame
    alone = {n for n in names if own[n] is not None and own[n] < params.min_frame_depth_agreement}
    bad, support = depth_consistency.inconsistent_frames(names, checked, params.min_frame_depth_agreement)
    consecutive = depth_consistency.consecutive_overlap(names, given, depths, intr, **kw)
    viol = np.array([pr.violation for pr in checked])
    depth_qa = DepthQA(
        pairs_checked=len(checked),
        violation_median=float(np.median(viol)) if len(viol) else None,
        violation_p90=float(np.percentile(viol, 90)) if len(viol) else None,
        agreement_median=float(np.median([pr.agreement for pr in checked])) if checked else None,
        overlap_median=float(np.median([pr.overlap for pr in checked])) if checked else None,
        bad_frames=bad, unchecked_frames=[n for n in names if n not in bad and support[n] is None],
        consecutive_overlap=[round(c, 4) for c in consecutive],
        low_overlap_pairs=[PairQA(a, b, 0) for (a, b), c in zip(zip(names, names[1:]), consecutive)
                           if c < params.min_consecutive_overlap],
        outvoted_frames=[n for n in bad if n not in alone])
    return depth_qa, own, support


# ----------------------------------------------------------------- command line


def default_out_dir(stream_dir: Path | str) -> Path:
    """Report folder for a stream: the scene's ``qa/`` slot for ``<scene>/basis/<name>``, else ``<stream>/qa``."""
    stream_dir = Path(stream_dir)
    if stream_dir.parent.name == "basis":
        return SceneLayout(stream_dir.parent.parent).qa
    return stream_dir / "qa"
