"""The verdict of a dataset QA report: the reasons a stream fails its thresholds (depth consistency always,
the pycolmap checks (a)-(c) where SfM on the keyframes applies, the tracking stream's mapping where it
reconstructed the scan path), the checks that could vouch, and the warnings worth a look."""

from __future__ import annotations

from aclkit.depth_consistency import MIN_FRAME_SUPPORT
from aclkit.qa_colmap import MIN_FRAMES
from aclkit.qa_report import MIN_DEPTH_SAMPLES, MappingQA, QAReport, sfm_coverage
from aclkit.qa_tracking import TrackingQA
from aclkit.recipe import QAParams


def _fmt_frames(names: list[str], limit: int = 5) -> str:
    shown = ", ".join(names[:limit])
    return shown + (f" and {len(names) - limit} more" if len(names) > limit else "")


def judge(report: QAReport) -> list[str]:
    """Reasons the stream fails the thresholds in ``report.thresholds``; empty when it passes."""
    reasons = judge_depth(report)
    if report.sfm_applicable:
        reasons += judge_sfm(report)
    if tracking_vouches(report):
        reasons += judge_tracking(report)
    return reasons


def tracking_vouches(report: QAReport) -> bool:
    """The mapping with the tracking stream reconstructed the scan path, so its keyframe verdicts count."""
    return report.tracking is not None and report.tracking.could_vouch


def vouched_by(report: QAReport) -> list[str]:
    """The checks whose verdicts decide the stream (``QAReport.vouched_by``)."""
    checks = ["depth consistency"] if report.depth.pairs_checked else []
    if report.sfm_applicable:
        checks.append("pycolmap, keyframes")
    if tracking_vouches(report):
        checks.append("pycolmap, tracking stream")
    return checks


def judge_tracking(report: QAReport) -> list[str]:
    """The verdicts of the mapping with the tracking stream, on the keyframes' given poses."""
    q, t = report.thresholds, report.tracking
    reasons = []
    if t.keyframes_registered_fraction < q.min_keyframes_registered_fraction:
        reasons.append(f"tracking stream: the mapping registered {t.keyframes_registered}/{report.num_frames} "
                       f"keyframes by their own images ({t.keyframes_registered_fraction:.2f} < "
                       f"{q.min_keyframes_registered_fraction}): the keyframe images do not fit the scan path")
    if t.ate_cm is None:
        if t.keyframes_registered >= MIN_FRAMES:
            reasons.append("tracking stream: no similarity transform aligns the registered keyframes to their "
                           "given poses")
        return reasons
    reasons += _alignment_reasons(q, t, [(f.name, f.tracked_position_error_cm, f.tracked_rotation_error_deg)
                                         for f in report.frames], "tracking stream: ", "keyframe")
    if t.scale_ratio is not None and abs(t.scale_ratio - 1.0) > q.max_scale_error:
        reasons.append(f"tracking stream: the given poses are {t.scale_ratio:.3f} x the scan path's metric scale "
                       f"(|ratio - 1| > {q.max_scale_error}): poses in other units?")
    return reasons


def _alignment_reasons(q: QAParams, aligned: MappingQA | TrackingQA,
                       frame_errors: list[tuple[str, float | None, float | None]], prefix: str,
                       frame: str) -> list[str]:
    """The verdicts on a Sim3-aligned trajectory (the keyframe mapping's or the tracking stream's): its ATE,
    each frame's (name, centre error, rotation error), its RPE. ``prefix`` and ``frame`` name the check and
    what it aligned ("tracking stream: ", "keyframe")."""
    metric = "keyframe " if frame == "keyframe" else ""
    reasons = []
    if aligned.ate_cm > q.max_ate_cm:
        reasons.append(f"{prefix}{metric}ATE {aligned.ate_cm:.1f} cm > {q.max_ate_cm} cm after Sim3 alignment")
    far = [n for n, cm, _ in frame_errors if cm is not None and cm > q.max_frame_position_error_cm]
    if far:
        reasons.append(f"{prefix}{len(far)} {frame}(s) with centre error > {q.max_frame_position_error_cm} cm after "
                       f"alignment: {_fmt_frames(far)}")
    turned = [n for n, _, deg in frame_errors if deg is not None and deg > q.max_rotation_error_deg]
    if turned:
        reasons.append(f"{prefix}{len(turned)} {frame}(s) with rotation error > {q.max_rotation_error_deg} deg after "
                       f"alignment (median {aligned.median_rotation_error_deg:.1f} deg; camera axis convention?): "
                       f"{_fmt_frames(turned)}")
    if aligned.rpe_translation_cm is not None and aligned.rpe_translation_cm > q.max_rpe_translation_cm:
        reasons.append(f"{prefix}{metric}RPE translation {aligned.rpe_translation_cm:.1f} cm > "
                       f"{q.max_rpe_translation_cm} cm")
    if aligned.rpe_rotation_deg is not None and aligned.rpe_rotation_deg > q.max_rpe_rotation_deg:
        reasons.append(f"{prefix}{metric}RPE rotation {aligned.rpe_rotation_deg:.1f} deg > "
                       f"{q.max_rpe_rotation_deg} deg")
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
    alone = [n for n in d.bad_frames if n not in d.outvoted_frames]
    if alone:
        reasons.append(f"{len(alone)} frame(s) whose depth agrees with no overlapping frame "
                       f"(best agreement < {q.min_frame_depth_agreement}): {_fmt_frames(alone)}")
    if d.outvoted_frames:
        reasons.append(f"{len(d.outvoted_frames)} frame(s) whose depth agrees with fewer than "
                       f"{MIN_FRAME_SUPPORT:.0%} of the frames it overlaps (frames found wrong not counted), or "
                       f"only with frames found wrong (poses moved together?): {_fmt_frames(d.outvoted_frames)}")
    return reasons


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
        reasons += _alignment_reasons(q, m, [(f.name, f.position_error_cm, f.rotation_error_deg)
                                             for f in report.frames], "", "frame")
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
                     f"overlap); its verdicts are warnings here and the depth check "
                     f"{'and the tracking stream decide' if tracking_vouches(report) else 'decides'}")
        notes += [f"SfM: {r}" for r in judge_sfm(report)]
    tr = report.tracking
    if tr is not None and not tr.could_vouch:
        notes.append(f"pycolmap with the tracking stream cannot vouch for this stream: {tr.why_not}; its "
                     f"verdicts are warnings here")
        notes += judge_tracking(report)
    elif tr is not None:
        unplaced = [f.name for f in report.frames if f.tracked is False]
        if unplaced:
            notes.append(f"{len(unplaced)} keyframe(s) that the mapping with the tracking stream did not register "
                         f"by their own images (textureless views?) are judged by the depth check alone: "
                         f"{_fmt_frames(unplaced)}")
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
