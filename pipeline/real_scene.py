"""A real posed RGB-D sequence as a scene folder: our counterpart of the paper's ACL-real (no bpy).

The input is a folder in the 7-Scenes layout (``frame-XXXXXX.{color.jpg|png, depth.png, pose.txt}``,
``camera-intrinsics.txt``, optionally ``gravity-direction.txt``): uint16 millimetre depth, 0 (and the
original release's 65535) invalid; 4x4 camera-to-world poses, OpenCV axes, metres. Frame indices may have
gaps (frames withheld from a copy are simply absent: nothing here asks for them or fills them in).

The frames are split into interleaved blocks of ``block_frames`` consecutive indices (``index //
block_frames``): the *mapping* blocks (``mapping_blocks``: the even ones by default) give the basis stream;
the others (the *query* blocks) give nothing but their share of the world mesh. This module fills the
first four slots of ``aclkit.stages.SCENE_STAGES``, which a procedural scene fills with Blender
(``REAL_SCENE_STAGES``); ``orchestrate.real_scene`` runs them and then the usual model, qa, relocaliser and
uncertainty stages:

- ``scene``: every available frame is TSDF-fused (``policy.scene.model.fuse_frames``, ``world_voxel_m``)
  into the *world* mesh: what the agent moves in and what the fast renderer shows, as ACL-real uses
  Matterport's meshes. It goes through the bring-your-own-scan path (``pipeline.import_mesh.import_arrays``):
  turned so that gravity (``gravity-direction.txt``, else the normal of the floor and other horizontal
  surfaces, ``estimate_up``) points down, the floor moved to z = 0, the traversable map computed from the
  mesh, with the floor under the camera path counted as floor (a handheld sensor looking ahead never sees
  the floor the operator stands on; ``known_floor_radius_m``). ``scene.yaml``'s ``world_from_input``
  takes the sequence's poses to the world.
- ``scan``: the keyframes of the mapping frames at the recipe's scan spacing (a new keyframe whenever the
  camera has moved ``scan.keyframe_translation_m`` or turned ``scan.keyframe_rotation_deg`` since the last
  one, as the synthetic scans): ``basis/scan.json`` and ``basis/scan.png``.
- ``render``: the keyframes' real colour and depth with their poses in the world frame,
  ``basis/<stream>/`` (and the sparse stream, every other keyframe, hard-linked). Nothing is rendered.
- ``shade``: the fused colours are the captured appearance, lit by the real lights: nothing is baked.
  ``mesh/scene_lit.ply`` (what the fast renderer draws) is a copy of ``mesh/scene.ply`` and
  ``mesh/scene_lit.json`` says so.

The settings of the source live beside the recipe, in ``<dataset>/real_source.yaml`` (``RealSource``).
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from aclkit import fileio
from aclkit.conventions import Intrinsics, rotation_error_deg
from aclkit.exchange import SEVEN_SCENES_INTRINSICS, list_7scenes_frames
from aclkit.fileio import FormatError
from aclkit.recipe import MapParams, QAParams, Recipe, RenderParams, Splits
from aclkit.scene_format import (Frame, SceneLayout, frame_paths, read_metadata, read_traversable_map, stream_name,
                                 write_frame, write_intrinsics)

log = logging.getLogger("aclkit.pipeline")

SOURCE_FILE = "real_source.yaml"  # beside the dataset's recipe.yaml
GRAVITY_FILE = "gravity-direction.txt"
REAL_SCENE_STAGES = {"scene": "pipeline.real_scene:stage_real_scene",
                     "scan": "pipeline.real_scene:stage_real_scan",
                     "render": "pipeline.real_scene:stage_real_frames",
                     "shade": "pipeline.real_scene:stage_real_shade"}
REAL_SCENE_VERSION = 1  # of what these four write; recorded in the scene's manifest
UP_CONES_DEG = (45.0, 20.0, 10.0)  # estimate_up: horizontal surfaces within these of the current estimate


@dataclass(frozen=True)
class RealSource:
    """Where a real scene's frames are and how they are used (``<dataset>/real_source.yaml``).

    frames: the 7-Scenes-layout folder (absolute path). block_frames: length of the interleaved blocks of
    frame indices; mapping_blocks: "even" or "odd", the blocks whose frames make the basis stream.
    world_voxel_m / world_depth_max_m: TSDF voxel and farthest depth (metres) fused into the world mesh
    (the Kinect's depth is unreliable beyond ~3.5 m). world_frame_step: every n-th available frame is fused
    (1: all). known_floor_radius_m: floor counted around the camera path's footprint. focal_px: the focal
    length when the folder has no camera-intrinsics.txt (None: the file is required).
    """

    frames: str
    block_frames: int = 50
    mapping_blocks: str = "even"
    world_voxel_m: float = 0.015
    world_depth_max_m: float = 3.5
    world_frame_step: int = 1
    known_floor_radius_m: float = 0.4
    focal_px: float | None = None

    def validate(self, where: Path | str) -> "RealSource":
        def need(ok: bool, key: str, msg: str) -> None:
            if not ok:
                raise FormatError(where, f"key {key!r}: {msg}")

        need(isinstance(self.frames, str) and bool(self.frames), "frames", "must name the frames folder")
        need(isinstance(self.block_frames, int) and self.block_frames >= 1, "block_frames", "must be an integer >= 1")
        need(self.mapping_blocks in ("even", "odd"), "mapping_blocks", f"must be 'even' or 'odd', got "
                                                                        f"{self.mapping_blocks!r}")
        need(0.005 <= self.world_voxel_m <= 0.1, "world_voxel_m", "must lie in [0.005, 0.1] m")
        need(0.5 <= self.world_depth_max_m <= 10.0, "world_depth_max_m", "must lie in [0.5, 10] m")
        need(isinstance(self.world_frame_step, int) and self.world_frame_step >= 1, "world_frame_step",
             "must be an integer >= 1")
        need(0.0 <= self.known_floor_radius_m <= 2.0, "known_floor_radius_m", "must lie in [0, 2] m")
        need(self.focal_px is None or self.focal_px > 0, "focal_px", "must be positive (or null)")
        return self


def write_source(path: Path, source: RealSource) -> None:
    fileio.write_yaml(path, dataclasses.asdict(source))


def read_source(path: Path | str) -> RealSource:
    """``real_source.yaml``; FormatError naming the file and the key for unknown or bad keys."""
    data = fileio.read_yaml(path)
    if not isinstance(data, dict):
        raise FormatError(path, "expected a mapping of the real source's settings")
    known = {f.name for f in dataclasses.fields(RealSource)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise FormatError(path, f"unknown key {unknown[0]!r} (known: {', '.join(sorted(known))})")
    if "frames" not in data:
        raise FormatError(path, "key 'frames': missing")
    try:
        return RealSource(**data).validate(path)
    except TypeError as e:
        raise FormatError(path, str(e)) from e


# ------------------------------------------------------------------ the sequence


@dataclass
class RealSequence:
    """A posed RGB-D sequence as found: frame names in index order, their poses (input frame), the intrinsics."""

    folder: Path
    names: list[str]
    index: dict[str, int]
    poses: dict[str, np.ndarray]  # name -> (4, 4) world_from_cam in the sequence's own frame
    intr: Intrinsics
    gravity: np.ndarray | None  # (3,) unit, the sequence's frame; None without gravity-direction.txt

    def absent_ranges(self) -> list[list[int]]:
        """[first, last] index runs missing between the first and last frame (withheld or lost frames)."""
        have = sorted(self.index.values())
        runs = []
        for a, b in zip(have, have[1:]):
            if b > a + 1:
                runs.append([a + 1, b - 1])
        return runs


def _colour_path(folder: Path, name: str) -> Path:
    for ext in ("png", "jpg"):
        if (folder / f"{name}.color.{ext}").is_file():
            return folder / f"{name}.color.{ext}"
    raise FormatError(folder / f"{name}.color.jpg", "colour image not found (.color.png or .color.jpg)")


def read_intrinsics_file(folder: Path, width: int, height: int, focal: float | None) -> Intrinsics:
    """``camera-intrinsics.txt`` (3x3 K) checked field by field; without it, ``focal`` and a centred principal point."""
    path = folder / SEVEN_SCENES_INTRINSICS
    if not path.is_file():
        if focal is None:
            raise FormatError(path, "not found: the intrinsics are needed (or give the focal length, focal_px)")
        return Intrinsics(width, height, float(focal), float(focal), width / 2.0, height / 2.0)
    K = fileio.read_matrix(path, (3, 3))
    fields = {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]}
    for name, v in fields.items():
        if not math.isfinite(v):
            raise FormatError(path, f"field {name!r}: not a finite number")
    for name in ("fx", "fy"):
        if fields[name] <= 0:
            raise FormatError(path, f"field {name!r}: the focal length must be positive, got {fields[name]}")
    if not 0 < fields["cx"] < width or not 0 < fields["cy"] < height:
        raise FormatError(path, f"fields 'cx', 'cy': principal point ({fields['cx']}, {fields['cy']}) outside the "
                                f"{width}x{height} image")
    if abs(K[0, 1]) > 1e-9 or not np.allclose(K[2], [0, 0, 1]) or abs(K[1, 0]) > 1e-9:
        raise FormatError(path, f"field 'K': not a skew-free pinhole matrix {K.tolist()}")
    return Intrinsics(width, height, float(fields["fx"]), float(fields["fy"]), float(fields["cx"]), float(fields["cy"]))


def read_gravity(folder: Path) -> np.ndarray | None:
    """The unit gravity vector of ``gravity-direction.txt`` (sequence frame), None without the file."""
    path = folder / GRAVITY_FILE
    if not path.is_file():
        return None
    try:
        g = np.loadtxt(path, dtype=np.float64).ravel()
    except ValueError as e:
        raise FormatError(path, f"field 'gravity': not numbers: {e}") from e
    if g.shape != (3,) or not np.all(np.isfinite(g)) or np.linalg.norm(g) < 1e-6:
        raise FormatError(path, f"field 'gravity': expected 3 finite numbers, not all zero, got {g.tolist()}")
    return g / np.linalg.norm(g)


def read_sequence(folder: Path | str, focal: float | None = None) -> RealSequence:
    """Read and check a 7-Scenes-layout folder: every pose (rigid, finite), every frame's colour and depth file
    present, the intrinsics and gravity files; a FormatError names the file and the field at fault."""
    folder = Path(folder)
    names = list_7scenes_frames(folder)  # FormatError when the folder is missing
    if not names:
        raise FormatError(folder, "no frames (frame-XXXXXX.pose.txt) found")
    poses = {}
    for name in names:
        path = folder / f"{name}.pose.txt"
        try:
            poses[name] = fileio.read_pose(path)
        except FormatError as e:
            raise FormatError(path, f"field 'world_from_cam' (4x4 camera-to-world, metres): {e.problem}") from e
        _colour_path(folder, name)
        if not (folder / f"{name}.depth.png").is_file():
            raise FormatError(folder / f"{name}.depth.png", "depth image not found")
    h, w = fileio.read_depth_png(folder / f"{names[0]}.depth.png").shape
    return RealSequence(folder, names, {n: int(n[-6:]) for n in names}, poses,
                        read_intrinsics_file(folder, w, h, focal), read_gravity(folder))


def load_frame(seq: RealSequence, name: str, world_from_input: np.ndarray | None = None) -> Frame:
    """One frame: colour (H, W, 3) uint8, depth (H, W) float32 metres with the invalid codes (0, 65535) as 0,
    the pose taken to the world frame by ``world_from_input`` (None: the sequence's frame)."""
    shape = (seq.intr.height, seq.intr.width)
    color = fileio.read_color(_colour_path(seq.folder, name), shape)
    depth = fileio.mm_to_depth(fileio.read_depth_png(seq.folder / f"{name}.depth.png", shape))
    pose = seq.poses[name] if world_from_input is None else world_from_input @ seq.poses[name]
    return Frame(name, color, depth, pose)


def split_blocks(seq: RealSequence, source: RealSource) -> tuple[list[str], list[str]]:
    """(mapping, query) frame names: interleaved blocks of ``block_frames`` indices, ``mapping_blocks`` map."""
    parity = 0 if source.mapping_blocks == "even" else 1
    maps = {n: (seq.index[n] // source.block_frames) % 2 == parity for n in seq.names}
    return [n for n in seq.names if maps[n]], [n for n in seq.names if not maps[n]]


def select_keyframes(names: list[str], poses: dict[str, np.ndarray], translation_m: float,
                     rotation_deg: float) -> list[str]:
    """The first frame, then every frame that has moved ``translation_m`` or turned ``rotation_deg`` (full 3D
    angle) since the last keyframe (``pipeline.scan_trajectory.select_keyframes`` on a recorded path)."""
    if not names:
        return []
    keep, last = [names[0]], poses[names[0]]
    for name in names[1:]:
        pose = poses[name]
        if (np.linalg.norm(pose[:3, 3] - last[:3, 3]) >= translation_m
                or rotation_error_deg(pose[:3, :3], last[:3, :3]) >= rotation_deg):
            keep.append(name)
            last = pose
    return keep


def estimate_up(vertices: np.ndarray, faces: np.ndarray, poses: list[np.ndarray]) -> np.ndarray:
    """Up (3,) unit in the input frame from the floor and other horizontal surfaces of a scan.

    Start from the cameras' mean up axis (OpenCV -y: a handheld camera is held roughly upright, up to its
    pitch), then take the area-weighted mean normal of the triangles within ``UP_CONES_DEG`` of the estimate
    (either winding, turned to agree with it), in narrowing cones. On the 7-Scenes kitchen this lands within
    1 degree of its gravity-direction.txt.
    """
    up = np.mean([-np.asarray(p)[:3, 1] for p in poses], axis=0)
    tri = np.asarray(vertices, np.float64)[np.asarray(faces)]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = np.linalg.norm(n, axis=1)
    ok = area > 0
    n, area = n[ok] / area[ok, None], area[ok]
    for cone in UP_CONES_DEG:
        up = up / np.linalg.norm(up)
        c = n @ up
        sel = np.abs(c) > math.cos(math.radians(cone))
        if not sel.any():
            raise ValueError("no horizontal surface near the cameras' up axis: cannot tell where up is "
                             f"(add {GRAVITY_FILE})")
        up = (n[sel] * (np.sign(c[sel]) * area[sel])[:, None]).sum(0)
    return up / np.linalg.norm(up)


def real_recipe(name: str, seq: RealSequence, description: str = "") -> Recipe:
    """The recipe of a one-scene real dataset: one test scene; the map's floor tests loosened for a noisy
    scan (steps up to 12 cm, floor within 10 cm, holes up to 30 cm closed, at least 1 m² free); QA without
    the tracking stream; every other setting (the agent, the scan spacing, QA's thresholds, the uncertainty
    stage) the defaults of ``aclkit.recipe``.

    The tracking stream is rendered from the world mesh, whose TSDF-averaged colours SIFT does not match to
    the photographs (on redkitchen the mapper registered all 39 rendered instants and 0 of the 9 real
    keyframes), so it cannot vouch for real frames; the depth check (and the keyframe mapping, where SfM
    applies) judges them, as for any stream without a mesh.
    """
    return Recipe(name=name, description=description or f"real scan: the frames of {seq.folder}",
                  splits=Splits(train=0, val=0, test=1),
                  map=MapParams(step_height_m=0.12, floor_tolerance_m=0.1, floor_fill_radius_m=0.3,
                                min_traversable_m2=1.0),
                  render=RenderParams(width=seq.intr.width, height=seq.intr.height, focal_px=seq.intr.fx),
                  qa=QAParams(tracking=False))


# ------------------------------------------------------------------ the stages


def _context(recipe_file: Path) -> tuple[RealSource, RealSequence, Recipe]:
    from aclkit.recipe import load_recipe

    source = read_source(Path(recipe_file).parent / SOURCE_FILE)
    return source, read_sequence(source.frames, source.focal_px), load_recipe(recipe_file)


def _world_from_input(layout: SceneLayout) -> np.ndarray:
    stats = read_metadata(layout).statistics
    if "world_from_input" not in stats:
        raise FormatError(layout.metadata, "field 'statistics.world_from_input': missing (rerun the scene stage)")
    return np.asarray(stats["world_from_input"], np.float64)


def _fail_on_bad_input(fn):
    """A stage function that reports bad input (FormatError, ValueError) as its failure reason."""

    @functools.wraps(fn)
    def stage(spec: Any, recipe_file: Path, work: Path) -> str | None:
        try:
            return fn(spec, Path(recipe_file), Path(work))
        except (FormatError, ValueError) as e:
            return str(e)

    return stage


@_fail_on_bad_input
def stage_real_scene(spec: Any, recipe_file: Path, work: Path) -> str | None:
    """The world mesh fused from every available frame, gravity down, floor at z = 0, and its traversable map."""
    from pipeline.import_mesh import import_arrays
    from policy.scene.model import FusionConfig, fuse_frames

    source, seq, recipe = _context(recipe_file)
    names = seq.names[::source.world_frame_step]
    config = FusionConfig(voxel_size=source.world_voxel_m, depth_max=source.world_depth_max_m)

    def bar(it):
        return tqdm(it, desc=f"{spec.scene_id}: fusing {len(names)} frames (2 passes)", unit="frame", leave=False)

    grid, used = fuse_frames(lambda i: load_frame(seq, names[i]), len(names), seq.intr, config, progress=bar)
    if not used:
        return f"{seq.folder}: no frame with a finite pose and valid depth to fuse"
    mesh = grid.extract_triangle_mesh(weight_threshold=config.min_weight).to_legacy()
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    if len(f) == 0:
        return f"{seq.folder}: the fused world mesh has no triangles"
    colors = np.clip(np.rint(np.asarray(mesh.vertex_colors) * 255.0), 0, 255).astype(np.uint8)
    poses = [seq.poses[n] for n in seq.names]
    up, gravity_from = (-seq.gravity, GRAVITY_FILE) if seq.gravity is not None else \
        (estimate_up(v, f, poses), "estimated: the normal of the floor and other horizontal surfaces")
    mapping, query = split_blocks(seq, source)
    stats = {"source": "real sequence", "frames_folder": str(seq.folder.resolve()),
             "frames_available": len(seq.names), "frames_fused": len(used),
             "absent_frame_ranges": seq.absent_ranges(), "gravity_from": gravity_from,
             "world_fusion": dataclasses.asdict(config), "mapping_frames": len(mapping), "query_frames": len(query),
             "colour_source": "captured colour fused by the TSDF (display-referred)"}
    meta = import_arrays(v, colors, f, work, spec.scene_id, up=up, map_params=recipe.map, statistics=stats,
                         known_floor=np.stack([p[:3, 3] for p in poses]),
                         known_floor_radius_m=source.known_floor_radius_m, recipe=recipe.name, split=spec.split,
                         seed=int(spec.seed), rooms=1, title="real")
    free = meta.statistics["traversable_area_m2"]
    if free < recipe.map.min_traversable_m2:
        return (f"{work / 'maps' / 'traversable.png'}: {free:.2f} m² traversable, under the recipe's "
                f"map.min_traversable_m2 = {recipe.map.min_traversable_m2} m²")
    log.info("%s: world mesh of %d frames, %d triangles; %.2f m² traversable of %.2f m² floor", spec.scene_id,
             len(used), len(f), free, meta.area_m2)
    return None


@_fail_on_bad_input
def stage_real_scan(spec: Any, recipe_file: Path, work: Path) -> str | None:
    """The basis stream's keyframes: the mapping blocks' frames at the recipe's keyframe spacing."""
    source, seq, recipe = _context(recipe_file)
    layout = SceneLayout(work)
    world = _world_from_input(layout)
    mapping, query = split_blocks(seq, source)
    scan = recipe.scan
    keys = select_keyframes(mapping, seq.poses, scan.keyframe_translation_m, scan.keyframe_rotation_deg)
    if len(keys) < 2:
        return (f"{seq.folder}: {len(keys)} keyframe(s) in the {source.mapping_blocks} blocks: too few for a "
                f"basis stream")
    sparse = keys[::2] if scan.sparse else []
    dense_name = stream_name(scan.keyframe_translation_m, scan.keyframe_rotation_deg)
    centres = np.stack([(world @ seq.poses[n])[:3, 3] for n in mapping])
    jumps = np.diff(np.array([seq.index[n] for n in mapping])) == 1  # path length within unbroken runs only
    length = float(np.linalg.norm(np.diff(centres, axis=0), axis=1)[jumps].sum())
    plan = {
        "source": "real sequence", "frames_folder": str(seq.folder.resolve()),
        "stream": dense_name, "sparse_stream": stream_name(scan.keyframe_translation_m, scan.keyframe_rotation_deg,
                                                           sparse=True) if sparse else None,
        "intrinsics": dataclasses.asdict(seq.intr),
        "keyframes": [{"name": n, "trajectory_index": seq.index[n], "room": 0,
                       "world_from_cam": (world @ seq.poses[n]).tolist()} for n in keys],
        "sparse_keyframes": sparse,
        "selection": {"block_frames": source.block_frames, "mapping_blocks": source.mapping_blocks,
                      "mapping_frames": len(mapping), "query_frames": len(query), "frames_available": len(seq.names),
                      "rule": f"frame index // {source.block_frames} {source.mapping_blocks}: mapping (the basis "
                              f"stream's keyframes); the other blocks only enter the world mesh"},
        "keyframe_translation_m": scan.keyframe_translation_m, "keyframe_rotation_deg": scan.keyframe_rotation_deg,
        "trajectory_length_m": round(length, 4), "rooms_from": "one room (a real scan)",
        "rooms": [{"room": 0, "name": "room 0 (real scan)", "keyframes": len(keys)}], "seed": int(spec.seed),
    }
    draw_real_scan(layout.scan_plan.with_suffix(".png"), layout, seq, world, mapping, keys)
    fileio.write_json(layout.scan_plan, plan)
    return None


@_fail_on_bad_input
def stage_real_frames(spec: Any, recipe_file: Path, work: Path) -> str | None:
    """The keyframes' real colour and depth, posed in the world frame, as the basis stream (resumes by frame)."""
    from pipeline.render_basis import link_sparse

    _, seq, _ = _context(recipe_file)
    layout = SceneLayout(work)
    world = _world_from_input(layout)
    plan = fileio.read_json(layout.scan_plan)
    dense = layout.stream(plan["stream"])
    write_intrinsics(dense / "intrinsics.yaml", seq.intr)
    names = [k["name"] for k in plan["keyframes"]]
    for name in tqdm(names, desc=f"{spec.scene_id}: basis frames", unit="frame", leave=False):
        if not frame_paths(dense, name)["pose"].is_file():
            write_frame(dense, load_frame(seq, name, world))
    if plan.get("sparse_stream"):
        link_sparse(dense, layout.stream(plan["sparse_stream"]), plan["sparse_keyframes"])
    return None


@_fail_on_bad_input
def stage_real_shade(spec: Any, recipe_file: Path, work: Path) -> str | None:
    """The captured colours are the lit appearance: the fast renderer's mesh is the world mesh as fused."""
    layout = SceneLayout(work)
    with fileio.atomic_path(layout.lit_mesh) as tmp:
        shutil.copyfile(layout.mesh, tmp)
    fileio.write_json(layout.lit_mesh.with_suffix(".json"), {
        "source": "captured", "copy_of": layout.mesh.name, "sha256": fileio.sha256_file(layout.mesh),
        "note": "a real scan: the TSDF-fused colours of the captured frames already show the real lighting, so "
                "nothing is baked (no lights, no exposure fit); the fast renderer draws the world mesh as fused"})
    return None


def draw_real_scan(path: Path, layout: SceneLayout, seq: RealSequence, world: np.ndarray, mapping: list[str],
                   keys: list[str]) -> None:
    """Top view: the traversable map, the whole camera path, the mapping frames and the keyframes' view cones."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tmap = read_traversable_map(layout.traversable_map)
    h, w = tmap.shape
    res = tmap.resolution
    extent = (tmap.origin[0], tmap.origin[0] + w * res, tmap.origin[1], tmap.origin[1] + h * res)
    fig, ax = plt.subplots(figsize=(6.5, 6.5 * h / max(w, 1) + 0.9), dpi=110)
    rgb = np.full((h, w, 3), 0.35)
    rgb[tmap.free] = (0.75, 0.85, 0.95)
    ax.imshow(rgb, extent=extent, interpolation="nearest")
    every = np.stack([(world @ seq.poses[n])[:3, 3] for n in seq.names])
    ax.plot(every[:, 0], every[:, 1], ".", color="0.6", ms=1.5, label=f"all {len(seq.names)} frames (world mesh)")
    mapped = np.stack([(world @ seq.poses[n])[:3, 3] for n in mapping])
    ax.plot(mapped[:, 0], mapped[:, 1], ".", color="tab:blue", ms=1.5, label=f"{len(mapping)} mapping frames")
    for name in keys:
        pose = world @ seq.poses[name]
        x, y = pose[:2, 3]
        view = pose[:2, 2] / max(np.linalg.norm(pose[:2, 2]), 1e-9)
        for side in (-0.5, 0.5):  # the 60-degree cone, 0.4 m long
            c, s = math.cos(side * math.radians(60)), math.sin(side * math.radians(60))
            d = np.array([c * view[0] - s * view[1], s * view[0] + c * view[1]])
            ax.plot([x, x + 0.4 * d[0]], [y, y + 0.4 * d[1]], "-", color="tab:orange", lw=0.8)
    kc = np.stack([(world @ seq.poses[n])[:3, 3] for n in keys])
    ax.plot(kc[:, 0], kc[:, 1], "o", color="tab:red", ms=3, label=f"{len(keys)} keyframes")
    ax.set_title(f"{layout.name}: basis keyframes of a real sequence", fontsize=9)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    with fileio.atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
