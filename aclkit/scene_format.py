"""Dataset format v1: one scene folder, and a dataset of scene folders.

``datasets/FORMAT.md`` is the written specification; this module is its only
reader and writer. Paths inside a scene folder are defined here once
(``SceneLayout``) and used by every stage.

A scene is *complete* only when ``manifest.json`` exists, lists a SHA-256 for
every other file in the folder and every checksum still matches. Stages write
their files atomically (``aclkit.fileio``) and the manifest last, so a killed
run never leaves a scene that looks complete.
"""

from __future__ import annotations

import math
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np
from PIL import Image

from aclkit import fileio
from aclkit.conventions import Intrinsics
from aclkit.fileio import FormatError

FORMAT_VERSION = 1
MANIFEST = "manifest.json"
FRAME_RE = re.compile(r"^frame-(\d{6})\.pose\.txt$")

# ROS map_server pixel values (trinary mode).
MAP_FREE = 254
MAP_OCCUPIED = 0
MAP_UNKNOWN = 205


# ------------------------------------------------------------------------ layout


PARTIAL_SUFFIX = ".partial"


def partial_folder(scene_dir: Path) -> Path:
    """The hidden folder a scene is built in before it gets its final name (``.<id>.partial``)."""
    return scene_dir.with_name(f".{scene_dir.name}{PARTIAL_SUFFIX}")


BUILD_FAILURE = "build_failure.json"  # in the partial folder: the stage that failed and why, until a rerun


def write_build_failure(scene_dir: Path, stage: str, reason: str) -> None:
    """Record in ``scene_dir``'s partial folder why its build stopped (read by reports; a rerun clears it).

    A failed first stage leaves the partial folder holding only this record:
    the next build starts that folder clean.
    """
    work = partial_folder(scene_dir)
    work.mkdir(parents=True, exist_ok=True)
    fileio.write_json(work / BUILD_FAILURE, {"scene": scene_dir.name, "stage": stage, "reason": reason})


def clear_build_failure(scene_dir: Path) -> None:
    (partial_folder(scene_dir) / BUILD_FAILURE).unlink(missing_ok=True)


def read_build_failure(scene_dir: Path) -> str | None:
    """"<stage>: <reason>" of the last failed build of ``scene_dir``, or None (never failed, or rerun since)."""
    path = partial_folder(scene_dir) / BUILD_FAILURE
    if not path.is_file():
        return None
    try:
        rec = fileio.read_json(path)
        return f"{rec['stage']}: {rec['reason']}"
    except (ValueError, KeyError, TypeError):
        return f"unreadable failure record {path}"


def scene_name(folder: Path) -> str:
    """The scene id of a scene folder or of its partial folder."""
    name = Path(folder).name
    if name.startswith(".") and name.endswith(PARTIAL_SUFFIX):
        return name[1:-len(PARTIAL_SUFFIX)]
    return name


@dataclass(frozen=True)
class SceneLayout:
    """Where each artefact lives inside one scene folder."""

    root: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))  # accept str paths too

    @property
    def name(self) -> str:
        """The scene's id: the folder name, also while the scene is built in its partial folder."""
        return scene_name(self.root)

    @property
    def metadata(self) -> Path:
        return self.root / "scene.yaml"

    @property
    def blend(self) -> Path:
        return self.root / "scene.blend"

    @property
    def mesh(self) -> Path:
        """Vertex-coloured triangle mesh (binary PLY), world frame, metres."""
        return self.root / "mesh" / "scene.ply"

    @property
    def mitsuba_scene(self) -> Path:
        return self.root / "mesh" / "scene.xml"

    @property
    def lit_mesh(self) -> Path:
        """The mesh with lit, display-referred colours (``pipeline.vertex_lighting``); its .json beside it."""
        return self.root / "mesh" / "scene_lit.ply"

    @property
    def traversable_map(self) -> Path:
        """ROS map_server YAML; its image sits beside it."""
        return self.root / "maps" / "traversable.yaml"

    @property
    def preview(self) -> Path:
        return self.root / "preview.png"

    def stream(self, name: str) -> Path:
        """A posed RGB-D stream, e.g. ``basis/seq-50cm-60deg``."""
        return self.root / "basis" / name

    @property
    def scan_plan(self) -> Path:
        """The planned basis scan: keyframe poses, sparse subset, coverage (JSON)."""
        return self.root / "basis" / "scan.json"

    @property
    def scene_model(self) -> Path:
        """Slot: TSDF-fused scene model (mesh + point cloud) from the basis stream."""
        return self.root / "model"

    @property
    def relocaliser(self) -> Path:
        """The forest relocaliser adapted to the dense basis stream (``policy.relocaliser.relocaliser`` .npz)."""
        return self.root / "relocaliser" / "model.npz"

    @property
    def uncertainty(self) -> Path:
        """Slot: camera- and world-driven uncertainty maps."""
        return self.root / "uncertainty"

    @property
    def test_starts(self) -> Path:
        """Slot: the stored test start poses."""
        return self.root / "test_starts.txt"

    @property
    def qa(self) -> Path:
        """Slot: QA reports (pycolmap validation)."""
        return self.root / "qa"

    @property
    def manifest(self) -> Path:
        return self.root / MANIFEST


def stream_name(translation_m: float, rotation_deg: float, sparse: bool = False) -> str:
    """Name of a keyframe stream by its thresholds, e.g. ``seq-50cm-60deg`` (``-sparse``: every other)."""
    return f"seq-{round(translation_m * 100)}cm-{round(rotation_deg)}deg" + ("-sparse" if sparse else "")


# ---------------------------------------------------------------------- metadata


ROOM_SHAPES = ("rectangle", "L", "corridor")


@dataclass
class RoomFootprint:
    """One room's floor in ``scene.yaml``: the rectangles [x0, y0, x1, y1] (metres, world frame) whose union
    is its floor, its counter-clockwise outline [[x, y], ...], its function ("bedroom", "living-kitchen",
    "corridor", ...) and a name; ``shape`` one of ROOM_SHAPES."""

    room: int
    name: str
    function: str
    shape: str
    area_m2: float
    rectangles: list[list[float]]
    polygon: list[list[float]]

    def validate(self, where: Path | str) -> "RoomFootprint":
        what = f"field 'room_footprints' room {self.room}"
        if self.shape not in ROOM_SHAPES:
            raise FormatError(where, f"{what}: shape {self.shape!r} is not one of {list(ROOM_SHAPES)}")
        if not self.rectangles:
            raise FormatError(where, f"{what}: no rectangles")
        for r in self.rectangles:
            if len(r) != 4 or not all(math.isfinite(float(v)) for v in r) or not (r[0] < r[2] and r[1] < r[3]):
                raise FormatError(where, f"{what}: rectangle {r} is not [x0, y0, x1, y1] with x0 < x1, y0 < y1")
        if len(self.polygon) < 4 or any(len(p) != 2 or not all(math.isfinite(float(v)) for v in p) for p in self.polygon):
            raise FormatError(where, f"{what}: polygon needs at least 4 finite [x, y] corners")
        return self


@dataclass
class SceneMetadata:
    """What ``scene.yaml`` holds. Areas in square metres, bounds in metres."""

    scene_id: str
    seed: int
    recipe: str
    generator: str  # name and version of what made the scene, e.g. "aclkit.pipeline 0.1.0"
    split: str = "unassigned"  # train | test | unassigned
    area_m2: float = 0.0
    rooms: int = 0
    bounds_min: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    bounds_max: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    object_counts: dict[str, int] = field(default_factory=dict)
    statistics: dict[str, Any] = field(default_factory=dict)  # stage-specific numbers
    format_version: int = FORMAT_VERSION
    room_footprints: list[RoomFootprint] = field(default_factory=list)  # procedural scenes; [] for imported meshes

    def validate(self, where: Path | str) -> "SceneMetadata":
        if not re.fullmatch(r"[A-Za-z0-9_.-]+", self.scene_id):
            raise FormatError(where, f"field 'scene_id': {self.scene_id!r} is not a safe folder name")
        if self.format_version != FORMAT_VERSION:
            raise FormatError(where, f"field 'format_version': {self.format_version}, this reader knows {FORMAT_VERSION}")
        if self.split not in ("train", "val", "test", "unassigned"):  # aclkit.recipe.SPLITS + unassigned
            raise FormatError(where, f"field 'split': {self.split!r} is not train, val, test or unassigned")
        if not (math.isfinite(self.area_m2) and self.area_m2 >= 0):
            raise FormatError(where, f"field 'area_m2': {self.area_m2} is not a non-negative number")
        for name in ("bounds_min", "bounds_max"):
            v = getattr(self, name)
            if len(v) != 3 or not all(math.isfinite(float(x)) for x in v):
                raise FormatError(where, f"field '{name}': expected 3 finite numbers, got {v}")
        for fp in self.room_footprints:
            fp.validate(where)
        if self.room_footprints and [fp.room for fp in self.room_footprints] != list(range(len(self.room_footprints))):
            raise FormatError(where, "field 'room_footprints': rooms must be numbered 0, 1, ... in order")
        if self.room_footprints and self.rooms and len(self.room_footprints) != self.rooms:
            raise FormatError(where, f"field 'room_footprints': {len(self.room_footprints)} footprints for "
                                     f"{self.rooms} rooms")
        return self


def write_metadata(layout: SceneLayout, meta: SceneMetadata) -> None:
    meta.validate(layout.metadata)
    fileio.write_yaml(layout.metadata, asdict(meta))


def read_metadata(layout: SceneLayout) -> SceneMetadata:
    path = layout.metadata
    data = fileio.read_yaml(path)
    if not isinstance(data, dict):
        raise FormatError(path, "expected a mapping")
    known = set(SceneMetadata.__dataclass_fields__)
    unknown = sorted(set(data) - known)
    if unknown:
        raise FormatError(path, f"unknown field(s) {unknown}")
    for required in ("scene_id", "seed", "recipe", "generator"):
        if required not in data:
            raise FormatError(path, f"missing field '{required}'")
    try:
        footprints = data.pop("room_footprints", None) or []
        if not isinstance(footprints, list) or not all(isinstance(fp, dict) for fp in footprints):
            raise FormatError(path, "field 'room_footprints': expected a list of mappings")
        meta = SceneMetadata(**data, room_footprints=[RoomFootprint(**fp) for fp in footprints])
    except TypeError as e:
        raise FormatError(path, str(e)) from e
    return meta.validate(path)


# -------------------------------------------------------------------- intrinsics


def write_intrinsics(path: Path | str, intr: Intrinsics) -> None:
    """``intrinsics.yaml``: width, height, fx, fy, cx, cy (pixels)."""
    fileio.write_yaml(path, asdict(intr))


def read_intrinsics(path: Path | str) -> Intrinsics:
    data = fileio.read_yaml(path)
    names = ("width", "height", "fx", "fy", "cx", "cy")
    if not isinstance(data, dict) or set(data) != set(names):
        raise FormatError(path, f"expected exactly the fields {list(names)}, got {data!r}")
    try:
        return Intrinsics(**{k: (int(data[k]) if k in ("width", "height") else float(data[k])) for k in names})
    except (TypeError, ValueError) as e:
        raise FormatError(path, str(e)) from e


# ----------------------------------------------------------------------- frames


@dataclass
class Frame:
    """One posed RGB-D frame. color (H, W, 3) uint8; depth (H, W) float32 m, 0 = invalid."""

    name: str  # "frame-000000"
    color: np.ndarray
    depth: np.ndarray
    world_from_cam: np.ndarray


def frame_name(index: int) -> str:
    return f"frame-{index:06d}"


def frame_paths(stream_dir: Path, name: str) -> dict[str, Path]:
    return {
        "color": stream_dir / f"{name}.color.png",
        "depth_exr": stream_dir / f"{name}.depth.exr",
        "depth_png": stream_dir / f"{name}.depth.png",
        "pose": stream_dir / f"{name}.pose.txt",
    }


def write_frame(stream_dir: Path | str, frame: Frame) -> None:
    """Write the four files of a frame; the pose last, so a frame with a pose is whole."""
    stream_dir = Path(stream_dir)
    p = frame_paths(stream_dir, frame.name)
    if frame.color.shape[:2] != frame.depth.shape:
        raise FormatError(p["color"], f"colour {frame.color.shape[:2]} and depth {frame.depth.shape} sizes differ")
    fileio.write_color_png(p["color"], frame.color)
    fileio.write_depth_exr(p["depth_exr"], frame.depth)
    fileio.write_depth_png(p["depth_png"], fileio.depth_to_mm(frame.depth))
    fileio.write_pose(p["pose"], frame.world_from_cam)


def list_frames(stream_dir: Path | str) -> list[str]:
    """Sorted frame names that have a pose file in ``stream_dir``."""
    stream_dir = Path(stream_dir)
    if not stream_dir.is_dir():
        raise FormatError(stream_dir, "stream folder not found")
    return sorted(f"frame-{m.group(1)}" for f in stream_dir.iterdir() if (m := FRAME_RE.match(f.name)))


def read_frame(stream_dir: Path | str, name: str, intr: Intrinsics | None = None) -> Frame:
    """Read one frame (depth from the EXR); checks sizes against ``intr`` when given."""
    p = frame_paths(Path(stream_dir), name)
    shape = None if intr is None else (intr.height, intr.width)
    color = fileio.read_color(p["color"], shape)
    depth = fileio.read_depth_exr(p["depth_exr"], color.shape[:2])
    pose = fileio.read_pose(p["pose"])
    return Frame(name, color, depth, pose)


def read_stream(stream_dir: Path | str) -> tuple[Intrinsics, list[Frame]]:
    stream_dir = Path(stream_dir)
    intr = read_intrinsics(stream_dir / "intrinsics.yaml")
    return intr, [read_frame(stream_dir, n, intr) for n in list_frames(stream_dir)]


# -------------------------------------------------------------- traversable map


@dataclass
class TraversableMap:
    """A 2D grid on the floor plane; ``free[i, j]`` for row i (from +y, top) and column j.

    ROS map_server convention: ``origin`` is the world (x, y) of the lower-left
    corner of the lower-left cell; ``resolution`` is metres per cell; image
    row 0 is the top (largest y).
    """

    free: np.ndarray  # (H, W) bool
    resolution: float  # metres / cell
    origin: tuple[float, float]  # world x, y of the lower-left corner

    @property
    def shape(self) -> tuple[int, int]:
        return self.free.shape

    def world_to_cell(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) world x, y -> (N, 2) integer (row, col); may fall outside the grid."""
        xy = np.atleast_2d(xy)
        col = np.floor((xy[:, 0] - self.origin[0]) / self.resolution).astype(np.int64)
        row_from_bottom = np.floor((xy[:, 1] - self.origin[1]) / self.resolution).astype(np.int64)
        return np.stack([self.free.shape[0] - 1 - row_from_bottom, col], axis=-1)

    def cell_to_world(self, rc: np.ndarray) -> np.ndarray:
        """(N, 2) (row, col) -> (N, 2) world x, y of the cell centres."""
        rc = np.atleast_2d(rc)
        x = self.origin[0] + (rc[:, 1] + 0.5) * self.resolution
        y = self.origin[1] + (self.free.shape[0] - 1 - rc[:, 0] + 0.5) * self.resolution
        return np.stack([x, y], axis=-1)

    def is_free(self, xy: np.ndarray) -> np.ndarray:
        """(N,) bool: inside the grid and on a free cell."""
        rc = self.world_to_cell(xy)
        h, w = self.free.shape
        inside = (rc[:, 0] >= 0) & (rc[:, 0] < h) & (rc[:, 1] >= 0) & (rc[:, 1] < w)
        out = np.zeros(len(rc), dtype=bool)
        out[inside] = self.free[rc[inside, 0], rc[inside, 1]]
        return out


def write_traversable_map(yaml_path: Path | str, tmap: TraversableMap) -> None:
    """Write the PNG (free 254, occupied 0) and the map_server YAML beside it."""
    yaml_path = Path(yaml_path)
    free = np.asarray(tmap.free)
    if free.ndim != 2 or free.dtype != np.bool_:
        raise FormatError(yaml_path, f"traversable grid must be (H, W) bool, got {free.shape} {free.dtype}")
    if not (math.isfinite(tmap.resolution) and tmap.resolution > 0):
        raise FormatError(yaml_path, f"field 'resolution': {tmap.resolution} must be positive")
    png = yaml_path.with_suffix(".png")
    img = np.where(free, MAP_FREE, MAP_OCCUPIED).astype(np.uint8)
    with fileio.atomic_path(png) as tmp:
        Image.fromarray(img, mode="L").save(tmp, format="PNG")
    fileio.write_yaml(
        yaml_path,
        {
            "image": png.name,
            "mode": "trinary",
            "resolution": float(tmap.resolution),
            "origin": [float(tmap.origin[0]), float(tmap.origin[1]), 0.0],
            "negate": 0,
            "occupied_thresh": 0.65,
            "free_thresh": 0.196,
        },
    )


def read_traversable_map(yaml_path: Path | str) -> TraversableMap:
    yaml_path = Path(yaml_path)
    data = fileio.read_yaml(yaml_path)
    if not isinstance(data, dict):
        raise FormatError(yaml_path, "expected a mapping")
    for key in ("image", "resolution", "origin"):
        if key not in data:
            raise FormatError(yaml_path, f"missing field '{key}'")
    res = data["resolution"]
    if not isinstance(res, (int, float)) or not res > 0:
        raise FormatError(yaml_path, f"field 'resolution': {res!r} must be a positive number")
    origin = data["origin"]
    if not (isinstance(origin, list) and len(origin) == 3 and all(isinstance(v, (int, float)) for v in origin)):
        raise FormatError(yaml_path, f"field 'origin': expected [x, y, yaw], got {origin!r}")
    if origin[2] != 0:
        raise FormatError(yaml_path, "field 'origin': rotated maps (yaw != 0) are not supported")
    if data.get("negate", 0) != 0:
        raise FormatError(yaml_path, "field 'negate': only negate = 0 is supported")
    png = yaml_path.parent / data["image"]
    if not png.is_file():
        raise FormatError(png, "map image not found")
    with Image.open(png) as im:
        img = np.asarray(im.convert("L"))
    # map_server: occupancy p = (255 - v) / 255; free below free_thresh.
    free = (255 - img.astype(np.float64)) / 255.0 < float(data.get("free_thresh", 0.196))
    return TraversableMap(free, float(res), (float(origin[0]), float(origin[1])))


# ---------------------------------------------------------------------- manifest


def _scene_files(root: Path) -> Iterable[Path]:
    """The files a manifest lists: every file under ``root`` but the manifest and hidden ones (or in a hidden folder)."""
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root).parts
        if p.is_file() and p.name != MANIFEST and not any(part.startswith(".") for part in rel):
            yield p


def write_manifest(root: Path | str, extra: dict[str, Any] | None = None,
                   files: Iterable[Path] | None = None) -> dict[str, Any]:
    """Checksum every file under ``root`` (or just ``files``) and write ``manifest.json`` last.

    A manifest written with an explicit ``files`` list is *partial*: its
    verification does not flag other files (a dataset lists each scene's
    manifest, not every frame again).
    """
    root = Path(root)
    chosen = _scene_files(root) if files is None else files
    listed = {p.relative_to(root).as_posix(): {"sha256": fileio.sha256_file(p), "bytes": p.stat().st_size}
              for p in chosen}
    manifest = {"format_version": FORMAT_VERSION, "partial": files is not None, "files": listed, **(extra or {})}
    fileio.write_json(root / MANIFEST, manifest)
    return manifest


def verify_manifest(root: Path | str) -> list[str]:
    """Problems with the folder against its manifest; empty means complete and intact."""
    root = Path(root)
    path = root / MANIFEST
    if not path.is_file():
        return [f"{path}: no manifest (incomplete)"]
    try:
        manifest = fileio.read_json(path)
        files = manifest["files"]
    except (FormatError, KeyError, TypeError) as e:
        return [f"{path}: unreadable manifest: {e}"]
    problems = []
    for rel, entry in files.items():
        p = root / rel
        if not p.is_file():
            problems.append(f"{p}: listed in the manifest but missing")
        elif fileio.sha256_file(p) != entry.get("sha256"):
            problems.append(f"{p}: checksum differs from the manifest")
    if not manifest.get("partial", False):
        for p in _scene_files(root):
            if p.relative_to(root).as_posix() not in files:
                problems.append(f"{p}: not listed in the manifest")
        for p in fileio.find_temporaries(root):  # a complete folder holds none (datasets/FORMAT.md)
            problems.append(f"{p}: a temporary left by an interrupted write")
    return problems


def is_complete(root: Path | str) -> bool:
    return not verify_manifest(root)


def invalidate(root: Path | str) -> None:
    """Mark a folder incomplete before changing it (remove its manifest)."""
    (Path(root) / MANIFEST).unlink(missing_ok=True)
