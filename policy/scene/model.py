"""The scene model D_scene: a TSDF fused from the posed basis stream (Open3D).

Only the basis stream's frames go in, so the model is the partial one a user
would really have: surfaces the stream never saw are absent. It is exported
into the scene's ``model/`` slot (``SceneLayout.scene_model``) as

* ``mesh.ply``: vertex-coloured triangle mesh, world frame, metres;
* ``points.ply``: coloured point cloud (the TSDF's surface points);
* ``model.json``: the settings and frames that made it.

Both PLY files are written in a canonical order (``canonical_mesh``,
``canonical_points``): Open3D's extraction walks its hash map in an order that
depends on thread scheduling, so the same frames would otherwise give the same
vertices in another order, other checksums and, downstream, another U_wd
sample (it draws points by index).

Fusion uses Open3D's tensor VoxelBlockGrid (a sparse, hashed TSDF: the
"scalable" volume). Pixel convention: ``aclkit.conventions.Intrinsics`` puts
pixel centres at integer + 0.5; Open3D puts them at integers, so its
principal point is ``(cx - 0.5, cy - 0.5)``. Depth rendering casts our own pixel-centre rays
(z = 1 in the camera), so the hit distance is planar z-depth.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

from aclkit import fileio
from aclkit.conventions import Intrinsics, invert_pose
from aclkit.scene_format import Frame, SceneLayout

log = logging.getLogger("aclkit.policy.scene_model")

MESH_NAME = "mesh.ply"
POINTS_NAME = "points.ply"
INFO_NAME = "model.json"


@dataclass(frozen=True)
class FusionConfig:
    """TSDF fusion settings.

    voxel_size: metres (default 1.5 cm). sdf_trunc: truncation distance in
    metres; None = 4 voxels. depth_max: depths beyond this (metres) are not
    fused (Kinect depth is unreliable far away). depth_min: nearer depths are
    ignored. min_weight: a voxel needs this many observations to be exported
    (1 keeps everything the stream saw once). block_resolution: voxels per
    block edge of Open3D's sparse grid.
    """

    voxel_size: float = 0.015
    sdf_trunc: float | None = None
    depth_max: float = 4.0
    depth_min: float = 0.1
    min_weight: float = 1.0
    block_resolution: int = 8

    def __post_init__(self) -> None:
        if not self.voxel_size > 0:
            raise ValueError(f"FusionConfig.voxel_size must be positive, got {self.voxel_size}")
        if self.sdf_trunc is not None and not self.sdf_trunc > 0:
            raise ValueError(f"FusionConfig.sdf_trunc must be positive, got {self.sdf_trunc}")
        if not self.depth_max > self.depth_min >= 0:
            raise ValueError(f"FusionConfig: need depth_max > depth_min >= 0, got {self.depth_max}, {self.depth_min}")
        if not self.min_weight > 0 or self.block_resolution < 2:
            raise ValueError("FusionConfig: min_weight must be positive and block_resolution >= 2")

    @property
    def truncation(self) -> float:
        return self.sdf_trunc if self.sdf_trunc is not None else 4.0 * self.voxel_size


def open3d_K(intr: Intrinsics):
    """Open3D (3, 3) float64 intrinsics tensor: principal point shifted by half a pixel."""
    import open3d.core as o3c

    K = intr.K.copy()
    K[0, 2] -= 0.5
    K[1, 2] -= 0.5
    return o3c.Tensor(K, o3c.float64)


def _prepared(frame: Frame, intr: Intrinsics, config: FusionConfig) -> np.ndarray | None:
    """Depth (H, W) float32 with out-of-range values zeroed, or None when the frame must be skipped."""
    pose = np.asarray(frame.world_from_cam, dtype=np.float64)
    if not np.all(np.isfinite(pose)):
        log.warning("%s: pose is not finite; not fused", frame.name)
        return None
    if frame.depth.shape != (intr.height, intr.width) or frame.color.shape[:2] != frame.depth.shape:
        raise ValueError(f"{frame.name}: colour {frame.color.shape} / depth {frame.depth.shape} do not match "
                         f"intrinsics {intr.height}x{intr.width}")
    depth = np.nan_to_num(np.asarray(frame.depth, dtype=np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    depth = np.where((depth >= config.depth_min) & (depth <= config.depth_max), depth, 0.0).astype(np.float32)
    if not np.any(depth > 0):
        log.warning("%s: no valid depth; not fused", frame.name)
        return None
    return np.ascontiguousarray(depth)


def fuse(frames: list[Frame], intr: Intrinsics, config: FusionConfig | None = None):
    """Integrate posed RGB-D frames into an Open3D VoxelBlockGrid; returns (grid, frame names used).

    ``fuse_frames`` over frames already in memory.
    """
    frames = list(frames)
    return fuse_frames(frames.__getitem__, len(frames), intr, config)


def fuse_frames(load: Callable[[int], Frame], count: int, intr: Intrinsics, config: FusionConfig | None = None,
                progress: Callable[[Iterable[int]], Iterable[int]] | None = None):
    """Integrate the ``count`` posed RGB-D frames ``load(0) .. load(count - 1)`` into an Open3D VoxelBlockGrid;
    returns (grid, frame names used).

    Two passes, each loading one frame at a time (a long real sequence need not fit in memory): the first
    collects the voxel blocks the frames touch, so the grid (whose block storage Open3D allocates up front)
    is sized to the scene and not to a guess; the second integrates. Frames with a non-finite pose or no
    valid depth in range (0 is invalid) are skipped. ``progress`` wraps each pass's range of indices (e.g.
    tqdm). (Open3D 0.20's legacy ScalableTSDFVolume integrates nothing on this stack, hence the tensor API.)
    """
    import open3d as o3d
    import open3d.core as o3c

    config = config or FusionConfig()
    wrap = progress or (lambda it: it)
    cpu = o3c.Device("CPU:0")
    K = open3d_K(intr)
    mult = config.truncation / config.voxel_size

    def grid(attrs: tuple[str, ...], channels: tuple[int, ...], blocks: int):
        return o3d.t.geometry.VoxelBlockGrid(
            attr_names=attrs, attr_dtypes=tuple(o3c.float32 for _ in attrs), attr_channels=channels,
            voxel_size=config.voxel_size, block_resolution=config.block_resolution, block_count=blocks, device=cpu)

    def prepared(i: int):
        frame = load(i)
        depth = _prepared(frame, intr, config)
        if depth is None:
            return frame, None, None
        extrinsic = o3c.Tensor(invert_pose(frame.world_from_cam), o3c.float64)
        return frame, o3d.t.geometry.Image(o3c.Tensor(depth)), extrinsic

    probe = grid(("tsdf", "weight"), (1, 1), 16)
    coords: dict[int, np.ndarray] = {}
    for i in wrap(range(count)):
        _, d, ext = prepared(i)
        if d is not None:
            coords[i] = probe.compute_unique_block_coordinates(d, K, ext, depth_scale=1.0, depth_max=config.depth_max,
                                                               trunc_voxel_multiplier=mult).numpy()
    if not coords:
        return None, []
    n_blocks = len(np.unique(np.concatenate(list(coords.values())), axis=0))
    vbg = grid(("tsdf", "weight", "color"), (1, 1, 3), max(1024, int(1.25 * n_blocks)))
    used = []
    for i in wrap(sorted(coords)):
        frame, d, ext = prepared(i)
        color = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(frame.color, dtype=np.float32) / 255.0))
        vbg.integrate(o3c.Tensor(coords[i]), d, color, K, ext, depth_scale=1.0, depth_max=config.depth_max,
                      trunc_voxel_multiplier=mult)
        used.append(frame.name)
    return vbg, used


def _canonical_order(rows: np.ndarray, key: np.ndarray) -> np.ndarray:
    """The order sorting ``rows`` (N, K) by the uint64 ``key`` (N,), rows of equal key by their values
    (lexicographically): it depends only on the set of rows, not on the order they come in."""
    order = np.argsort(key)
    k = key[order]
    tie = k[1:] == k[:-1]
    if tie.any():  # the runs of equal keys, each sorted by its rows' values
        members = np.flatnonzero(np.r_[tie, False] | np.r_[False, tie])
        run = np.cumsum(np.r_[True, ~tie])[members]
        sub = order[members]
        order[members] = sub[np.lexsort(tuple(rows[sub].T[::-1]) + (run,))]
    return order


def _position_key(xyz: np.ndarray, bits: int = 21) -> np.ndarray:
    """uint64 of positions (N, 3) quantised to ``bits`` per axis over their bounding box, x most significant."""
    lo = xyz.min(axis=0)
    extent = np.maximum(xyz.max(axis=0) - lo, 1e-12)
    q = np.floor((xyz - lo) / extent * ((1 << bits) - 1)).astype(np.uint64)
    return (q[:, 0] << np.uint64(2 * bits)) | (q[:, 1] << np.uint64(bits)) | q[:, 2]


def _sorted_rows(columns: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(order, first) of the rows of the side-by-side ``columns`` (the first the (N, 3) positions):
    ``order`` sorts them by quantised position, ties by their exact values (position, then the other
    columns); ``first[i]`` is False where sorted row i equals row i - 1."""
    rows = np.column_stack([np.asarray(c, dtype=np.float64) for c in columns])
    if len(rows) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=bool)
    key = _position_key(rows[:, :3])
    order = _canonical_order(rows, key)
    first = np.ones(len(rows), dtype=bool)
    tie = np.flatnonzero(key[order[1:]] == key[order[:-1]]) + 1  # equal rows have equal keys
    first[tie] = (rows[order[tie]] != rows[order[tie - 1]]).any(axis=1)
    return order, first


def canonical_mesh(mesh):
    """The legacy TriangleMesh in a canonical order that depends only on its geometry, not on how it was extracted.

    Vertices sorted by position (quantised to 21 bits an axis over the bounding
    box, x first; equal ones by their exact position, normal and colour),
    exact duplicates (same position, normal and colour; TSDF zeros on voxel
    corners make them) merged; each triangle re-indexed and rotated to its
    lexicographically smallest rotation (winding kept), the triangles sorted.
    No triangle is dropped. The same surface therefore gives the same bytes.
    """
    import open3d as o3d

    v = np.asarray(mesh.vertices)
    attrs = [v] + [a for a in (np.asarray(mesh.vertex_normals), np.asarray(mesh.vertex_colors)) if len(a) == len(v)]
    order, first = _sorted_rows(attrs)
    new_index = np.empty(len(v), dtype=np.int64)
    new_index[order] = np.cumsum(first) - 1
    keep = order[first]
    given = new_index.astype(np.int32)[np.asarray(mesh.triangles).reshape(-1, 3)]
    tris = given.copy()
    for k in (1, 2):  # the smallest of (a, b, c), (b, c, a), (c, a, b): the winding is kept
        t = np.roll(given, -k, axis=1)
        less = (t[:, 0] < tris[:, 0]) | ((t[:, 0] == tris[:, 0]) & (
            (t[:, 1] < tris[:, 1]) | ((t[:, 1] == tris[:, 1]) & (t[:, 2] < tris[:, 2]))))
        tris[less] = t[less]
    key = (tris[:, 0].astype(np.uint64) << np.uint64(32)) | tris[:, 1].astype(np.uint64)
    tris = tris[_canonical_order(tris, key)]
    out = o3d.geometry.TriangleMesh()
    out.vertices = o3d.utility.Vector3dVector(v[keep])
    if mesh.has_vertex_normals():
        out.vertex_normals = o3d.utility.Vector3dVector(np.asarray(mesh.vertex_normals)[keep])
    if mesh.has_vertex_colors():
        out.vertex_colors = o3d.utility.Vector3dVector(np.asarray(mesh.vertex_colors)[keep])
    out.triangles = o3d.utility.Vector3iVector(tris)
    return out


def canonical_points(points):
    """The legacy PointCloud with its points sorted like ``canonical_mesh``'s vertices (none merged)."""
    import open3d as o3d

    p = np.asarray(points.points)
    attrs = [p] + [a for a in (np.asarray(points.normals), np.asarray(points.colors)) if len(a) == len(p)]
    order, _ = _sorted_rows(attrs)
    out = o3d.geometry.PointCloud()
    out.points = o3d.utility.Vector3dVector(p[order])
    if points.has_normals():
        out.normals = o3d.utility.Vector3dVector(np.asarray(points.normals)[order])
    if points.has_colors():
        out.colors = o3d.utility.Vector3dVector(np.asarray(points.colors)[order])
    return out


def build_scene_model(frames: Iterable[Frame], intr: Intrinsics, out_dir: Path | str,
                      config: FusionConfig | None = None) -> dict[str, Any]:
    """Fuse the basis stream and write mesh, point cloud and info into ``out_dir``; returns the info.

    Raises ValueError when no frame could be fused (nothing to export).
    """
    import open3d as o3d

    config = config or FusionConfig()
    out_dir = Path(out_dir)
    vbg, used = fuse(list(frames), intr, config)
    if not used:
        raise ValueError("no frame with a finite pose and valid depth: no scene model to build")
    mesh = vbg.extract_triangle_mesh(weight_threshold=config.min_weight).to_legacy()
    points = vbg.extract_point_cloud(weight_threshold=config.min_weight).to_legacy()
    mesh.vertex_colors = o3d.utility.Vector3dVector(np.clip(np.asarray(mesh.vertex_colors), 0.0, 1.0))
    points.colors = o3d.utility.Vector3dVector(np.clip(np.asarray(points.colors), 0.0, 1.0))
    mesh, points = canonical_mesh(mesh), canonical_points(points)  # same frames, same bytes
    out_dir.mkdir(parents=True, exist_ok=True)
    with fileio.atomic_path(out_dir / MESH_NAME) as tmp:
        if not o3d.io.write_triangle_mesh(str(tmp), mesh, write_ascii=False):
            raise OSError(f"Open3D could not write {tmp}")
    with fileio.atomic_path(out_dir / POINTS_NAME) as tmp:
        if not o3d.io.write_point_cloud(str(tmp), points, write_ascii=False):
            raise OSError(f"Open3D could not write {tmp}")
    info = {"fusion": asdict(config) | {"sdf_trunc_used": config.truncation}, "frames": used,
            "vertices": len(mesh.vertices), "triangles": len(mesh.triangles), "points": len(points.points),
            "files": {"mesh": MESH_NAME, "points": POINTS_NAME}}
    fileio.write_json(out_dir / INFO_NAME, info)
    return info


def read_mesh(path: Path | str):
    """Read a triangle mesh written by ``build_scene_model`` (FormatError when missing or empty)."""
    import open3d as o3d

    path = Path(path)
    if not path.is_file():
        raise fileio.FormatError(path, "mesh not found")
    mesh = o3d.io.read_triangle_mesh(str(path))
    if len(mesh.triangles) == 0:
        raise fileio.FormatError(path, "mesh has no triangles")
    return mesh


def compare_depth(rendered: np.ndarray, captured: np.ndarray, depth_max: float = 4.0) -> dict[str, float]:
    """Agreement of rendered and captured depth (metres, 0 = invalid) over captured-valid pixels.

    coverage: share of captured-valid pixels the render hits; median_abs_cm and
    within_2cm / within_5cm over pixels valid in both.
    """
    cap_ok = (captured > 0) & (captured <= depth_max)
    both = cap_ok & (rendered > 0)
    out = {"coverage": float(both.sum() / max(cap_ok.sum(), 1))}
    if both.any():
        err = np.abs(rendered[both] - captured[both])
        out.update(median_abs_cm=float(100 * np.median(err)), within_2cm=float(np.mean(err < 0.02)),
                   within_5cm=float(np.mean(err < 0.05)))
    else:
        out.update(median_abs_cm=float("nan"), within_2cm=0.0, within_5cm=0.0)
    return out


def build_scene_model_from_folder(stream_dir: Path | str, out_dir: Path | str, config: FusionConfig | None = None,
                                  focal: float | None = None) -> dict[str, Any]:
    """``build_scene_model`` for a posed folder (our stream format or 7-Scenes), e.g.
    ``build_scene_model_from_folder(layout.stream("seq-50cm-60deg"), layout.scene_model)``."""
    from aclkit.exchange import read_posed_folder

    intr, frames = read_posed_folder(stream_dir, focal)
    return build_scene_model(frames, intr, out_dir, config)


def stage_model(spec: Any, recipe_file: Path, work: Path) -> str | None:
    """Fuse the scene model (TSDF mesh + point cloud) from the dense basis stream, as a user would have it."""
    layout = SceneLayout(work)
    plan = fileio.read_json(layout.scan_plan)
    info = build_scene_model_from_folder(layout.stream(plan["stream"]), layout.scene_model)
    return None if info["triangles"] > 0 else "the fused scene model has no triangles"
