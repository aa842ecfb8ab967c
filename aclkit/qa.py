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
   agree with no other frame is named. Consecutive keyframes that
   re-observe little of each other are flagged.

SfM needs matchable texture and overlap. When fewer than
``sfm_min_frames_fraction`` of the frames have ``sfm_min_matched_keypoints``
verified-matched keypoints, or incremental mapping (which ignores the given
poses) cannot register ``min_registered_fraction`` of the frames (our
synthetic keyframe streams of plain walls and periodic patterns, 60 degrees
apart), SfM cannot vouch for the stream either way: the SfM verdicts (a)-(c)
become warnings and (d) decides. It catches the same convention errors
(flipped axes, mirrored worlds, wrong scale, a misplaced frame).

Outputs in ``out_dir`` (``SceneLayout(root).qa`` for a scene): ``report.json``
(every number, the thresholds, pass/fail with reasons, warnings) and
``summary.md``, both written atomically. A work folder (temporary unless one
is given) holds the database and the SfM model under a fingerprint of the
colour files, intrinsics and settings, so a rerun after a pose fix repeats
only triangulation and alignment. Reruns give the same report:
single-threaded pycolmap with fixed seeds, and no timings in the report.

Frames and units: poses are (4, 4) float64 ``world_from_cam`` (OpenCV
camera axes, metres; ``aclkit.conventions``); errors in centimetres and
degrees; reprojection errors in pixels.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import math
import shutil
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Optional

import numpy as np
import pycolmap

from aclkit import depth_consistency, fileio
from aclkit.conventions import Intrinsics, invert_pose, rotation_error_deg
from aclkit.fileio import FormatError
from aclkit import recipe as recipes
from aclkit.recipe import QAParams, from_dict, validate_qa
from aclkit.scene_format import SceneLayout, frame_paths, list_frames, read_intrinsics

log = logging.getLogger("aclkit.qa")

REPORT = "report.json"
SUMMARY = "summary.md"
QA_VERSION = 4  # bump when a metric's definition changes: old reports are then recomputed
MIN_FRAMES = 3  # a similarity transform needs three centres; fewer frames cannot be checked
MIN_DEPTH_SAMPLES = 100  # fewer triangulated observations with valid depth give no scale verdict

# Two-view configurations that COLMAP counts as geometrically verified.
_VERIFIED = {
    pycolmap.TwoViewGeometryConfiguration.CALIBRATED,
    pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED,
    pycolmap.TwoViewGeometryConfiguration.PLANAR,
    pycolmap.TwoViewGeometryConfiguration.PANORAMIC,
    pycolmap.TwoViewGeometryConfiguration.PLANAR_OR_PANORAMIC,
}


# ------------------------------------------------------------------------ report


@dataclass
class FrameQA:
    """Per-frame numbers. Errors are None where the frame is not in the SfM model."""

    name: str
    keypoints: int
    matched_keypoints: int  # keypoints in at least one verified inlier match
    triangulated: int  # keypoints with a 3D point when triangulating with the given pose
    triangulated_fraction: float  # triangulated / matched_keypoints (0 when nothing matched)
    registered: bool  # in the largest incremental-mapping model
    position_error_cm: Optional[float] = None  # after the Sim3 alignment
    rotation_error_deg: Optional[float] = None  # after the Sim3 alignment
    sim3_inlier: bool = False


@dataclass
class PairQA:
    """Verified inlier matches between two consecutive frames (0 when unverified)."""

    a: str
    b: str
    inliers: int


@dataclass
class TriangulationQA:
    """(a) Triangulation with the given poses."""

    num_points3d: int
    mean_reprojection_error_px: Optional[float]  # None without points
    mean_track_length: float
    median_triangulated_fraction: float
    frames_with_observations_fraction: float  # frames with at least one triangulated keypoint
    depth_samples: int  # observations whose pixel has a valid measured depth
    depth_ratio_median: Optional[float]  # triangulated / measured depth; None below MIN_DEPTH_SAMPLES
    depth_within_10pct_fraction: Optional[float]  # observations with the ratio in [0.9, 1.1]


@dataclass
class MappingQA:
    """(b) Incremental mapping aligned to the given poses."""

    num_models: int
    registered: int
    registered_fraction: float
    sim3_inliers: int
    sim3_scale: Optional[float]  # metres of the given poses per SfM unit
    ate_cm: Optional[float]  # RMSE of camera centres over all registered frames
    max_position_error_cm: Optional[float]
    median_rotation_error_deg: Optional[float]
    max_rotation_error_deg: Optional[float]
    rpe_translation_cm: Optional[float]  # mean over consecutive registered pairs
    rpe_rotation_deg: Optional[float]
    rpe_pairs: int
    sfm_mean_reprojection_error_px: Optional[float]


@dataclass
class TrackQA:
    """(c) Trackability of consecutive frames."""

    min_pair_inliers: int
    median_pair_inliers: float
    weak_pairs: list[PairQA]  # below the threshold: textureless or non-overlapping stretches


@dataclass
class DepthQA:
    """(d) Depth consistency of overlapping frames under the given poses."""

    pairs_checked: int
    violation_median: Optional[float]  # None when no pair overlaps
    violation_p90: Optional[float]
    agreement_median: Optional[float]
    overlap_median: Optional[float]
    bad_frames: list[str]  # frames whose own points agree with no overlapping frame
    unchecked_frames: list[str]  # frames whose points land in no other frame (nothing to check them against)
    consecutive_overlap: list[float]  # per consecutive pair
    low_overlap_pairs: list[PairQA]  # consecutive pairs below min_consecutive_overlap (inliers field: 0)


@dataclass
class QAReport:
    """What ``report.json`` holds. ``passed`` is False exactly when ``reasons`` is not empty."""

    stream: str
    num_frames: int
    passed: bool
    reasons: list[str]  # why the stream failed
    warnings: list[str]  # worth a look, not failures
    thresholds: QAParams
    intrinsics: dict[str, float]
    triangulation: TriangulationQA
    mapping: MappingQA
    trackability: TrackQA
    depth: DepthQA
    sfm_applicable: bool  # enough matchable texture for the SfM verdicts to count
    pairs: list[PairQA]
    frames: list[FrameQA]
    qa_version: int = QA_VERSION
    pycolmap_version: str = field(default_factory=lambda: pycolmap.__version__)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict, where: Path | str) -> "QAReport":
        return from_dict(cls, data, where)


def read_report(path: Path | str) -> QAReport:
    """Read a ``report.json`` written by ``run_qa``; FormatError if it is not one."""
    data = fileio.read_json(path)
    if not isinstance(data, dict):
        raise FormatError(path, "a QA report must be a mapping")
    return QAReport.from_dict(data, path)


# ------------------------------------------------------------------ the stream


def _read_given_poses(stream_dir: Path, names: list[str]) -> dict[str, np.ndarray]:
    """The stream's ``world_from_cam`` poses (4, 4) by colour file name."""
    return {frame_paths(stream_dir, n)["color"].name: fileio.read_pose(frame_paths(stream_dir, n)["pose"])
            for n in names}


def stream_fingerprint(stream_dir: Path | str, names: list[str], intr: Intrinsics, params: QAParams) -> str:
    """SHA-256 of what the feature database depends on: colour bytes, intrinsics, settings.

    Poses are deliberately left out: they only enter triangulation and
    alignment, which are always recomputed.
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


# ------------------------------------------------------------ pycolmap stages


def extract_and_match(database: Path, stream_dir: Path, image_names: list[str], intr: Intrinsics,
                      params: QAParams) -> None:
    """SIFT on ``image_names`` (relative to ``stream_dir``) and sequential matching into ``database``.

    One camera for all frames (CameraMode.SINGLE) with the known PINHOLE
    intrinsics; single-threaded with a fixed RANSAC seed so reruns agree.
    """
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    reader.camera_params = f"{intr.fx!r},{intr.fy!r},{intr.cx!r},{intr.cy!r}"
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = 1
    extraction.sift.max_num_features = params.max_num_features
    pycolmap.extract_features(database, stream_dir, image_names=image_names,
                              camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                              extraction_options=extraction, device=pycolmap.Device.cpu)
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = 1
    pairing = pycolmap.SequentialPairingOptions()
    pairing.overlap = params.match_overlap
    pairing.quadratic_overlap = False  # a SLAM stream overlaps its neighbours; far pairs only cost time
    pairing.num_threads = 1
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = params.seed
    pycolmap.match_sequential(database, matching_options=matching, pairing_options=pairing,
                              verification_options=verification, device=pycolmap.Device.cpu)


def _pipeline_options(params: QAParams) -> pycolmap.IncrementalPipelineOptions:
    """Mapper/triangulator options: known intrinsics kept fixed, one thread, fixed seeds."""
    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = 1
    opts.random_seed = params.seed
    opts.mapper.num_threads = 1
    opts.mapper.random_seed = params.seed
    opts.triangulation.random_seed = params.seed
    opts.ba_refine_focal_length = False
    opts.ba_refine_principal_point = False
    opts.ba_refine_extra_params = False
    opts.mapper.abs_pose_refine_focal_length = False
    opts.mapper.abs_pose_refine_extra_params = False
    opts.mapper.init_min_tri_angle = params.init_min_tri_angle_deg
    return opts


def triangulate_given(database: Path, stream_dir: Path, poses: dict[str, np.ndarray], out: Path,
                      params: QAParams) -> pycolmap.Reconstruction:
    """Triangulate the database's matches with the given ``world_from_cam`` poses (by image name).

    Image and camera ids are taken from the database so the triangulator
    finds each image's keypoints.
    """
    with pycolmap.Database.open(database) as db:
        cameras = db.read_all_cameras()
        images = db.read_all_images()
    if len(cameras) != 1:
        raise FormatError(database, f"expected one shared camera, found {len(cameras)}")
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(cameras[0])
    for im in sorted(images, key=lambda i: i.image_id):
        cam_from_world = invert_pose(poses[im.name])
        rec.add_image_with_trivial_frame(
            pycolmap.Image(name=im.name, camera_id=im.camera_id, image_id=im.image_id),
            pycolmap.Rigid3d(cam_from_world[:3, :4]))
    out.mkdir(parents=True, exist_ok=True)
    pycolmap.set_random_seed(params.seed)
    return pycolmap.triangulate_points(rec, database, stream_dir, out, options=_pipeline_options(params))


def depth_ratios(tri: pycolmap.Reconstruction, stream_dir: Path, intr: Intrinsics) -> np.ndarray:
    """Triangulated / measured depth of every observation with valid depth, shape (N,).

    The triangulated depth is the z of the 3D point in the observing camera
    (given pose, metres); the measured one is the stream's depth EXR at the
    keypoint's pixel (COLMAP and ``Intrinsics`` both put pixel centres at
    integer + 0.5, so the pixel index is the floor). Poses and depth in
    different units (feet, centimetres) give a ratio far from 1 that no
    other check sees: triangulation and Sim3 alignment are scale-free.
    """
    ratios = []
    for image_id in sorted(tri.reg_image_ids()):
        image = tri.images[image_id]
        obs = [(p.xy, tri.points3D[p.point3D_id].xyz) for p in image.points2D if p.has_point3D()]
        if not obs:
            continue
        name = image.name.removesuffix(".color.png")
        depth = fileio.read_depth_exr(frame_paths(stream_dir, name)["depth_exr"], (intr.height, intr.width))
        xy = np.array([o[0] for o in obs])
        xyz = np.array([o[1] for o in obs])
        cam_from_world = image.cam_from_world().matrix()  # (3, 4)
        z = xyz @ cam_from_world[2, :3] + cam_from_world[2, 3]
        u = np.clip(np.floor(xy[:, 0]).astype(int), 0, intr.width - 1)
        v = np.clip(np.floor(xy[:, 1]).astype(int), 0, intr.height - 1)
        measured = depth[v, u].astype(np.float64)
        ok = measured > 0
        ratios.append(z[ok] / measured[ok])
    return np.concatenate(ratios) if ratios else np.zeros(0)


def map_incrementally(database: Path, stream_dir: Path, out: Path,
                      params: QAParams) -> tuple[Optional[pycolmap.Reconstruction], int]:
    """Incremental SfM with unknown poses; (largest model by registered images or None, models)."""
    out.mkdir(parents=True, exist_ok=True)
    pycolmap.set_random_seed(params.seed)
    models = pycolmap.incremental_mapping(database, stream_dir, out, options=_pipeline_options(params))
    if not models:
        return None, 0
    # Ties go to the lower model index, so the choice is deterministic.
    best = max(sorted(models), key=lambda k: models[k].num_reg_images())
    return models[best], len(models)


# ------------------------------------------------------------- database reading


def read_matches(database: Path) -> tuple[dict[str, int], dict[str, int], dict[str, int],
                                          dict[tuple[int, int], int]]:
    """From the database: image ids, keypoint and verified-matched keypoint counts by name, pair inliers.

    Pair inliers are keyed by (image_id1, image_id2) with id1 < id2;
    unverified pairs are left out.
    """
    with pycolmap.Database.open(database) as db:
        images = db.read_all_images()
        ids = {im.name: im.image_id for im in images}
        keypoints = {im.name: db.num_keypoints_for_image(im.image_id) for im in images}
        pair_ids, geometries = db.read_two_view_geometries()
    matched: dict[int, set[int]] = {i: set() for i in ids.values()}
    pair_inliers: dict[tuple[int, int], int] = {}
    for pair_id, tvg in zip(pair_ids, geometries):
        if tvg.config not in _VERIFIED:
            continue
        i1, i2 = pycolmap.pair_id_to_image_pair(pair_id)
        m = np.asarray(tvg.inlier_matches)
        pair_inliers[(min(i1, i2), max(i1, i2))] = len(m)
        if len(m):
            matched[i1].update(m[:, 0].tolist())
            matched[i2].update(m[:, 1].tolist())
    return ids, keypoints, {n: len(matched[i]) for n, i in ids.items()}, pair_inliers


# --------------------------------------------------------------- alignment


def _world_from_cam(image: pycolmap.Image) -> np.ndarray:
    """(4, 4) ``world_from_cam`` of a registered pycolmap image (SfM frame)."""
    cam_from_world = np.vstack([image.cam_from_world().matrix(), [0.0, 0.0, 0.0, 1.0]])
    return invert_pose(cam_from_world)


def align_to_given(rec: pycolmap.Reconstruction, given: dict[str, np.ndarray],
                   params: QAParams) -> tuple[Optional[pycolmap.Sim3d], dict[str, np.ndarray], set[str]]:
    """Robust Sim3 ``given_from_sfm`` fitted to camera centres; aligned rigid poses; inlier names.

    Aligned poses are (4, 4) ``world_from_cam`` in the given world frame
    (metres): rotation R_sim R_sfm, centre s R_sim c_sfm + t. Only centres
    enter the fit, so orientations remain an independent check.
    """
    names = sorted(rec.images[i].name for i in rec.reg_image_ids())
    by_name = {rec.images[i].name: rec.images[i] for i in rec.reg_image_ids()}
    if len(names) < MIN_FRAMES:
        return None, {}, set()
    sfm = {n: _world_from_cam(by_name[n]) for n in names}
    src = np.array([sfm[n][:3, 3] for n in names])
    tgt = np.array([given[n][:3, 3] for n in names])
    ransac = pycolmap.RANSACOptions()
    ransac.max_error = params.sim3_inlier_threshold_m  # residuals are in the target (given, metres) frame
    ransac.random_seed = params.seed
    result = pycolmap.estimate_sim3d_robust(src, tgt, ransac)
    if result is None:
        return None, {}, set()
    sim: pycolmap.Sim3d = result["tgt_from_src"]
    m = sim.matrix()  # (3, 4) = [s R | t]
    r_sim = m[:, :3] / sim.scale
    aligned = {}
    for n in names:
        p = np.eye(4)
        p[:3, :3] = r_sim @ sfm[n][:3, :3]
        p[:3, 3] = m[:, :3] @ sfm[n][:3, 3] + m[:, 3]
        aligned[n] = p
    inliers = {n for n, ok in zip(names, np.asarray(result["inlier_mask"]).tolist()) if ok}
    return sim, aligned, inliers


def relative_errors(given: list[np.ndarray], aligned: list[np.ndarray]) -> tuple[float, float]:
    """RPE of one consecutive pair: (translation cm, rotation degrees) of the relative motions.

    ``given`` and ``aligned`` each hold the two ``world_from_cam`` poses.
    """
    rel_given = invert_pose(given[0]) @ given[1]
    rel_aligned = invert_pose(aligned[0]) @ aligned[1]
    return (100.0 * float(np.linalg.norm(rel_given[:3, 3] - rel_aligned[:3, 3])),
            rotation_error_deg(rel_given[:3, :3], rel_aligned[:3, :3]))


# ------------------------------------------------------------------ verdict


def _fmt_frames(names: list[str], limit: int = 5) -> str:
    shown = ", ".join(names[:limit])
    return shown + (f" and {len(names) - limit} more" if len(names) > limit else "")


def judge(report: QAReport) -> list[str]:
    """Reasons the stream fails the thresholds in ``report.thresholds``; empty when it passes."""
    reasons = judge_depth(report)
    if report.sfm_applicable:
        reasons += judge_sfm(report)
    return reasons


def judge_depth(report: QAReport) -> list[str]:
    q, d = report.thresholds, report.depth
    reasons = []
    if d.pairs_checked == 0:
        reasons.append("no two frames overlap in depth: the poses cannot be checked")
        return reasons
    if d.agreement_median < q.min_depth_agreement_median:
        reasons.append(f"under the given poses only a median {d.agreement_median:.3f} of co-visible points land on "
                       f"the surface the other frame measured (< {q.min_depth_agreement_median}; wrong pose "
                       f"convention or scale?)")
    if d.violation_median > q.max_depth_violation_median:
        reasons.append(f"under the given poses a median {d.violation_median:.3f} of co-visible points lie in front of "
                       f"the surface the other frame measured (> {q.max_depth_violation_median}; wrong pose "
                       f"convention or scale?)")
    if d.bad_frames:
        reasons.append(f"{len(d.bad_frames)} frame(s) whose depth agrees with no overlapping frame "
                       f"(best agreement < {q.min_frame_depth_agreement}): {_fmt_frames(d.bad_frames)}")
    return reasons


def sfm_coverage(report: QAReport) -> float:
    """Fraction of frames with enough verified-matched keypoints for SfM to check them."""
    q = report.thresholds
    return float(np.mean([f.matched_keypoints >= q.sfm_min_matched_keypoints for f in report.frames]))


def judge_sfm(report: QAReport) -> list[str]:
    """The pycolmap verdicts (a)-(c)."""
    q, t, m, k = report.thresholds, report.triangulation, report.mapping, report.trackability
    reasons = []
    if t.num_points3d == 0:
        reasons.append("triangulation with the given poses produced no 3D points")
    elif t.mean_reprojection_error_px > q.max_mean_reprojection_error_px:
        reasons.append(f"mean reprojection error with the given poses {t.mean_reprojection_error_px:.2f} px "
                       f"> {q.max_mean_reprojection_error_px} px")
    if t.median_triangulated_fraction < q.min_triangulated_fraction:
        reasons.append(f"given poses triangulate a median {t.median_triangulated_fraction:.3f} of matched keypoints "
                       f"< {q.min_triangulated_fraction} (wrong pose convention?)")
    # A frame that triangulates almost nothing disagrees with its neighbours' poses. On real data a few
    # such frames also have right poses (blur, imprecise colour intrinsics), so SfM arbitrates: a low
    # frame it registered is judged by its aligned pose error below, one it did not register fails here.
    if t.depth_ratio_median is not None and abs(t.depth_ratio_median - 1.0) > q.max_depth_ratio_error:
        reasons.append(f"triangulated depth is {t.depth_ratio_median:.2f} x the measured depth (|ratio - 1| > "
                       f"{q.max_depth_ratio_error}): poses and depth in different units or scales?")
    low = [f.name for f in report.frames
           if f.triangulated_fraction < q.min_frame_triangulated_fraction and not f.registered]
    if low:
        reasons.append(f"{len(low)} frame(s) triangulate < {q.min_frame_triangulated_fraction} of their matched "
                       f"keypoints and are not in the SfM model to cross-check (pose inconsistent with the "
                       f"neighbours'?): {_fmt_frames(low)}")
    if m.registered_fraction < q.min_registered_fraction:
        reasons.append(f"incremental mapping registered {m.registered}/{report.num_frames} frames "
                       f"({m.registered_fraction:.2f} < {q.min_registered_fraction})")
    if m.ate_cm is None:
        if m.registered >= MIN_FRAMES:
            reasons.append("no similarity transform aligns the SfM camera centres to the given ones")
    else:
        if m.ate_cm > q.max_ate_cm:
            reasons.append(f"ATE {m.ate_cm:.1f} cm > {q.max_ate_cm} cm after Sim3 alignment")
        far = [f.name for f in report.frames
               if f.position_error_cm is not None and f.position_error_cm > q.max_frame_position_error_cm]
        if far:
            reasons.append(f"{len(far)} frame(s) with centre error > {q.max_frame_position_error_cm} cm after "
                           f"alignment: {_fmt_frames(far)}")
        turned = [f.name for f in report.frames
                  if f.rotation_error_deg is not None and f.rotation_error_deg > q.max_rotation_error_deg]
        if turned:
            reasons.append(f"{len(turned)} frame(s) with rotation error > {q.max_rotation_error_deg} deg after "
                           f"alignment (median {m.median_rotation_error_deg:.1f} deg; camera axis convention?): "
                           f"{_fmt_frames(turned)}")
        if m.rpe_translation_cm is not None and m.rpe_translation_cm > q.max_rpe_translation_cm:
            reasons.append(f"RPE translation {m.rpe_translation_cm:.1f} cm > {q.max_rpe_translation_cm} cm")
        if m.rpe_rotation_deg is not None and m.rpe_rotation_deg > q.max_rpe_rotation_deg:
            reasons.append(f"RPE rotation {m.rpe_rotation_deg:.1f} deg > {q.max_rpe_rotation_deg} deg")
    if k.weak_pairs:
        shown = ", ".join(f"{p.a}->{p.b} ({p.inliers})" for p in k.weak_pairs[:5])
        more = f" and {len(k.weak_pairs) - 5} more" if len(k.weak_pairs) > 5 else ""
        reasons.append(f"{len(k.weak_pairs)} consecutive pair(s) with < {k.min_pair_inliers} verified matches "
                       f"(textureless or non-overlapping, not SLAM-trackable): {shown}{more}")
    return reasons


def advise(report: QAReport) -> list[str]:
    """Observations that do not fail the stream but are worth a look."""
    q, t = report.thresholds, report.triangulation
    notes = []
    if not report.sfm_applicable:
        notes.append(f"SfM cannot vouch for this stream: {sfm_coverage(report):.2f} of the frames have >= "
                     f"{q.sfm_min_matched_keypoints} verified-matched keypoints (needed: {q.sfm_min_frames_fraction}) "
                     f"and incremental mapping registered {report.mapping.registered_fraction:.2f} of them (needed: "
                     f"{q.min_registered_fraction}; textureless or periodic surfaces, keyframes with little "
                     f"overlap); its verdicts are warnings here and the depth check decides")
        notes += [f"SfM: {r}" for r in judge_sfm(report)]
    if report.depth.unchecked_frames:
        notes.append(f"{len(report.depth.unchecked_frames)} frame(s) overlap no other frame in depth and were not "
                     f"checked: {_fmt_frames(report.depth.unchecked_frames)}")
    low_overlap = report.depth.low_overlap_pairs
    if low_overlap:
        notes.append(f"{len(low_overlap)} consecutive pair(s) re-observe < {q.min_consecutive_overlap} of each "
                     f"other's depth (a tracker must bridge them): "
                     f"{_fmt_frames([f'{p.a}->{p.b}' for p in low_overlap])}")
    low = [f.name for f in report.frames
           if f.triangulated_fraction < q.min_frame_triangulated_fraction and f.registered]
    if low:
        notes.append(f"{len(low)} frame(s) triangulate < {q.min_frame_triangulated_fraction} of their matched "
                     f"keypoints with the given poses, but SfM registers them (see their aligned errors): "
                     f"{_fmt_frames(low)}")
    if t.depth_ratio_median is None and t.num_points3d:
        notes.append(f"only {t.depth_samples} triangulated observations have valid depth "
                     f"(< {MIN_DEPTH_SAMPLES}): the depth scale was not checked")
    return notes


def _num(x: Optional[float], fmt: str = ".2f") -> str:
    return "n/a" if x is None else format(x, fmt)


def render_summary(report: QAReport) -> str:
    """The short Markdown summary written beside ``report.json``."""
    q, t, m, k = report.thresholds, report.triangulation, report.mapping, report.trackability
    rows = [
        ("mean reprojection error, given poses (px)", _num(t.mean_reprojection_error_px), f"<= {q.max_mean_reprojection_error_px}"),
        ("3D points / mean track length", f"{t.num_points3d} / {t.mean_track_length:.2f}", ""),
        ("median triangulated fraction", f"{t.median_triangulated_fraction:.3f}", f">= {q.min_triangulated_fraction}"),
        ("frames with observations", f"{t.frames_with_observations_fraction:.2f}", ""),
        ("triangulated / measured depth, median", _num(t.depth_ratio_median), f"within 1 +- {q.max_depth_ratio_error}"),
        ("registered fraction", f"{m.registered_fraction:.2f} ({m.registered}/{report.num_frames})", f">= {q.min_registered_fraction}"),
        ("ATE (cm)", _num(m.ate_cm), f"<= {q.max_ate_cm}"),
        ("max centre error (cm)", _num(m.max_position_error_cm), f"<= {q.max_frame_position_error_cm}"),
        ("rotation error median / max (deg)", f"{_num(m.median_rotation_error_deg)} / {_num(m.max_rotation_error_deg)}", f"max <= {q.max_rotation_error_deg}"),
        ("RPE translation (cm)", _num(m.rpe_translation_cm), f"<= {q.max_rpe_translation_cm}"),
        ("RPE rotation (deg)", _num(m.rpe_rotation_deg), f"<= {q.max_rpe_rotation_deg}"),
        ("consecutive-pair inliers, median", f"{k.median_pair_inliers:.0f}", f"each >= {q.min_pair_inliers}"),
        ("SfM applicable (frames it can check)", f"{'yes' if report.sfm_applicable else 'no'} ({sfm_coverage(report):.2f})",
         f">= {q.sfm_min_frames_fraction}"),
        ("depth: overlapping pairs checked (each direction)", f"{report.depth.pairs_checked}", ""),
        ("depth: see-through fraction median / p90", f"{_num(report.depth.violation_median, '.3f')} / "
         f"{_num(report.depth.violation_p90, '.3f')}", f"median <= {q.max_depth_violation_median}"),
        ("depth: agreement median", _num(report.depth.agreement_median, ".3f"), f">= {q.min_depth_agreement_median}"),
        ("depth: overlap median", _num(report.depth.overlap_median, ".3f"), ""),
    ]
    lines = [f"# QA: {report.stream}", "",
             f"**{'PASSED' if report.passed else 'FAILED'}** - {report.num_frames} frames, "
             f"pycolmap {report.pycolmap_version}", ""]
    if report.reasons:
        lines += ["Reasons:", ""] + [f"- {r}" for r in report.reasons] + [""]
    if report.warnings:
        lines += ["Warnings:", ""] + [f"- {w}" for w in report.warnings] + [""]
    lines += ["| metric | value | threshold |", "|---|---|---|"] + [f"| {a} | {b} | {c} |" for a, b, c in rows]
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------- stage


# What a QA work folder holds; only these are ever deleted from it (a --work folder may hold other files).
_WORK_ENTRIES = ("fingerprint.txt", "database.db", "database.db-wal", "database.db-shm",
                 "sfm.txt", "sfm.json", "sfm", "triangulated")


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
           overwrite: bool = False, work_dir: Path | str | None = None) -> QAReport:
    """Validate a stream folder's poses with pycolmap; write ``report.json`` and ``summary.md`` to ``out_dir``.

    Skips and returns the existing report unless ``overwrite``, or unless it
    was made with other thresholds or another QA version. ``work_dir`` keeps
    the database and SfM model, reused while the colour frames, intrinsics
    and settings are unchanged; by default a temporary folder is used and
    removed, so a scene's ``qa/`` slot holds only the two report files.
    Raises FormatError for a missing or malformed stream (including poses
    that are not rigid, e.g. a world axis flipped without fixing the
    rotation) and ValueError for fewer than ``MIN_FRAMES`` frames. A stream
    that fails the thresholds is not an error: the report says
    ``passed: false`` with the reasons.
    """
    stream_dir, out_dir = Path(stream_dir), Path(out_dir)
    params = validate_qa(params if params is not None else QAParams(), "QAParams")
    report_path = out_dir / REPORT
    if report_path.is_file() and not overwrite:
        try:
            old = read_report(report_path)
        except FormatError as e:
            log.info("recomputing QA: %s", e)
        else:
            if old.qa_version == QA_VERSION and old.thresholds == params:
                log.info("QA report exists, skipping: %s", report_path)
                return old
    if work_dir is not None:
        return _run_qa(stream_dir, out_dir, params, Path(work_dir))
    with tempfile.TemporaryDirectory(prefix="aclkit-qa-") as tmp:
        return _run_qa(stream_dir, out_dir, params, Path(tmp) / "work")


def _run_qa(stream_dir: Path, out_dir: Path, params: QAParams, work: Path) -> QAReport:
    """``run_qa`` after the skip check, with the work folder decided."""
    report_path = out_dir / REPORT
    t0 = time.perf_counter()
    names = list_frames(stream_dir)
    if len(names) < MIN_FRAMES:
        raise ValueError(f"{stream_dir}: {len(names)} frame(s); QA needs at least {MIN_FRAMES}")
    intr = read_intrinsics(stream_dir / "intrinsics.yaml")
    for n in names:
        if not frame_paths(stream_dir, n)["color"].is_file():
            raise FormatError(frame_paths(stream_dir, n)["color"], "colour frame not found")
    given = _read_given_poses(stream_dir, names)
    image_names = [frame_paths(stream_dir, n)["color"].name for n in names]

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

    depth_qa = check_depth(stream_dir, names, {n: given[img] for n, img in zip(names, image_names)}, intr, params)

    frames = [FrameQA(name=n, keypoints=keypoints[img], matched_keypoints=matched[img],
                      triangulated=triangulated.get(img, 0), triangulated_fraction=fractions[img],
                      registered=img in registered, position_error_cm=pos_err.get(img),
                      rotation_error_deg=rot_err.get(img), sim3_inlier=img in inliers)
              for n, img in zip(names, image_names)]
    report = QAReport(stream=stream_dir.name, num_frames=len(names), passed=False, reasons=[], warnings=[],
                      thresholds=params, intrinsics=asdict(intr), triangulation=tri_qa, mapping=map_qa,
                      trackability=track_qa, depth=depth_qa, sfm_applicable=False, pairs=pairs, frames=frames)
    report.sfm_applicable = (sfm_coverage(report) >= params.sfm_min_frames_fraction
                             and map_qa.registered_fraction >= params.min_registered_fraction)
    report.reasons = judge(report)
    report.warnings = advise(report)
    report.passed = not report.reasons
    # Round-trip through JSON so the returned report equals what a later run reads back.
    fileio.write_json(report_path, report.to_dict())
    fileio.write_text(out_dir / SUMMARY, render_summary(report))
    log.info("QA %s: %s in %.1f s%s", stream_dir, "passed" if report.passed else "FAILED",
             time.perf_counter() - t0, "" if report.passed else " - " + "; ".join(report.reasons))
    return read_report(report_path)


def check_depth(stream_dir: Path, names: list[str], given: dict[str, np.ndarray], intr: Intrinsics,
                params: QAParams) -> DepthQA:
    """(d): every overlapping pair's depths under the given poses."""
    from aclkit.fileio import read_depth_exr, read_depth_png

    depths = {}
    for n in names:
        p = frame_paths(stream_dir, n)
        depths[n] = read_depth_exr(p["depth_exr"]) if p["depth_exr"].is_file() else read_depth_png(p["depth_png"])
    kw = dict(stride=params.depth_stride, tolerance_m=params.depth_tolerance_m,
              tolerance_rel=params.depth_tolerance_rel)
    checked = depth_consistency.check_stream(names, given, depths, intr, max_pair_distance_m=params.depth_max_pair_distance_m,
                                             min_projected=params.depth_min_projected, **kw)
    own = depth_consistency.own_agreement(names, checked)  # a frame is judged by its own points
    bad = [n for n in names if own[n] is not None and own[n] < params.min_frame_depth_agreement]
    consecutive = depth_consistency.consecutive_overlap(names, given, depths, intr, **kw)
    viol = np.array([pr.violation for pr in checked])
    return DepthQA(
        pairs_checked=len(checked),
        violation_median=float(np.median(viol)) if len(viol) else None,
        violation_p90=float(np.percentile(viol, 90)) if len(viol) else None,
        agreement_median=float(np.median([pr.agreement for pr in checked])) if checked else None,
        overlap_median=float(np.median([pr.overlap for pr in checked])) if checked else None,
        bad_frames=bad, unchecked_frames=[n for n in names if own[n] is None], consecutive_overlap=[round(c, 4) for c in consecutive],
        low_overlap_pairs=[PairQA(a, b, 0) for (a, b), c in zip(zip(names, names[1:]), consecutive)
                           if c < params.min_consecutive_overlap])


# ----------------------------------------------------------------- command line


def default_out_dir(stream_dir: Path | str) -> Path:
    """Report folder for a stream: the scene's ``qa/`` slot for ``<scene>/basis/<name>``, else ``<stream>/qa``."""
    stream_dir = Path(stream_dir)
    if stream_dir.parent.name == "basis":
        return SceneLayout(stream_dir.parent.parent).qa
    return stream_dir / "qa"


def cmd_qa(args: argparse.Namespace) -> int:
    """Run dataset QA on a stream folder; exit status 0 if it passes, 1 if it fails, 2 for bad input."""
    params = QAParams()
    if args.recipe is not None:
        from aclkit.recipe import load_recipe

        params = load_recipe(args.recipe).qa
    out = Path(args.out) if args.out else default_out_dir(args.stream)
    # COLMAP logs every image at INFO level; keep its warnings and errors unless asked for more.
    level = pycolmap.logging.minloglevel
    if not getattr(args, "verbose", False):
        pycolmap.logging.minloglevel = 1
    try:
        report = run_qa(args.stream, out, params, overwrite=args.overwrite,
                        work_dir=Path(args.work) if args.work else None)
    except FormatError:
        raise  # the CLI's main reports it
    except ValueError as e:
        log.error("%s", e)
        return 2
    finally:
        pycolmap.logging.minloglevel = level
    print(render_summary(report), end="")
    return 0 if report.passed else 1


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``aclkit qa <stream> [--out DIR] [--overwrite]`` on the CLI's sub-parsers."""
    s = subparsers.add_parser("qa", help="pycolmap QA of a posed stream: pose convention and trackability",
                              description=cmd_qa.__doc__)
    s.add_argument("stream", help="stream folder (intrinsics.yaml + frame-XXXXXX.{color.png,pose.txt})")
    s.add_argument("--out", default=None, help="report folder (default: <scene>/qa for <scene>/basis/<stream>, else <stream>/qa)")
    s.add_argument("--work", default=None, help="keep the database and SfM model here for reuse (default: a temporary folder)")
    s.add_argument("--recipe", default=None, help="take the QA thresholds from this recipe (default: built-in)")
    s.add_argument("--overwrite", action="store_true", help="recompute even if a report exists")
    s.set_defaults(func=cmd_qa)
    return s


def stage_qa(spec: Any, recipe_file: Path, work: Path) -> str | None:
    """Validate the dense basis stream's poses (pycolmap + depth consistency); a failed QA fails the scene."""
    layout = SceneLayout(work)
    plan = fileio.read_json(layout.scan_plan)
    report = run_qa(layout.stream(plan["stream"]), layout.qa, recipes.load_recipe(recipe_file).qa)
    return None if report.passed else "QA failed: " + "; ".join(report.reasons)
