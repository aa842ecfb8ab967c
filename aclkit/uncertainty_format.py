"""Readers and writers of a scene's uncertainty stage outputs (``<scene>/uncertainty/``, ``test_starts.txt``).

The stage itself lives in ``policy.scene_uncertainty.stage``; this module holds only
the file format (numpy, no renderer or relocaliser imports), so the
environment and the evaluation can read the maps cheaply. The written
specification is ``datasets/FORMAT.md``.

Files::

    uncertainty/lattice.npz         the pose lattice: relocaliser and camera-uncertainty results of every
                                    lattice node x heading (``PoseLattice``)
    uncertainty/camera_driven.npy   (H, W) float32 U_cd on the grid of maps/traversable.yaml, -1 off the map
    uncertainty/world_driven.npy    (P, 4) float32 x, y, z (world, metres), U_wd
    uncertainty/info.json           the stage's settings, statistics and timings (``read_start_distance``)
    test_starts.txt                 '#' comment lines, then one "x y yaw" (m, m, rad) per line

Every reader validates shape, dtype and value ranges and raises ``FormatError``
naming the file and the problem; every writer validates first and writes
atomically.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from aclkit import fileio
from aclkit.conventions import PlanarPose, wrap_yaw
from aclkit.fileio import FormatError
from aclkit.scene_format import SceneLayout, TraversableMap, read_traversable_map

LATTICE_FORMAT = "aclkit-pose-lattice"
# 2: optional stop-rule evidence (``LatticeStopEvidence``). Version-1 lattices still read (without it): they
# serve the paper's stop rule; a rule that needs the evidence names the file and asks for a rebuild.
# 3: the scene-model frames' errors (``model_error_*``), from which the stage computes U_cd as the paper does;
# the stop-rule evidence measured only where the reference overlap lets a rule that reads it fire.
LATTICE_VERSION = 3
READABLE_LATTICE_VERSIONS = (1, 2, 3)
LATTICE_FILE = "lattice.npz"
CAMERA_DRIVEN_FILE = "camera_driven.npy"
WORLD_DRIVEN_FILE = "world_driven.npy"
INFO_FILE = "info.json"
OFF_MAP = -1.0  # U_cd of a cell where the agent cannot be
MAX_HYPOTHESES = 4  # the relocaliser returns at most this many, best first
CU_NONE = 100.0  # camera uncertainty (deg and cm) of a missing estimate or a failed ICP


def uncertainty_dir(scene_dir: Path | str) -> Path:
    return SceneLayout(scene_dir).uncertainty


def lattice_path(scene_dir: Path | str) -> Path:
    return uncertainty_dir(scene_dir) / LATTICE_FILE


def camera_driven_path(scene_dir: Path | str) -> Path:
    return uncertainty_dir(scene_dir) / CAMERA_DRIVEN_FILE


def world_driven_path(scene_dir: Path | str) -> Path:
    return uncertainty_dir(scene_dir) / WORLD_DRIVEN_FILE


# ------------------------------------------------------------------ the pose lattice


@dataclass
class LatticeStopEvidence:
    """What the stop rules beyond the paper's read (``policy.camera_uncertainty.stop_rules.StopEvidence``), per frame.

    N nodes x K headings, R = MAX_HYPOTHESES - 1 rivals (hypotheses 1..3 of the frame).
    measured_below: the refined U_cu and the rivals were measured where hypothesis 0's U_cu (deg and cm)
        is strictly below this (the stop candidates of every rule with thresholds up to it) ...
    measured_min_overlap: ... and its reference overlap is at least this (0: whatever the overlap; lattice
        version 3 measures from the least overlap a rule that reads the evidence asks).
    reference_overlap, source_overlap: (N, K) float32 in [0, 1] of hypothesis 0's registration (0 when
        there is none or it failed).
    refined_deg, refined_cm: (N, K) float32 U_cu of hypothesis 0 on the refining ICP configuration; NaN
        where not measured, CU_NONE when it failed.
    rival_deg, rival_cm, rival_overlap: (N, K, R) float32 U_cu and reference overlap of hypothesis 1 + r;
        rival_separation_deg, rival_separation_cm: (N, K, R) float32 between its ICP-corrected pose and
        hypothesis 0's (inf when its ICP failed). NaN where not measured or no such hypothesis.
    """

    measured_below: float
    reference_overlap: np.ndarray
    source_overlap: np.ndarray
    refined_deg: np.ndarray
    refined_cm: np.ndarray
    rival_deg: np.ndarray
    rival_cm: np.ndarray
    rival_overlap: np.ndarray
    rival_separation_deg: np.ndarray
    rival_separation_cm: np.ndarray
    measured_min_overlap: float = 0.0

    ARRAYS = ("reference_overlap", "source_overlap", "refined_deg", "refined_cm", "rival_deg", "rival_cm",
              "rival_overlap", "rival_separation_deg", "rival_separation_cm")


def single_hypothesis_stop_evidence(n_hypotheses: np.ndarray, cu_deg: np.ndarray, cu_cm: np.ndarray,
                                    measured_below: float = 20.0) -> LatticeStopEvidence:
    """The evidence of a made-up lattice (toy and oracle scenes) with at most one hypothesis per frame: full
    overlaps and a refined U_cu equal to U_cu, so that every stop rule gives the paper rule's verdicts."""
    if np.any(n_hypotheses > 1):
        raise ValueError("single_hypothesis_stop_evidence: frames with several hypotheses need their rivals")
    n, k = n_hypotheses.shape
    measured = (cu_deg < measured_below) & (cu_cm < measured_below)
    overlap = (n_hypotheses > 0).astype(np.float32)
    rival = np.full((n, k, MAX_HYPOTHESES - 1), np.nan, np.float32)
    return LatticeStopEvidence(float(measured_below), overlap, overlap.copy(),
                               np.where(measured, cu_deg, np.nan).astype(np.float32),
                               np.where(measured, cu_cm, np.nan).astype(np.float32),
                               *(rival.copy() for _ in range(5)))


@dataclass
class PoseLattice:
    """Relocaliser results on a lattice of traversable positions x uniformly spaced headings.

    N nodes, K headings (yaw_k = 2 pi k / K, the ``PlanarPose`` yaw; camera
    at 1 m, level). Every lattice pose is rendered twice at the intrinsics of
    the scene's dense basis stream and each frame localised with the adapted
    relocaliser (``FAST_QUERY`` settings): from the world (the scene's fast
    renderer: what the camera would see there; every array but ``model_*``)
    and from the scene model D_scene fused from the basis stream (``model_*``:
    what the scene's own reconstruction predicts; the paper's U_cd frames).

    positions: (N, 2) float64 world x, y (metres) of the nodes.
    headings: (K,) float64 radians.
    spacing_m: lattice spacing (metres).
    hypotheses: (N, K, 4, 4, 4) float32 the relocaliser's ranked world_from_cam hypotheses (NaN past
        ``n_hypotheses``).
    n_hypotheses: (N, K) int8 in 0..4 (0 = no estimate).
    error_deg, error_cm: (N, K) float32 error of hypothesis 0 against the true pose (inf when none).
    cu_deg, cu_cm: (N, K) float32 camera uncertainty (colored-ICP relative pose) of hypothesis 0;
        100 when there is no estimate or the ICP failed.
    seen_wd_mean: optional (N, K) float32 mean U_wd of the world-driven points the frame sees
        (NaN when it sees none); used to measure the agreement of U_cd and U_wd.
    stop: optional ``LatticeStopEvidence`` (version 2; None: only the paper's stop rule can be replayed).
    model_error_deg, model_error_cm: optional (N, K) float32 error of hypothesis 0 of the frame rendered
        from the scene model (inf when it has no estimate; version 3).
    """

    positions: np.ndarray
    headings: np.ndarray
    spacing_m: float
    hypotheses: np.ndarray
    n_hypotheses: np.ndarray
    error_deg: np.ndarray
    error_cm: np.ndarray
    cu_deg: np.ndarray
    cu_cm: np.ndarray
    seen_wd_mean: np.ndarray | None = None
    stop: LatticeStopEvidence | None = None
    model_error_deg: np.ndarray | None = None
    model_error_cm: np.ndarray | None = None

    @property
    def n_nodes(self) -> int:
        return len(self.positions)

    @property
    def n_headings(self) -> int:
        return len(self.headings)

    def nearest(self, x: float, y: float, yaw: float) -> tuple[int, int]:
        """(node index, heading index) of the lattice pose nearest to (x, y, yaw): Euclidean in x, y;
        the heading whose yaw is closest (wrapped)."""
        d2 = (self.positions[:, 0] - x) ** 2 + (self.positions[:, 1] - y) ** 2
        k = self.n_headings
        return int(np.argmin(d2)), int(round(wrap_yaw(yaw) / (2.0 * math.pi / k))) % k

    @property
    def has_model_frames(self) -> bool:
        return self.model_error_deg is not None

    def success(self, cm: float = 5.0, deg: float = 5.0, frames: str = "world") -> np.ndarray:
        """(N, K) bool: hypothesis 0 of the ``frames`` ("world" or "model") within ``cm`` and ``deg`` of the
        truth (both strictly below)."""
        if frames == "world":
            return (self.error_cm < cm) & (self.error_deg < deg)
        if frames == "model":
            if not self.has_model_frames:
                raise ValueError("this lattice has no scene-model frames (a lattice before version 3)")
            return (self.model_error_cm < cm) & (self.model_error_deg < deg)
        raise ValueError(f"frames must be 'world' or 'model', got {frames!r}")

    def camera_driven(self, cm: float = 5.0, deg: float = 5.0, frames: str = "model") -> np.ndarray:
        """(N,) float64 U_cd of every node: 1 - the fraction of its K frames localised within cm / deg.
        ``frames="model"`` is the paper's U_cd (frames rendered from D_scene); "world" is the same from
        what the camera sees (the lattice's observations), for comparison and for made-up scenes."""
        return 1.0 - self.success(cm, deg, frames).mean(axis=1)


def check_lattice(lat: PoseLattice, where: Path | str) -> PoseLattice:
    """Validate shapes, dtypes and value ranges; FormatError naming ``where``."""
    def need(ok: bool, problem: str) -> None:
        if not ok:
            raise FormatError(where, problem)

    pos = np.asarray(lat.positions)
    need(pos.ndim == 2 and pos.shape[1] == 2 and len(pos) > 0,
         f"positions: expected (N, 2) with N >= 1, got {pos.shape}")
    need(bool(np.all(np.isfinite(pos))), "positions: not finite")
    n = len(pos)
    hd = np.asarray(lat.headings)
    need(hd.ndim == 1 and len(hd) > 0, f"headings: expected (K,) with K >= 1, got {hd.shape}")
    k = len(hd)
    need(bool(np.allclose(hd, 2.0 * np.pi * np.arange(k) / k, atol=1e-9)), "headings: expected 2 pi k / K")
    need(math.isfinite(lat.spacing_m) and lat.spacing_m > 0, f"spacing_m: {lat.spacing_m} must be positive")
    shapes = {"hypotheses": ((n, k, MAX_HYPOTHESES, 4, 4), np.float32), "n_hypotheses": ((n, k), np.int8),
              "error_deg": ((n, k), np.float32), "error_cm": ((n, k), np.float32),
              "cu_deg": ((n, k), np.float32), "cu_cm": ((n, k), np.float32)}
    if lat.seen_wd_mean is not None:
        shapes["seen_wd_mean"] = ((n, k), np.float32)
    need((lat.model_error_deg is None) == (lat.model_error_cm is None),
         "model_error_deg, model_error_cm: give both or neither")
    if lat.has_model_frames:
        shapes["model_error_deg"] = shapes["model_error_cm"] = ((n, k), np.float32)
    for name, (shape, dtype) in shapes.items():
        a = getattr(lat, name)
        need(isinstance(a, np.ndarray) and a.shape == shape and a.dtype == dtype,
             f"{name}: expected {shape} {np.dtype(dtype).name}, got "
             f"{getattr(a, 'shape', None)} {getattr(a, 'dtype', None)}")
    nh = lat.n_hypotheses
    need(bool(np.all((nh >= 0) & (nh <= MAX_HYPOTHESES))), f"n_hypotheses: values outside 0..{MAX_HYPOTHESES}")
    filled = np.arange(MAX_HYPOTHESES)[None, None, :] < nh[..., None]
    need(bool(np.all(np.isfinite(lat.hypotheses[filled]))), "hypotheses: a listed hypothesis is not finite")
    need(bool(np.all(np.isnan(lat.hypotheses[~filled]))), "hypotheses: slots past n_hypotheses must be NaN")
    none = nh == 0
    for name in ("error_deg", "error_cm"):
        a = getattr(lat, name)
        need(bool(np.all(np.isposinf(a[none]))), f"{name}: must be inf where there is no estimate")
        need(bool(np.all(np.isfinite(a[~none]) & (a[~none] >= 0))), f"{name}: must be finite and >= 0 for estimates")
    for name in ("cu_deg", "cu_cm"):
        a = getattr(lat, name)
        need(bool(np.all(np.isfinite(a) & (a >= 0) & (a <= CU_NONE))), f"{name}: values outside [0, {CU_NONE}]")
        need(bool(np.all(a[none] == CU_NONE)), f"{name}: must be {CU_NONE} where there is no estimate")
    if lat.seen_wd_mean is not None:
        s = lat.seen_wd_mean
        need(bool(np.all(np.isnan(s) | ((s >= 0) & (s <= 1)))), "seen_wd_mean: values outside [0, 1] (or NaN)")
    if lat.has_model_frames:
        for name in ("model_error_deg", "model_error_cm"):
            a = getattr(lat, name)
            need(bool(np.all(np.isposinf(a) | (np.isfinite(a) & (a >= 0)))),
                 f"{name}: must be >= 0, or inf where the frame has no estimate")
        need(bool(np.all(np.isposinf(lat.model_error_deg) == np.isposinf(lat.model_error_cm))),
             "model_error_deg, model_error_cm: inf in one but not the other")
    if lat.stop is not None:
        _check_stop_evidence(lat, where, need)
    return lat


def _check_stop_evidence(lat: PoseLattice, where: Path | str, need) -> None:
    st, (n, k) = lat.stop, lat.n_hypotheses.shape
    r = MAX_HYPOTHESES - 1
    need(math.isfinite(st.measured_below) and 0 < st.measured_below <= CU_NONE,
         f"stop.measured_below: {st.measured_below} must lie in (0, {CU_NONE}]")
    need(0.0 <= st.measured_min_overlap <= 1.0, f"stop.measured_min_overlap: {st.measured_min_overlap} "
                                                "must lie in [0, 1]")
    for name in LatticeStopEvidence.ARRAYS:
        a = getattr(st, name)
        shape = (n, k, r) if name.startswith("rival_") else (n, k)
        need(isinstance(a, np.ndarray) and a.shape == shape and a.dtype == np.float32,
             f"stop_{name}: expected {shape} float32, got {getattr(a, 'shape', None)} {getattr(a, 'dtype', None)}")
    for name in ("reference_overlap", "source_overlap", "rival_overlap"):
        a = getattr(st, name)
        need(bool(np.all(np.isnan(a) | ((a >= 0) & (a <= 1)))) and
             (name == "rival_overlap" or not np.isnan(a).any()), f"stop_{name}: values outside [0, 1]")
    measured = ((lat.cu_deg < st.measured_below) & (lat.cu_cm < st.measured_below)
                & (st.reference_overlap >= st.measured_min_overlap))
    for name in ("refined_deg", "refined_cm"):
        a = getattr(st, name)
        need(bool(np.all(np.isnan(a) == ~measured)), f"stop_{name}: must be given exactly where hypothesis 0's "
                                                     f"U_cu is below {st.measured_below} and its reference "
                                                     f"overlap at least {st.measured_min_overlap} (NaN elsewhere)")
        need(bool(np.all(np.isnan(a) | ((a >= 0) & (a <= CU_NONE)))), f"stop_{name}: values outside [0, {CU_NONE}]")
    has_rival = measured[..., None] & (np.arange(r)[None, None, :] < (lat.n_hypotheses[..., None] - 1))
    for name in ("rival_deg", "rival_cm", "rival_overlap", "rival_separation_deg", "rival_separation_cm"):
        a = getattr(st, name)
        need(bool(np.all(np.isnan(a) == ~has_rival)), f"stop_{name}: must be given exactly for the hypotheses "
                                                      "1.. of measured frames (NaN elsewhere)")
        need(bool(np.all(np.isnan(a) | (a >= 0))), f"stop_{name}: negative values")


def write_lattice(scene_dir: Path | str, lat: PoseLattice, meta: dict[str, Any]) -> Path:
    """Write ``uncertainty/lattice.npz`` atomically; ``meta`` (JSON) records the settings that made it."""
    path = lattice_path(scene_dir)
    check_lattice(lat, path)
    arrays = {"meta": np.array(json.dumps({"format": LATTICE_FORMAT, "version": LATTICE_VERSION, **meta})),
              "positions": np.asarray(lat.positions, np.float64), "headings": np.asarray(lat.headings, np.float64),
              "spacing_m": np.array(float(lat.spacing_m)), "hypotheses": lat.hypotheses,
              "n_hypotheses": lat.n_hypotheses, "error_deg": lat.error_deg, "error_cm": lat.error_cm,
              "cu_deg": lat.cu_deg, "cu_cm": lat.cu_cm}
    if lat.seen_wd_mean is not None:
        arrays["seen_wd_mean"] = lat.seen_wd_mean
    if lat.has_model_frames:
        arrays["model_error_deg"], arrays["model_error_cm"] = lat.model_error_deg, lat.model_error_cm
    if lat.stop is not None:
        arrays["stop_measured_below"] = np.array(float(lat.stop.measured_below))
        arrays["stop_measured_min_overlap"] = np.array(float(lat.stop.measured_min_overlap))
        arrays.update({f"stop_{name}": getattr(lat.stop, name) for name in LatticeStopEvidence.ARRAYS})
    fileio.write_npz(path, arrays, compressed=True)
    return path


def read_lattice_meta(scene_dir: Path | str) -> dict[str, Any]:
    """The settings record of ``uncertainty/lattice.npz`` (FormatError when missing or damaged)."""
    return _load_lattice(lattice_path(scene_dir))[1]


def read_lattice(scene_dir: Path | str) -> PoseLattice:
    """``uncertainty/lattice.npz`` of a scene, validated."""
    return _load_lattice(lattice_path(scene_dir))[0]


def _load_lattice(path: Path) -> tuple[PoseLattice, dict[str, Any]]:
    with fileio.read_npz(path, "pose lattice", "run the dataset's uncertainty stage") as z:
        meta = fileio.npz_meta(z, path, LATTICE_FORMAT, READABLE_LATTICE_VERSIONS, "a pose lattice")
        stop = None
        if "stop_measured_below" in z.files:
            stop = LatticeStopEvidence(float(z["stop_measured_below"]),
                                       *(z[f"stop_{name}"] for name in LatticeStopEvidence.ARRAYS),
                                       measured_min_overlap=float(z["stop_measured_min_overlap"])
                                       if "stop_measured_min_overlap" in z.files else 0.0)
        lat = PoseLattice(z["positions"], z["headings"], float(z["spacing_m"]), z["hypotheses"],
                          z["n_hypotheses"], z["error_deg"], z["error_cm"], z["cu_deg"], z["cu_cm"],
                          z["seen_wd_mean"] if "seen_wd_mean" in z.files else None, stop,
                          *((z["model_error_deg"], z["model_error_cm"]) if "model_error_deg" in z.files
                            else (None, None)))
    return check_lattice(lat, path), meta


# ----------------------------------------------------------- camera-driven map U_cd


def check_camera_driven(u: np.ndarray, tmap: TraversableMap, where: Path | str) -> np.ndarray:
    u = np.asarray(u)
    if u.dtype != np.float32 or u.shape != tmap.shape:
        raise FormatError(where, f"expected {tmap.shape} float32 (the traversable map's grid), got {u.shape} {u.dtype}")
    free = tmap.free
    on = u[free]
    if not np.all(np.isfinite(on) & (on >= 0) & (on <= 1)):
        raise FormatError(where, "U_cd must lie in [0, 1] on every traversable cell")
    if not np.all(u[~free] == OFF_MAP):
        raise FormatError(where, f"cells off the traversable area must hold {OFF_MAP}")
    return u


def write_camera_driven(scene_dir: Path | str, u: np.ndarray) -> Path:
    path = camera_driven_path(scene_dir)
    tmap = read_traversable_map(SceneLayout(scene_dir).traversable_map)
    check_camera_driven(u, tmap, path)
    with fileio.atomic_path(path) as tmp:
        np.save(tmp, u)
    return path


def read_camera_driven(scene_dir: Path | str) -> tuple[np.ndarray, TraversableMap]:
    """(H, W) float32 U_cd on the grid of maps/traversable.yaml (-1 off the traversable area) and that map."""
    path = camera_driven_path(scene_dir)
    tmap = read_traversable_map(SceneLayout(scene_dir).traversable_map)
    return check_camera_driven(_load_npy(path, "camera-driven map"), tmap, path), tmap


# ------------------------------------------------------------ world-driven points U_wd


def check_world_driven(points: np.ndarray, where: Path | str) -> np.ndarray:
    p = np.asarray(points)
    if p.dtype != np.float32 or p.ndim != 2 or p.shape[1] != 4 or len(p) == 0:
        raise FormatError(where, f"expected (P, 4) float32 x, y, z, U_wd with P >= 1, got {p.shape} {p.dtype}")
    if not np.all(np.isfinite(p)):
        raise FormatError(where, "not finite")
    if not np.all((p[:, 3] >= 0) & (p[:, 3] <= 1)):
        raise FormatError(where, "U_wd (column 3) must lie in [0, 1]")
    return p


def write_world_driven(scene_dir: Path | str, points: np.ndarray) -> Path:
    path = world_driven_path(scene_dir)
    check_world_driven(points, path)
    with fileio.atomic_path(path) as tmp:
        np.save(tmp, points)
    return path


def read_world_driven(scene_dir: Path | str) -> np.ndarray:
    """(P, 4) float32: world x, y, z (metres) of the scene-model points and their U_wd in [0, 1]."""
    path = world_driven_path(scene_dir)
    return check_world_driven(_load_npy(path, "world-driven point map"), path)


def _load_npy(path: Path, what: str) -> np.ndarray:
    if not path.is_file():
        raise FormatError(path, f"{what} not found (run the dataset's uncertainty stage)")
    try:
        return np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as e:
        raise FormatError(path, f"unreadable {what}: {e}") from e


# ------------------------------------------------------------------------ test starts


def write_test_starts(scene_dir: Path | str, poses: list[PlanarPose], comments: list[str] = ()) -> Path:
    """``test_starts.txt``: the comment lines (each prefixed '# '), then "x y yaw" per pose."""
    path = SceneLayout(scene_dir).test_starts
    if not poses:
        raise FormatError(path, "no test start poses to write")
    lines = [f"# {line}" for c in comments for line in c.splitlines()]
    lines += [f"{p.x:.6f} {p.y:.6f} {p.yaw:.6f}" for p in poses]
    fileio.write_text(path, "\n".join(lines) + "\n")
    return path


def read_test_starts(scene_dir: Path | str) -> list[PlanarPose]:
    """The stored test start poses of a scene (x, y in metres, yaw in radians)."""
    path = SceneLayout(scene_dir).test_starts
    if not path.is_file():
        raise FormatError(path, "test starts not found (run the dataset's uncertainty stage)")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise FormatError(path, f"unreadable: {e}") from e
    poses = []
    for i, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.split()
        if len(parts) != 3:
            raise FormatError(path, f"line {i}: expected 'x y yaw', got {s!r}")
        try:
            x, y, yaw = (float(v) for v in parts)
            poses.append(PlanarPose(x, y, yaw))
        except ValueError as e:
            raise FormatError(path, f"line {i}: {e}") from e
    if not poses:
        raise FormatError(path, "no poses")
    return poses


@dataclass(frozen=True)
class StartDistance:
    """How far the test starts had to be from every well-localised cell: the rule asks ``requested_m``
    (1 m); a scene easy almost everywhere relaxes it to ``used_m``."""

    requested_m: float
    used_m: float

    @property
    def relaxed(self) -> bool:
        return self.used_m < self.requested_m


def read_start_distance(scene_dir: Path | str) -> StartDistance | None:
    """The test starts' distance rule as the uncertainty stage recorded it; None for a scene whose
    ``uncertainty/info.json`` predates the record (or has none)."""
    path = uncertainty_dir(scene_dir) / INFO_FILE
    if not path.is_file():
        return None
    starts = fileio.read_json(path).get("test_starts", {})
    if "min_distance_used_m" not in starts:
        return None
    try:
        used = float(starts["min_distance_used_m"])
        # Scenes built before the requested distance was recorded used the rule's 1 m.
        requested = float(starts.get("min_distance_requested_m", 1.0))
    except (TypeError, ValueError) as e:
        raise FormatError(path, f"test_starts.min_distance_used_m / min_distance_requested_m must be numbers: {e}")
    return StartDistance(requested, used)
