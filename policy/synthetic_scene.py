"""A complete dataset scene folder without Blender: a box room, half textured, half plain.

Tests and benchmarks of the training side (uncertainty maps, the stop rule,
the environment, baselines) need a scene folder with everything the dataset
stages would write: mesh, traversable map, a posed basis stream, the fused
scene model and the adapted relocaliser. Building one with Blender takes
minutes; this one takes seconds and has known structure: the half with
``x < split_x`` carries smooth colour noise (unique everywhere) on every surface, the other half
is plain paint, so localisation is easy on one side and hopeless on the other.

The basis stream is rendered by the fast renderer (so frames and renderer
agree exactly) at a grid of positions and headings covering both halves.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from aclkit import fileio
from aclkit.conventions import Intrinsics, PlanarPose, world_from_cam_planar
from aclkit.scene_format import (Frame, SceneLayout, SceneMetadata, TraversableMap, frame_name, stream_name,
                                 write_frame, write_intrinsics, write_manifest, write_metadata,
                                 write_traversable_map)
from aclkit.synthetic import box_room, noise_color


@dataclass(frozen=True)
class SyntheticRoom:
    """Geometry, sensor and scan of the synthetic scene. Metres, pixels, degrees."""

    size: tuple[float, float, float] = (6.0, 3.0, 2.5)
    textured: str = "half"  # "half" (x < split_x textured), "all" or "none"
    split_x: float = 3.0
    spacing_m: float = 0.05  # vertex spacing (colour detail)
    plain_rgb: tuple[int, int, int] = (200, 196, 188)
    map_resolution_m: float = 0.05
    wall_margin_m: float = 0.3  # the agent keeps this far from the walls
    width: int = 320
    height: int = 240
    focal_px: float = 240.0  # at 160x120 the forest localises the textured half only ~30% of the time
    scan_spacing_m: float = 1.0  # basis positions on a grid this far apart
    scan_headings: int = 8  # per basis position
    seed: int = 0

    @property
    def intrinsics(self) -> Intrinsics:
        return Intrinsics(self.width, self.height, self.focal_px, self.focal_px, self.width / 2, self.height / 2)


def room_colours(room: SyntheticRoom):
    checker = noise_color(room.seed)
    plain = np.array(room.plain_rgb, dtype=np.uint8)

    def fn(p: np.ndarray) -> np.ndarray:
        if room.textured == "all":
            return checker(p)
        out = np.broadcast_to(plain, (len(p), 3)).copy()
        if room.textured == "half":
            tex = p[:, 0] < room.split_x
            out[tex] = checker(p[tex])
        return out

    if room.textured not in ("half", "all", "none"):
        raise ValueError(f"textured must be 'half', 'all' or 'none', got {room.textured!r}")
    return fn


def room_traversable_map(room: SyntheticRoom) -> TraversableMap:
    sx, sy, _ = room.size
    res = room.map_resolution_m
    h, w = int(round(sy / res)), int(round(sx / res))
    tmap = TraversableMap(np.zeros((h, w), dtype=bool), res, (0.0, 0.0))
    rr, cc = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    xy = tmap.cell_to_world(np.stack([rr.ravel(), cc.ravel()], 1))
    m = room.wall_margin_m
    free = (xy[:, 0] > m) & (xy[:, 0] < sx - m) & (xy[:, 1] > m) & (xy[:, 1] < sy - m)
    tmap.free[:] = free.reshape(h, w)
    return tmap


def basis_poses(room: SyntheticRoom) -> list[np.ndarray]:
    sx, sy, _ = room.size
    s = room.scan_spacing_m
    xs = np.arange(s / 2, sx, s)
    ys = np.arange(s / 2, sy, s)
    poses = []
    for y in ys:
        for x in xs:
            for k in range(room.scan_headings):
                poses.append(world_from_cam_planar(PlanarPose(float(x), float(y), 2 * math.pi * k / room.scan_headings)))
    return poses


def write_synthetic_scene(root: Path | str, room: SyntheticRoom = SyntheticRoom(),
                          scene_id: str | None = None, split: str = "test") -> SceneLayout:
    """Write a complete scene folder (mesh, map, basis stream, scene model, relocaliser, manifest)."""
    from policy.relocalise_tool import stage_relocaliser
    from policy.renderer import MitsubaRenderer
    from policy.scene_model import build_scene_model_from_folder

    layout = SceneLayout(root)
    scene_id = scene_id or layout.root.name
    verts, tris, cols = box_room(room.size, spacing=room.spacing_m, color_fn=room_colours(room))
    fileio.write_mesh_ply(layout.mesh, verts, tris, cols)
    tmap = room_traversable_map(room)
    write_traversable_map(layout.traversable_map, tmap)
    sx, sy, sz = room.size
    write_metadata(layout, SceneMetadata(
        scene_id=scene_id, seed=room.seed, recipe="synthetic", generator="policy.synthetic_scene", split=split,
        area_m2=sx * sy, rooms=1, bounds_min=[0.0, 0.0, 0.0], bounds_max=[sx, sy, sz],
        statistics={"textured": room.textured, "split_x": room.split_x}))

    intr = room.intrinsics
    name = stream_name(0.5, 60.0)
    stream = layout.stream(name)
    write_intrinsics(stream / "intrinsics.yaml", intr)
    renderer = MitsubaRenderer(layout.mesh, intr)
    keyframes = []
    for i, pose in enumerate(basis_poses(room)):
        f = renderer.render(pose)
        write_frame(stream, Frame(frame_name(i), f.color, f.depth, pose))
        keyframes.append({"name": frame_name(i), "trajectory_index": i, "world_from_cam": pose.tolist()})
    fileio.write_json(layout.scan_plan, {"stream": name, "sparse_stream": None, "intrinsics": dataclasses.asdict(intr),
                                         "keyframes": keyframes, "sparse_keyframes": [], "seed": room.seed})
    build_scene_model_from_folder(stream, layout.scene_model)
    problem = stage_relocaliser(SimpleNamespace(seed=room.seed), Path(), layout.root)
    if problem:
        raise RuntimeError(problem)
    write_manifest(layout.root, {"stages": ["synthetic"]})
    return layout
