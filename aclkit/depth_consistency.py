"""Texture-free pose check of a posed RGB-D stream: do the frames' depths agree under the given poses?

SIFT-based SfM cannot check streams of plain walls and periodic patterns
(the scenes this toolkit makes on purpose), but depth can: back-project a
frame's depth with its given pose, project the points into another frame
with that frame's pose and compare with the depth it measured there.

For a pair (a, b) and a point of a landing inside b's image in front of b:

* *agree*: b measured the same surface, ``|z_pred - z_b| <= tol``;
* *occluded*: b sees something nearer, ``z_pred > z_b + tol`` (allowed);
* *violation*: b sees through the point, ``z_pred < z_b - tol``. With right
  poses this happens only at depth edges; with a flipped axis, swapped
  rotation or wrong scale it is common.

Per pair: ``overlap`` = agreeing / sampled points of a (how much of a's view b
re-observes: a geometric, texture-free trackability measure for RGB-D
tracking), ``agreement`` = agreeing / projected points and ``violation`` =
violations / projected points. Measured on our scenes: right poses give a
median agreement >= 0.96 and violation 0.000; a flipped camera axis or a
1.3x scale error give agreement <= 0.1 (violation up to 0.47: in a closed box
a flipped camera's points mostly land behind the walls, so agreement is the
stronger test). All pairs whose
camera centres lie within ``max_pair_distance_m`` are checked, in both
directions: the measure is not symmetric. A camera close to a cupboard sees
little of what its neighbours see (their points are occluded in it, so
agreement of neighbour -> camera is low), while its own points are re-observed
by them; a frame is therefore judged by its own points (the pairs it is
``a`` of). Directed pairs with fewer than ``min_projected`` projected points
do not overlap and are skipped.

"Agrees with some frame" cannot vouch for frames whose poses are wrong
together: three consecutive poses moved by the same 72 cm agree with each
other, and the frame between the other two does so best. So a frame must
also agree with at least half of the frames it agrees or contradicts
(``inconsistent_frames``): a pair agrees when either direction reaches the
agreement threshold (either, as occlusion lowers one direction), and
contradicts when neither does and one sees through the other's points
(occlusion alone, as through a wall between rooms, is no evidence either
way); frames found wrong are taken out most contradicted first and no
longer vote, so a right frame beside wrong ones is not outvoted by them,
and a frame that agrees only with frames found wrong moved with them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from aclkit.conventions import Intrinsics, invert_pose, transform_points

MIN_FRAME_SUPPORT = 0.5  # a frame must agree with at least this fraction of the frames it contradicts or agrees with
# Two frames that agree in neither direction contradict each other only where one sees through this fraction of the
# other's points: without it, they are hidden from each other (a wall between two rooms, a cupboard), which right
# poses give too. Frames moved 72 cm see through >= 0.31 of a right frame's points in 95 % of such pairs (7-Scenes).
MIN_CONTRADICTING_VIOLATION = 0.1


@dataclass
class DepthPair:
    a: str
    b: str
    projected: int  # points of a landing inside b's image, in front of b, where b has valid depth
    overlap: float  # agreeing points / sampled valid points of a
    violation: float  # violations / projected points (0 when nothing projects)
    agreement: float  # agreeing / projected points


def _sample(depth: np.ndarray, intr: Intrinsics, stride: int) -> np.ndarray:
    """Camera-frame points of every ``stride``-th pixel with valid depth, (N, 3)."""
    pts = intr.backproject(depth)[::stride, ::stride].reshape(-1, 3)
    return pts[pts[:, 2] > 0]


def compare_pair(points_a_cam: np.ndarray, pose_a: np.ndarray, depth_b: np.ndarray, pose_b: np.ndarray,
                 intr: Intrinsics, tolerance_m: float, tolerance_rel: float) -> tuple[int, int, int]:
    """(projected, agree, violations) of a's camera-frame points against b's depth map."""
    if len(points_a_cam) == 0:
        return 0, 0, 0
    in_b = transform_points(invert_pose(pose_b) @ pose_a, points_a_cam)
    front = in_b[:, 2] > 1e-3
    in_b = in_b[front]
    uv = intr.project(in_b)
    u = np.floor(uv[:, 0]).astype(np.int64)
    v = np.floor(uv[:, 1]).astype(np.int64)
    inside = (u >= 0) & (u < intr.width) & (v >= 0) & (v < intr.height)
    z_pred = in_b[inside, 2]
    z_b = depth_b[v[inside], u[inside]]
    valid = z_b > 0
    z_pred, z_b = z_pred[valid], z_b[valid]
    tol = np.maximum(tolerance_m, tolerance_rel * z_b)
    agree = np.abs(z_pred - z_b) <= tol
    violation = z_pred < z_b - tol
    return len(z_b), int(agree.sum()), int(violation.sum())


def check_stream(names: list[str], poses: dict[str, np.ndarray], depths: dict[str, np.ndarray], intr: Intrinsics,
                 stride: int = 4, tolerance_m: float = 0.03, tolerance_rel: float = 0.02,
                 max_pair_distance_m: float = 3.0, min_projected: int = 200) -> list[DepthPair]:
    """Every overlapping directed pair (a's points into b, for a != b), ordered by a then b; see the module docstring."""
    samples = {n: _sample(depths[n], intr, stride) for n in names}
    pairs = []
    for a in names:
        for b in names:
            if b == a or np.linalg.norm(poses[a][:3, 3] - poses[b][:3, 3]) > max_pair_distance_m:
                continue
            projected, agree, viol = compare_pair(samples[a], poses[a], depths[b], poses[b], intr,
                                                  tolerance_m, tolerance_rel)
            if projected < min_projected:
                continue
            pairs.append(DepthPair(a, b, projected, agree / max(len(samples[a]), 1), viol / projected, agree / projected))
    return pairs


def own_agreement(names: list[str], pairs: list[DepthPair]) -> dict[str, float | None]:
    """Each frame's best agreement over the frames its own points land in; None where they land in none."""
    best: dict[str, float | None] = {n: None for n in names}
    for pr in pairs:
        best[pr.a] = max(best[pr.a] or 0.0, pr.agreement)
    return best


def inconsistent_frames(names: list[str], pairs: list[DepthPair], min_agreement: float,
                        min_support: float = MIN_FRAME_SUPPORT,
                        min_violation: float = MIN_CONTRADICTING_VIOLATION) -> tuple[list[str], dict[str, float | None]]:
    """Frames whose depth disagrees with the stream, in ``names`` order, and each frame's support.

    Two frames agree when a checked pair of theirs, in either direction,
    reaches ``min_agreement``; they contradict each other when neither does
    and one direction's violation reaches ``min_violation``; otherwise they
    are hidden from each other and say nothing. A frame's support is the
    fraction of the frames it agrees with or contradicts, not counting frames
    found wrong, that agree with it (None when there are none).

    Found wrong are: the frames whose own points agree with no frame (best
    ``own_agreement`` < ``min_agreement``); then, one at a time, among the
    frames with support below ``min_support``, the one that contradicts the
    most frames not found wrong (ties: lower support, then stream order),
    recounting after each. Removing the most contradicted frame first is the
    greedy cover of the contradictions: the fewest frames that explain them,
    where local counts alone can make a short stretch of right frames beside
    a larger block of wrong ones look wrong. Last, the frames whose every
    agreeing frame was found wrong (and that agree with or contradict no
    other): they moved with them (frame-000020 between two moved frames it
    agrees with).
    """
    own = own_agreement(names, pairs)
    wrong = {n for n in names if own[n] is not None and own[n] < min_agreement}
    best: dict[tuple[str, str], tuple[float, float]] = {}  # both directions: (agreement, violation)
    for pr in pairs:
        key = (pr.a, pr.b) if pr.a < pr.b else (pr.b, pr.a)
        agreement, violation = best.get(key, (0.0, 0.0))
        best[key] = (max(agreement, pr.agreement), max(violation, pr.violation))
    agree: dict[str, dict[str, bool]] = {n: {} for n in names}  # True: they agree; False: they contradict
    for (a, b), (agreement, violation) in best.items():
        if agreement >= min_agreement or violation >= min_violation:
            agree[a][b] = agree[b][a] = agreement >= min_agreement

    def counts(n: str) -> tuple[int, int]:
        """(agreeing, contradicting) frames of ``n``, not counting frames found wrong."""
        votes = [ok for m, ok in agree[n].items() if m not in wrong]
        return sum(votes), len(votes) - sum(votes)

    def support(n: str) -> float | None:
        pro, con = counts(n)
        return pro / (pro + con) if pro + con else None

    while True:
        suspects = [n for n in names if n not in wrong and (s := support(n)) is not None and s < min_support]
        if not suspects:
            break
        # The most contradicted first; max() keeps the first of equals, so ties go in stream order.
        wrong.add(max(suspects, key=lambda n: (counts(n)[1], -support(n))))
    followers = [n for n in names if n not in wrong and counts(n) == (0, 0)
                 and any(ok for m, ok in agree[n].items() if m in wrong)]
    wrong.update(followers)
    return [n for n in names if n in wrong], {n: support(n) for n in names}


def consecutive_overlap(names: list[str], poses: dict[str, np.ndarray], depths: dict[str, np.ndarray],
                        intr: Intrinsics, stride: int = 4, tolerance_m: float = 0.03,
                        tolerance_rel: float = 0.02) -> list[float]:
    """Overlap of each consecutive pair (0 where nothing projects): the tracker's view of the stream."""
    out = []
    for a, b in zip(names, names[1:]):
        pts = _sample(depths[a], intr, stride)
        _, agree, _ = compare_pair(pts, poses[a], depths[b], poses[b], intr, tolerance_m, tolerance_rel)
        out.append(agree / max(len(pts), 1))
    return out
