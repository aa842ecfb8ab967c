"""QA against a dense tracking stream: pycolmap maps the keyframes together with frames rendered along the scan path.

A SLAM system tracks a continuous stream and its keyframes are a subset of
it. Our keyframes alone (plain walls and periodic patterns, up to 50 cm / 60
degrees apart) defeat incremental mapping, so QA adds what a tracker would
have seen between them: *instants* every ``tracking_step_m`` /
``tracking_step_deg`` along the path through the keyframes (positions
interpolated linearly, orientations by slerp, one instant at each keyframe),
each seen by a *rig* of ``tracking_cameras`` pinhole cameras turned about the
camera's vertical (y) axis, ``360 / tracking_cameras`` degrees apart, so that
an instant facing a plain wall still sees the textured rest of the room. The
fast renderer draws them (the caller passes it in: the core imports no
renderer); pycolmap knows the rig (``apply_rig_config``), so an instant is
registered as a whole.

The path is the scan *plan* (``basis/scan.json``) where the stream has one,
which the pose files under test do not touch: then the tracking frames, and
so what the mapper can register, do not depend on the given poses, and the
verdict compares the given keyframe poses with where the keyframes' own
colour images are registered. Without a plan the path interpolates the given
poses (``source: "given poses"``): wrong poses then render a path the
keyframe images do not fit, and they fail by not registering.

Matching is over explicit pairs (``match_image_pairs``): each tracking image
with the same camera's next ``tracking_overlap`` instants and the
neighbouring cameras' next two (turns move a view from one camera to the
next), and each keyframe with the rig images of the instants around its own
and with the next two keyframes. The keyframe database of the keyframe-only
checks is copied and extended, so keyframe features are extracted once.

Checks (``TrackingQA``; verdicts in ``qa_verdict.judge_tracking``): the
mapper must register ``min_registered_fraction`` of the instants, and their
centres must agree with the path after a Sim3 (``max_tracking_ate_cm``), or
pycolmap cannot vouch for the stream; then the keyframes it registers by
their own images (``min_keyframes_registered_fraction``; a keyframe filling
its view with a plain wall is placed by no image method, the depth check
judges it) are Sim3-aligned to their given poses: ATE, per-frame centre and
rotation errors, RPE between consecutive registered keyframes, and the scale
of the given poses against the path's metric scale (Sim3 alignment hides
poses in other units; the rendered path is metric).

Frames and units: poses (4, 4) float64 ``world_from_cam`` (OpenCV axes,
metres); errors in centimetres and degrees.
"""

from __future__ import annotations

import hashlib
import json
import math
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import pycolmap
from PIL import Image
from scipy.spatial.transform import Rotation, Slerp

from aclkit import fileio
from aclkit.conventions import Intrinsics, invert_pose, rotation_error_deg
from aclkit.qa_colmap import MIN_FRAMES, align_to_given, pipeline_options, relative_errors
from aclkit.recipe import QAParams

# Mapper settings of the tracking model (not recipe knobs: they trade time for nothing QA reports). A rig instant
# with ~100 matched keypoints per camera registers on fewer inliers than COLMAP's 30-per-image default expects,
# and a few hundred instants need global bundle adjustment far less often than COLMAP's every 10 % growth.
ABS_POSE_MIN_NUM_INLIERS = 15
BA_GLOBAL_RATIO = 1.3
BA_GLOBAL_MAX_ITERATIONS = 20
BA_LOCAL_MAX_ITERATIONS = 10
KEYFRAME_INSTANT_WINDOW = 3  # a keyframe is matched with the rig images of this many instants either side
CROSS_CAMERA_OVERLAP = 2  # neighbouring cameras are matched this many instants ahead

Renderer = Callable[[np.ndarray], np.ndarray]  # world_from_cam (4, 4) -> colour (H, W, 3) uint8


def tracking_image(camera: int, instant: int) -> str:
    """Database name of a rig image; names sort by camera, then instant (``apply_rig_config`` groups by prefix)."""
    return f"track/cam{camera}/{instant:06d}.png"


@dataclass(frozen=True)
class TrackingRig:
    """The tracking cameras: one intrinsics, ``cameras`` views about the reference camera's y axis."""

    cameras: int
    intrinsics: Intrinsics

    def rig_from_cam(self, camera: int) -> np.ndarray:
        """(4, 4) pose of camera ``camera`` in the rig (camera 0) frame: a turn about y, no offset."""
        pose = np.eye(4)
        pose[:3, :3] = Rotation.from_euler("y", 360.0 * camera / self.cameras, degrees=True).as_matrix()
        return pose


def rig_from_params(params: QAParams) -> TrackingRig:
    """The rig of ``params``: square pixels, principal point at the centre, ``tracking_hfov_deg`` wide."""
    w, h = params.tracking_width, params.tracking_height
    f = (w / 2.0) / math.tan(math.radians(params.tracking_hfov_deg) / 2.0)
    return TrackingRig(params.tracking_cameras, Intrinsics(w, h, f, f, w / 2.0, h / 2.0))


def interpolate_path(poses: list[np.ndarray], step_m: float, step_deg: float) -> tuple[list[np.ndarray], list[int]]:
    """Instants along the path through ``poses`` and the index of each pose's own instant.

    Between consecutive poses the centre moves linearly and the orientation
    by slerp, in the fewest equal steps that are at most ``step_m`` and
    ``step_deg``; each given pose is an instant itself.
    """
    if not poses:
        return [], []
    instants, at = [], []
    for k, a in enumerate(poses):
        at.append(len(instants))
        instants.append(np.array(a, dtype=np.float64))
        if k + 1 == len(poses):
            break
        b = poses[k + 1]
        # A hair of slack: a 30-degree turn measured as 30.000000001 degrees is two 15-degree steps, not three.
        steps = max(1, math.ceil(np.linalg.norm(b[:3, 3] - a[:3, 3]) / step_m - 1e-9),
                    math.ceil(rotation_error_deg(a[:3, :3], b[:3, :3]) / step_deg - 1e-9))
        slerp = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([a[:3, :3], b[:3, :3]])))
        for j in range(1, steps):
            t = j / steps
            p = np.eye(4)
            p[:3, :3] = slerp([t]).as_matrix()[0]
            p[:3, 3] = (1.0 - t) * a[:3, 3] + t * b[:3, 3]
            instants.append(p)
    return instants, at


@dataclass(frozen=True)
class TrackingStream:
    """The path QA renders a tracking stream along, and how to render it (``pipeline.qa_stage`` makes one).

    ``instants`` are rig (camera 0) ``world_from_cam`` poses in path order;
    ``keyframe_instants[k]`` is the instant of the stream's k-th frame (in
    ``list_frames`` order). ``checksum`` covers everything the rendered
    frames depend on besides the rig settings in ``QAParams`` (the path, the
    mesh, the renderer); ``make_renderer(intrinsics)`` returns a function
    from a pose to a colour frame.
    """

    instants: tuple[np.ndarray, ...]
    keyframe_instants: tuple[int, ...]
    source: str  # "scan plan" or "given poses": where the path comes from
    checksum: str
    make_renderer: Callable[[Intrinsics], Renderer]


@dataclass
class TrackingQA:
    """What mapping the keyframes with the tracking stream found (``report.json``'s ``tracking``)."""

    source: str
    cameras: int
    width: int
    height: int
    hfov_deg: float
    instants: int
    images: int  # tracking images plus keyframes
    num_models: int
    registered_instants: int  # in the largest model
    registered_instants_fraction: float
    registered_images_fraction: float  # tracking images and keyframes, in the largest model
    tracking_ate_cm: Optional[float]  # registered instants' centres vs the path, after their own Sim3
    could_vouch: bool  # the mapper reconstructed the path: its keyframe verdicts count
    why_not: str  # why it could not vouch ("" when it could)
    keyframes_registered: int  # by their own colour images
    keyframes_registered_fraction: float
    sim3_inliers: int
    sim3_scale: Optional[float]  # metres of the given poses per SfM unit
    scale_ratio: Optional[float]  # sim3_scale over the path's metres per SfM unit: 1 for metric given poses
    ate_cm: Optional[float]  # keyframes, after the Sim3 to their given poses
    max_position_error_cm: Optional[float]
    median_rotation_error_deg: Optional[float]
    max_rotation_error_deg: Optional[float]
    rpe_translation_cm: Optional[float]  # mean over consecutive registered keyframes
    rpe_rotation_deg: Optional[float]
    rpe_pairs: int


@dataclass
class TrackedFrame:
    """A keyframe in the tracking model: registered, and its errors after the Sim3 to the given poses."""

    registered: bool
    position_error_cm: Optional[float] = None
    rotation_error_deg: Optional[float] = None


def tracking_fingerprint(keyframe_fingerprint: str, tracking: TrackingStream, params: QAParams) -> str:
    """What the tracking model depends on: the keyframe features, the path and renderer, rig and mapper settings."""
    settings = {"keyframes": keyframe_fingerprint, "tracking": tracking.checksum,
                "rig": [params.tracking_cameras, params.tracking_width, params.tracking_height,
                        params.tracking_hfov_deg],
                "features": params.tracking_max_num_features, "overlap": params.tracking_overlap,
                "mapper": [ABS_POSE_MIN_NUM_INLIERS, BA_GLOBAL_RATIO, BA_GLOBAL_MAX_ITERATIONS,
                           BA_LOCAL_MAX_ITERATIONS, KEYFRAME_INSTANT_WINDOW, CROSS_CAMERA_OVERLAP,
                           params.init_min_tri_angle_deg, params.seed]}
    return hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()


# ------------------------------------------------------------------ building


def _extract(database: Path, image_root: Path, names: list[str], intr: Intrinsics, max_features: int) -> None:
    """SIFT on ``names`` into ``database`` as one new PINHOLE camera, single-threaded."""
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    reader.camera_params = f"{intr.fx!r},{intr.fy!r},{intr.cx!r},{intr.cy!r}"
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = 1
    extraction.sift.max_num_features = max_features
    pycolmap.extract_features(database, image_root, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=reader, extraction_options=extraction, device=pycolmap.Device.cpu)


def match_pairs(keyframe_images: list[str], tracking: TrackingStream, rig: TrackingRig,
                params: QAParams) -> list[tuple[str, str]]:
    """The image pairs to match (see the module doc), sorted and without repeats."""
    n, cams = len(tracking.instants), rig.cameras
    pairs = set()
    for i in range(n):
        for j in range(i + 1, min(n, i + params.tracking_overlap + 1)):
            for c in range(cams):
                pairs.add((tracking_image(c, i), tracking_image(c, j)))
                if cams > 1 and j - i <= CROSS_CAMERA_OVERLAP:
                    pairs.add((tracking_image(c, i), tracking_image((c + 1) % cams, j)))
                    pairs.add((tracking_image((c + 1) % cams, i), tracking_image(c, j)))
    # A keyframe looks where camera 0 looks; its neighbours share the edges of its view.
    near = sorted({0, 1 % cams, (cams - 1) % cams})
    for k, (image, at) in enumerate(zip(keyframe_images, tracking.keyframe_instants)):
        for i in range(max(0, at - KEYFRAME_INSTANT_WINDOW), min(n, at + KEYFRAME_INSTANT_WINDOW + 1)):
            pairs.update((image, tracking_image(c, i)) for c in near)
        pairs.update((image, other) for other in keyframe_images[k + 1:k + 3])
    return sorted(pairs)


def build_database(keyframe_db: Path, database: Path, image_root: Path, stream_dir: Path, keyframe_images: list[str],
                   tracking: TrackingStream, params: QAParams) -> None:
    """Render the rig images, and extend a copy of the keyframe database with them, the rig and the matches."""
    rig = rig_from_params(params)
    shutil.rmtree(image_root, ignore_errors=True)
    image_root.mkdir(parents=True)
    for name in keyframe_images:  # the mapper reads every image below one folder
        shutil.copyfile(stream_dir / name, image_root / name)
    render = tracking.make_renderer(rig.intrinsics)
    for c in range(rig.cameras):
        (image_root / f"track/cam{c}").mkdir(parents=True)
        for i, pose in enumerate(tracking.instants):
            # Scratch files of the work folder (an interrupted run is caught by the fingerprint, written last),
            # so no atomic write, and fast compression: PNG's default takes as long as the rendering.
            Image.fromarray(render(pose @ rig.rig_from_cam(c)), mode="RGB").save(image_root / tracking_image(c, i),
                                                                                  format="PNG", compress_level=1)
    database.unlink(missing_ok=True)
    shutil.copyfile(keyframe_db, database)
    for c in range(rig.cameras):  # one camera per sensor, as COLMAP's rigs need
        _extract(database, image_root, [tracking_image(c, i) for i in range(len(tracking.instants))],
                 rig.intrinsics, params.tracking_max_num_features)
    sensors = [pycolmap.RigConfigCamera(ref_sensor=True, image_prefix="track/cam0/")]
    sensors += [pycolmap.RigConfigCamera(image_prefix=f"track/cam{c}/",
                                         cam_from_rig=pycolmap.Rigid3d(invert_pose(rig.rig_from_cam(c))[:3, :4]))
                for c in range(1, rig.cameras)]
    with pycolmap.Database.open(database) as db:
        pycolmap.apply_rig_config([pycolmap.RigConfig(cameras=sensors)], db)
    pairs_file = database.parent / "pairs.txt"
    fileio.write_text(pairs_file, "".join(f"{a} {b}\n" for a, b in match_pairs(keyframe_images, tracking, rig, params)))
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = 1
    pairing = pycolmap.ImportedPairingOptions()
    pairing.match_list_path = str(pairs_file)
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = params.seed
    pycolmap.match_image_pairs(database, matching_options=matching, pairing_options=pairing,
                               verification_options=verification, device=pycolmap.Device.cpu)


def map_tracking(database: Path, image_root: Path, out: Path,
                 params: QAParams) -> tuple[Optional[pycolmap.Reconstruction], int]:
    """Incremental mapping of keyframes and rig; (largest model by registered images or None, models)."""
    opts = pipeline_options(params)  # one thread, fixed seeds, known intrinsics
    opts.extract_colors = False
    opts.ba_refine_sensor_from_rig = False  # the rig is known exactly too
    opts.mapper.abs_pose_min_num_inliers = ABS_POSE_MIN_NUM_INLIERS
    opts.ba_global_frames_ratio = opts.ba_global_points_ratio = BA_GLOBAL_RATIO
    opts.ba_global_max_num_iterations = BA_GLOBAL_MAX_ITERATIONS
    opts.ba_local_max_num_iterations = BA_LOCAL_MAX_ITERATIONS
    out.mkdir(parents=True, exist_ok=True)
    pycolmap.set_random_seed(params.seed)
    models = pycolmap.incremental_mapping(database, image_root, out, options=opts)
    if not models:
        return None, 0
    best = max(sorted(models), key=lambda k: models[k].num_reg_images())  # ties: the lower index
    return models[best], len(models)


# ------------------------------------------------------------------ judging


def _rmse(errors: list[float]) -> Optional[float]:
    return float(math.sqrt(np.mean(np.square(errors)))) if errors else None


def tracking_qa(rec: Optional[pycolmap.Reconstruction], num_models: int, tracking: TrackingStream,
                given: dict[str, np.ndarray], keyframe_images: list[str],
                params: QAParams) -> tuple[TrackingQA, dict[str, TrackedFrame]]:
    """The numbers of ``TrackingQA`` and each keyframe's (by image name); ``given`` keyed by keyframe image name."""
    rig = rig_from_params(params)
    n = len(tracking.instants)
    registered = set() if rec is None else {rec.images[i].name for i in rec.reg_image_ids()}
    path = {tracking_image(0, i): tracking.instants[i] for i in range(n)}
    sim_path, aligned_path, _ = (None, {}, set()) if rec is None else align_to_given(rec, path, params)
    track_err = [100.0 * float(np.linalg.norm(p[:3, 3] - path[k][:3, 3])) for k, p in aligned_path.items()]
    instants_reg = sum(tracking_image(0, i) in registered for i in range(n))
    sim, aligned, inliers = (None, {}, set()) if rec is None else align_to_given(rec, given, params)
    pos = {k: 100.0 * float(np.linalg.norm(p[:3, 3] - given[k][:3, 3])) for k, p in aligned.items()}
    rot = {k: rotation_error_deg(p[:3, :3], given[k][:3, :3]) for k, p in aligned.items()}
    reg_keys = [k for k in keyframe_images if k in aligned]
    rpe = [relative_errors([given[a], given[b]], [aligned[a], aligned[b]]) for a, b in zip(reg_keys, reg_keys[1:])]
    ate = _rmse(track_err)
    fraction = instants_reg / n if n else 0.0
    why = []
    if fraction < params.min_registered_fraction:
        why.append(f"incremental mapping registered {instants_reg}/{n} tracking instants ({fraction:.2f} < "
                   f"{params.min_registered_fraction})")
    if ate is None:
        if instants_reg >= MIN_FRAMES:
            why.append("no similarity transform aligns the registered instants to the path")
    elif ate > params.max_tracking_ate_cm:
        why.append(f"the registered instants lie {ate:.1f} cm (RMSE) from the path after a Sim3 "
                   f"(> {params.max_tracking_ate_cm} cm)")
    keys_reg = sum(k in registered for k in keyframe_images)
    qa = TrackingQA(
        source=tracking.source, cameras=rig.cameras, width=rig.intrinsics.width, height=rig.intrinsics.height,
        hfov_deg=params.tracking_hfov_deg, instants=n, images=n * rig.cameras + len(keyframe_images),
        num_models=num_models, registered_instants=instants_reg, registered_instants_fraction=fraction,
        registered_images_fraction=len(registered) / (n * rig.cameras + len(keyframe_images)),
        tracking_ate_cm=ate, could_vouch=not why and ate is not None, why_not="; ".join(why),
        keyframes_registered=keys_reg, keyframes_registered_fraction=keys_reg / len(keyframe_images),
        sim3_inliers=len(inliers), sim3_scale=None if sim is None else float(sim.scale),
        scale_ratio=None if sim is None or sim_path is None else float(sim.scale / sim_path.scale),
        ate_cm=_rmse(list(pos.values())), max_position_error_cm=max(pos.values()) if pos else None,
        median_rotation_error_deg=float(np.median(list(rot.values()))) if rot else None,
        max_rotation_error_deg=max(rot.values()) if rot else None,
        rpe_translation_cm=float(np.mean([r[0] for r in rpe])) if rpe else None,
        rpe_rotation_deg=float(np.mean([r[1] for r in rpe])) if rpe else None, rpe_pairs=len(rpe))
    if not qa.could_vouch and not qa.why_not:
        qa.why_not = "the mapper registered too few instants to align"
    frames = {k: TrackedFrame(k in registered, pos.get(k), rot.get(k)) for k in keyframe_images}
    return qa, frames
