"""Localise an RGB-D frame with the regressor, and the per-scene head cache.

Usage::

    encoder, _ = load_encoder(DEFAULT_ENCODER)
    head, report = fit_head(encoder, basis_frames, intr, HeadFitConfig())
    loc = RegressorLocaliser(encoder, head)
    hyps = loc.localise(color, depth, intr, rng)   # like Relocaliser.localise: up to 4, best first; [] = none

    loc = scene_localiser(scene_dir)   # the scene's head, fitted on first use and cached in the scene folder

Localisation: the encoder and head predict a world point for every output
cell (``policy.regressor.coordinates``: one original pixel per cell); the
cell's depth back-projects that pixel to a camera point; each valid cell
becomes one pixel with a single isotropic Gaussian mode (``mode_sigma_m``)
for the forest relocaliser's preemptive RANSAC
(``policy.relocaliser.ransac.preemptive_ransac``: Kabsch on three
correspondences, energy culling, Levenberg-Marquardt refinement). No
estimate ([]) when no more valid cells than one RANSAC batch remain.

Cache: ``<scene>/.regressor/head-<key>.pt`` (``HEAD_FOLDER``), ``key`` = 12 hex
digits of the head-fitting settings and the encoder's SHA-256
(``HeadFitConfig.key``); the file's ``meta`` records the basis stream it was
fitted on (name and a checksum of its frame names and poses) and the fit's
timings. A file whose settings, encoder or stream differ is not used: the head
is refitted and written atomically beside it. The folder is hidden, so the
scene's manifest (which lists every other file) stays valid.
"""

from __future__ import annotations

import functools
import hashlib
import logging
import math
from pathlib import Path
from typing import Any

import numpy as np
import torch

from aclkit import fileio
from aclkit.conventions import Intrinsics
from aclkit.fileio import FormatError
from aclkit.recipe import REPO_ROOT
from aclkit.scene_format import SceneLayout, list_frames, read_intrinsics, read_stream
from policy.regressor.coordinates import cell_camera_points, cell_grid, encoder_input, working_size
from policy.regressor.head_fitting import fit_head
from policy.regressor.network import Encoder, Head, load_encoder, load_head, save_head
from policy.regressor.settings import HeadFitConfig, LocaliserConfig, plain
from policy.relocaliser.leaves import Modes
from policy.relocaliser.ransac import Hypothesis, preemptive_ransac
from policy.relocaliser.relocaliser import numba_threads

log = logging.getLogger("aclkit.policy.regressor")

DEFAULT_ENCODER = REPO_ROOT / "policy" / "artifacts" / "regressor-encoder-acl3.pt"
HEAD_FOLDER = ".regressor"


def single_modes(points: np.ndarray, colours: np.ndarray, sigma_m: float) -> Modes:
    """A mode table with one isotropic Gaussian mode (standard deviation ``sigma_m``) per point, in order."""
    n = len(points)
    inv = np.zeros((n, 3, 3), np.float32)
    inv[:, [0, 1, 2], [0, 1, 2]] = 1.0 / sigma_m ** 2
    log_norm = np.full(n, -1.5 * math.log(2 * math.pi) - 3 * math.log(sigma_m), np.float32)
    return Modes(np.arange(n + 1, dtype=np.int64), np.ascontiguousarray(points, np.float32), inv, log_norm,
                 np.ascontiguousarray(colours, np.uint8), np.ones(n, np.int32))


class RegressorLocaliser:
    """The encoder and a scene's head with the query settings; ``localise`` as ``Relocaliser.localise``."""

    def __init__(self, encoder: Encoder, head: Head, config: LocaliserConfig = LocaliserConfig()):
        if head.feature_dim != encoder.config.feature_dim:
            raise ValueError(f"head reads {head.feature_dim} features, the encoder gives {encoder.config.feature_dim}")
        self.encoder = encoder.eval()
        self.head = head.eval()
        self.config = config

    def predict(self, color: np.ndarray, intr: Intrinsics) -> tuple[np.ndarray, Any]:
        """(h, w, 3) float32 world points of the output cells, and their ``CellGrid``."""
        if color.shape[:2] != (intr.height, intr.width):
            raise ValueError(f"colour is {color.shape[:2]}, the intrinsics say {intr.height}x{intr.width}")
        work = working_size(intr.width, intr.height, self.encoder.config.image_height)
        old = torch.get_num_threads()
        torch.set_num_threads(self.config.threads)
        try:
            with torch.no_grad():
                x = encoder_input(color, self.encoder.config.input_mode, work)
                pred = self.head(self.encoder(x[None]))[0].permute(1, 2, 0).numpy()
        finally:
            torch.set_num_threads(old)
        return pred, cell_grid(intr.width, intr.height, work)

    def localise(self, color: np.ndarray, depth: np.ndarray, intr: Intrinsics,
                 rng: np.random.Generator) -> list[Hypothesis]:
        """Up to ``ransac.n_returned`` ranked ``world_from_cam`` hypotheses, best first; [] = no estimate."""
        if depth.shape != (intr.height, intr.width):
            raise ValueError(f"depth is {depth.shape}, the intrinsics say {intr.height}x{intr.width}")
        pred, grid = self.predict(color, intr)
        cam, valid = cell_camera_points(depth, intr, grid, self.config.max_depth_m)
        valid &= np.all(np.isfinite(pred), axis=-1)
        n = int(valid.sum())
        if n <= self.config.ransac.batch_size:
            return []
        colours = color[grid.v, grid.u][valid]
        modes = single_modes(pred[valid], colours, self.config.mode_sigma_m)
        with numba_threads(self.config.threads):
            return preemptive_ransac(cam[valid], colours, np.arange(n, dtype=np.int32)[:, None],
                                     np.ones(n, np.int32), modes, self.config.ransac, rng)


# ------------------------------------------------------------------ the per-scene cache


def basis_stream(scene_dir: Path | str) -> Path:
    """The scene's dense basis stream folder (``basis/scan.json``'s ``stream``)."""
    layout = SceneLayout(scene_dir)
    plan = fileio.read_json(layout.scan_plan)
    if not isinstance(plan, dict) or not isinstance(plan.get("stream"), str):
        raise FormatError(layout.scan_plan, "missing field 'stream' (the basis stream the head is fitted on)")
    return layout.stream(plan["stream"])


def stream_checksum(stream: Path) -> str:
    """SHA-256 of a stream's intrinsics, frame names and poses (what a refit must notice)."""
    h = hashlib.sha256()
    h.update((stream / "intrinsics.yaml").read_bytes())
    for name in list_frames(stream):
        h.update(name.encode())
        h.update((stream / f"{name}.pose.txt").read_bytes())
    return h.hexdigest()


def head_path(scene_dir: Path | str, fit: HeadFitConfig, encoder_sha256: str) -> Path:
    return Path(scene_dir) / HEAD_FOLDER / f"head-{fit.key(encoder_sha256)}.pt"


def cached_head(scene_dir: Path | str, encoder: Encoder, encoder_sha256: str, fit: HeadFitConfig,
                progress: bool = False) -> tuple[Head, dict[str, Any], bool]:
    """The scene's head for these settings: read from the cache, or fitted and written there.

    Returns (head, its meta, whether it was fitted now). FormatError naming the file when the scene has no
    basis stream or its frames are unreadable.
    """
    stream = basis_stream(scene_dir)
    read_intrinsics(stream / "intrinsics.yaml")  # a clear error before anything is fitted
    checksum = stream_checksum(stream)
    path = head_path(scene_dir, fit, encoder_sha256)
    # Evaluation workers reach a scene together: one fits, the others wait for its file and read it.
    with fileio.exclusive_lock(path.with_name(f".{path.stem}.lock")):
        return _read_or_fit_head(path, stream, checksum, encoder, encoder_sha256, fit, progress)


def _read_or_fit_head(path: Path, stream: Path, checksum: str, encoder: Encoder, encoder_sha256: str,
                      fit: HeadFitConfig, progress: bool) -> tuple[Head, dict[str, Any], bool]:
    if path.is_file():
        try:
            head, meta = load_head(path)
            if (meta.get("stream_sha256") == checksum and meta.get("encoder_sha256") == encoder_sha256
                    and meta.get("fit") == plain(fit)):
                return head, meta, False
            log.info("%s: cached head is for another stream, encoder or settings; refitting", path)
        except FormatError as e:
            log.warning("%s; refitting", e)
    intr, frames = read_stream(stream)
    if not frames:
        raise FormatError(stream, "basis stream has no frames: the regressor's head cannot be fitted")
    head, report = fit_head(encoder, frames, intr, fit, progress=progress)
    meta = {"key": fit.key(encoder_sha256), "fit": plain(fit), "encoder_sha256": encoder_sha256,
            "stream": stream.name, "stream_sha256": checksum, "report": report.to_dict()}
    save_head(path, head, meta)
    log.info("%s: head fitted in %.1f s (%d frames, buffer %d)", path, report.total_s, report.frames, report.buffer)
    return head, meta, True


@functools.lru_cache(maxsize=4)
def _encoder(path: str, mtime_ns: int) -> tuple[Encoder, str]:
    encoder, _ = load_encoder(path)
    return encoder, fileio.sha256_file(path)


def shared_encoder(path: Path | str = DEFAULT_ENCODER) -> tuple[Encoder, str]:
    """The encoder at ``path`` and its SHA-256, loaded once per process (reloaded when the file changes)."""
    p = Path(path)
    if not p.is_file():
        raise FormatError(p, "regressor encoder not found (train it: `make regressor-encoder`)")
    return _encoder(str(p.resolve()), p.stat().st_mtime_ns)


@functools.lru_cache(maxsize=8)
def _scene_localiser(scene_dir: str, encoder_path: str, mtime_ns: int, fit: HeadFitConfig,
                     config: LocaliserConfig) -> RegressorLocaliser:
    encoder, sha = _encoder(encoder_path, mtime_ns)
    head, _, _ = cached_head(scene_dir, encoder, sha, fit)
    return RegressorLocaliser(encoder, head, config)


def scene_localiser(scene_dir: Path | str, encoder_path: Path | str = DEFAULT_ENCODER,
                    fit: HeadFitConfig = HeadFitConfig(),
                    config: LocaliserConfig = LocaliserConfig()) -> RegressorLocaliser:
    """The scene's localiser (its head from the cache, fitted on first use), shared within the process."""
    p = Path(encoder_path)
    if not p.is_file():
        raise FormatError(p, "regressor encoder not found (train it: `make regressor-encoder`)")
    return _scene_localiser(str(Path(scene_dir).resolve()), str(p.resolve()), p.stat().st_mtime_ns, fit, config)
