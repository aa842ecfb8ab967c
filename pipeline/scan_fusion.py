"""Fuse posed 7-Scenes-style RGB-D frames into a vertex-coloured mesh (no bpy).

Used to make a "bring your own scan" mesh from real captures; the fusion
itself is the scene model's (``policy.scene.model.fuse``, Open3D TSDF).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from aclkit.exchange import list_7scenes_frames, read_7scenes_frame, read_7scenes_intrinsics
from policy.scene.model import FusionConfig, fuse


def fuse_7scenes(folder: Path | str, names: list[str] | None = None, voxel_m: float = 0.02,
                 depth_max_m: float = 3.5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """TSDF-fuse 7-Scenes frames; returns vertices (N, 3) float64 (the frames' world), colors (N, 3) uint8, faces (M, 3)."""
    folder = Path(folder)
    names = list_7scenes_frames(folder) if names is None else names
    if not names:
        raise ValueError(f"{folder}: no frames to fuse")
    frames = [read_7scenes_frame(folder, n)[0] for n in names]
    h, w = frames[0].depth.shape
    config = FusionConfig(voxel_size=voxel_m, depth_max=depth_max_m)
    grid, used = fuse(frames, read_7scenes_intrinsics(folder, w, h), config)
    if not used:
        raise ValueError(f"{folder}: no frame with a finite pose and valid depth")
    mesh = grid.extract_triangle_mesh(weight_threshold=config.min_weight).to_legacy()
    colors = np.clip(np.rint(np.asarray(mesh.vertex_colors) * 255.0), 0, 255).astype(np.uint8)
    return np.asarray(mesh.vertices), colors, np.asarray(mesh.triangles)
