"""The dataset QA report: what ``report.json`` holds (per frame, per consecutive pair, and the numbers of the
checks (a)-(d) and of the tracking stream's mapping), reading it back, and the Markdown summary written beside it."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np
import pycolmap

from aclkit import fileio
from aclkit.fileio import FormatError
from aclkit.qa_tracking import TrackingQA
from aclkit.recipe import QAParams, from_dict

REPORT = "report.json"
SUMMARY = "summary.md"
COLMAP_LOG = "colmap.log"  # COLMAP's own log lines (glog), beside the report rather than on the terminal
QA_VERSION = 6  # 6: the tracking stream's mapping and verdict, vouched_by; bump when a metric's definition changes: old reports are then recomputed
MIN_DEPTH_SAMPLES = 100  # fewer triangulated observations with valid depth give no scale verdict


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
    depth_agreement: Optional[float] = None  # (d) best agreement of its own points with a frame; None: none overlaps
    depth_support: Optional[float] = None  # (d) fraction of the frames it overlaps (not found wrong) agreeing with it
    # In the mapping with the tracking stream (None without one): registered by its own colour image, and its
    # errors after the Sim3 of the registered keyframes to their given poses.
    tracked: Optional[bool] = None
    tracked_position_error_cm: Optional[float] = None
    tracked_rotation_error_deg: Optional[float] = None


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
    # Frames found wrong: their own points agree with no overlapping frame, or they agree with fewer than half of
    # the frames they overlap or only with frames found wrong (depth_consistency.inconsistent_frames).
    bad_frames: list[str]
    unchecked_frames: list[str]  # frames overlapping no frame but ones found wrong: nothing judged them
    consecutive_overlap: list[float]  # per consecutive pair
    low_overlap_pairs: list[PairQA]  # consecutive pairs below min_consecutive_overlap (inliers field: 0)
    outvoted_frames: list[str] = field(default_factory=list)  # bad frames whose own points do agree with some frame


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
    stream_checksum: str = ""  # of the stream judged (qa.stream_checksum); a report is reused only for the same one
    colmap_log: str = ""  # COLMAP's log of the run, relative to the report's folder ("" when none was kept)
    tracking: Optional[TrackingQA] = None  # the mapping with the tracking stream; None without one
    tracking_checksum: str = ""  # of the tracking stream's path, mesh and renderer ("" without one)
    # The checks whose verdicts decided: "depth consistency", "pycolmap, keyframes" (checks (a)-(c)), "pycolmap,
    # tracking stream"; a check not named could not vouch (its numbers are warnings).
    vouched_by: list[str] = field(default_factory=list)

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


def sfm_coverage(report: QAReport) -> float:
    """Fraction of frames with enough verified-matched keypoints for SfM to check them."""
    q = report.thresholds
    return float(np.mean([f.matched_keypoints >= q.sfm_min_matched_keypoints for f in report.frames]))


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
    tr = report.tracking
    if tr is not None:
        rows += [
            ("tracking: instants / rig cameras / image size", f"{tr.instants} / {tr.cameras} / {tr.width}x{tr.height}, "
             f"{tr.hfov_deg:g} deg ({tr.source})", ""),
            ("tracking: registered instants", f"{tr.registered_instants_fraction:.2f} ({tr.registered_instants}/"
             f"{tr.instants}), {tr.num_models} model(s)", f">= {q.min_registered_fraction}"),
            ("tracking: registered images (rig and keyframes)", f"{tr.registered_images_fraction:.2f}", ""),
            ("tracking: path ATE of the instants (cm)", _num(tr.tracking_ate_cm), f"<= {q.max_tracking_ate_cm}"),
            ("tracking: keyframes registered by their images", f"{tr.keyframes_registered_fraction:.2f} "
             f"({tr.keyframes_registered}/{report.num_frames})", f">= {q.min_keyframes_registered_fraction}"),
            ("tracking: keyframe ATE (cm)", _num(tr.ate_cm), f"<= {q.max_ate_cm}"),
            ("tracking: keyframe rotation error median / max (deg)",
             f"{_num(tr.median_rotation_error_deg)} / {_num(tr.max_rotation_error_deg)}",
             f"max <= {q.max_rotation_error_deg}"),
            ("tracking: keyframe RPE (cm / deg)", f"{_num(tr.rpe_translation_cm)} / {_num(tr.rpe_rotation_deg)}",
             f"<= {q.max_rpe_translation_cm} / {q.max_rpe_rotation_deg}"),
            ("tracking: scale of the given poses / the path's", _num(tr.scale_ratio, ".3f"), f"1 +- {q.max_scale_error}"),
        ]
    lines = [f"# QA: {report.stream}", "",
             f"**{'PASSED' if report.passed else 'FAILED'}** - {report.num_frames} frames, "
             f"pycolmap {report.pycolmap_version}", "",
             f"Stream checksum (SHA-256 of its frames, poses and intrinsics): `{report.stream_checksum[:16]}`"
             + (f"; COLMAP's log: `{report.colmap_log}`" if report.colmap_log else ""), ""]
    lines += [f"Checks that could vouch: {'; '.join(report.vouched_by) or 'none'}", ""]
    if report.reasons:
        lines += ["Reasons:", ""] + [f"- {r}" for r in report.reasons] + [""]
    if report.warnings:
        lines += ["Warnings:", ""] + [f"- {w}" for w in report.warnings] + [""]
    lines += ["| metric | value | threshold |", "|---|---|---|"] + [f"| {a} | {b} | {c} |" for a, b, c in rows]
    return "\n".join(lines) + "\n"
