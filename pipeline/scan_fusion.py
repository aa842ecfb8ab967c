"""Fuse posed RGB-D frames into a vertex-coloured mesh (Open3D TSDF; no bpy).

Used to make a "bring your own scan" mesh from real captures, e.g. the
7-Scenes frames: ``world_from_cam`` poses (OpenCV axes, metres), depth in
metres (0 = invalid), colour (H, W, 3) uint8.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from aclkit.exchange import list_7scenes_frames, read_7scenes_frame, read_7scenes_intrinsics


def fuse_7scenes(folder: Path | str, names: list[str] | None = None, voxel_m: float = 0.02,
                 depth_max_m: float = 3.5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """TSDF-fuse 7-Scenes frames; returns vertices (N, 3) float64 (the frames' world), colors (N, 3) uint8, faces (M, 3)."""
    import open3d as o3d
    import open3d.core as o3c

    folder = Path(folder)
    names = list_7scenes_frames(folder) if names is None else names
    if not names:
        raise ValueError(f"{folder}: no frames to fuse")
    if not (0.002 <= voxel_m <= 0.2):
        raise ValueError(f"voxel_m must lie in [0.002, 0.2] m, got {voxel_m}")
    # Open3D's tensor voxel-block grid (the legacy ScalableTSDFVolume of 0.20 returns empty meshes here).
    vbg = o3d.t.geometry.VoxelBlockGrid(attr_names=("tsdf", "weight", "color"),
                                        attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
                                        attr_channels=((1), (1), (3)), voxel_size=voxel_m, block_resolution=16,
                                        block_count=40000, device=o3c.Device("CPU:0"))
    k_tensor = None
    for name in names:
        frame, depth_mm = read_7scenes_frame(folder, name)
        h, w = frame.depth.shape
        if k_tensor is None:
            k_tensor = o3c.Tensor(read_7scenes_intrinsics(folder, w, h).K, o3c.float64)
        depth = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(np.where(depth_mm == 65535, 0, depth_mm).astype(np.uint16))))
        color = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(frame.color)))  # uint16 depth pairs with uint8 colour
        extrinsic = o3c.Tensor(np.linalg.inv(frame.world_from_cam), o3c.float64)  # cam_from_world
        blocks = vbg.compute_unique_block_coordinates(depth, k_tensor, extrinsic, 1000.0, depth_max_m)
        vbg.integrate(blocks, depth, color, k_tensor, extrinsic, 1000.0, depth_max_m)
    mesh = vbg.extract_triangle_mesh().to_legacy()
    rgb = np.asarray(mesh.vertex_colors)
    if rgb.size and rgb.max() > 1.0 + 1e-6:  # colour accumulated in 0-255 units
        rgb = rgb / 255.0
    colors = np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8)
    return np.asarray(mesh.vertices), colors, np.asarray(mesh.triangles)
