"""The pycolmap side of dataset QA: SIFT extraction and sequential matching into a feature database, the
database's verified matches, triangulation with the given poses (and its depth ratios), incremental mapping,
and the robust Sim3 alignment of the SfM cameras to the given ones with its pose and relative errors.

Poses are (4, 4) float64 ``world_from_cam`` (OpenCV camera axes, metres); COLMAP stores the inverse,
``cam_from_world``. Single-threaded with fixed seeds, so reruns agree.

COLMAP logs through glog straight to file descriptor 2 (hundreds of lines a stream, none of them through
Python's ``sys.stderr``); ``colmap_output_to`` sends them to a file for the duration of the pycolmap calls.
"""

from __future__ import annotations

import ctypes
import os
import sys
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator, Optional

import numpy as np
import pycolmap

from aclkit import fileio
from aclkit.conventions import Intrinsics, invert_pose, rotation_error_deg
from aclkit.fileio import FormatError
from aclkit.recipe import QAParams
from aclkit.scene_format import frame_paths

MIN_FRAMES = 3  # a similarity transform needs three centres; fewer frames cannot be checked

# Two-view configurations that COLMAP counts as geometrically verified.
_VERIFIED = {
    pycolmap.TwoViewGeometryConfiguration.CALIBRATED,
    pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED,
    pycolmap.TwoViewGeometryConfiguration.PLANAR,
    pycolmap.TwoViewGeometryConfiguration.PANORAMIC,
    pycolmap.TwoViewGeometryConfiguration.PLANAR_OR_PANORAMIC,
}


# ------------------------------------------------------------------- logging


def _flush_c_stdio() -> None:
    """Flush the C library's stdio buffers (native code's printf), so they land where they were written."""
    try:
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):  # no C library to load (not POSIX): nothing buffered there that we know of
        pass


@contextmanager
def colmap_output_to(path: Path) -> Iterator[None]:
    """Append everything written to file descriptors 1 and 2 inside the block to ``path``, then restore them.

    pycolmap's own settings cannot do it: glog's ``set_log_destination``
    makes files named by timestamp and process id and keeps them open for
    the process's life, and with the defaults (``logtostderr`` off,
    ``alsologtostderr`` on) glog writes every line both to stderr and to such
    a file in /tmp. So for the block glog logs to stderr only, and stderr
    (and stdout, for any native ``printf``) is the file. Python's own
    ``sys.stderr`` writes go there too for the block: keep Python logging
    that must reach the terminal outside it. Not thread-safe: the file
    descriptors are the process's.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    to_stderr_only = pycolmap.logging.logtostderr
    for stream in (sys.stdout, sys.stderr):
        if stream is not None:
            stream.flush()
    _flush_c_stdio()
    log_fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    saved = {}
    try:
        for fd in (1, 2):
            try:
                saved[fd] = os.dup(fd)
            except OSError:  # closed (a daemon's): nothing to restore, and nothing written there is seen
                continue
            os.dup2(log_fd, fd)
        pycolmap.logging.logtostderr = True
        yield
    finally:
        pycolmap.logging.logtostderr = to_stderr_only
        for stream in (sys.stdout, sys.stderr):
            if stream is not None:
                stream.flush()
        _flush_c_stdio()
        for fd, copy in saved.items():
            os.dup2(copy, fd)
            os.close(copy)
        os.close(log_fd)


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


def pipeline_options(params: QAParams) -> pycolmap.IncrementalPipelineOptions:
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
    return pycolmap.triangulate_points(rec, database, stream_dir, out, options=pipeline_options(params))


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
    models = pycolmap.incremental_mapping(database, stream_dir, out, options=pipeline_options(params))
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
    enter the fit, so orientations remain an independent check. Registered
    images without a given pose (a tracking stream's, when aligning the
    keyframes) take no part.
    """
    names = sorted(rec.images[i].name for i in rec.reg_image_ids() if rec.images[i].name in given)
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
