"""Top-view picture of a scene: an orthographic render of the exported mesh beside its traversable map.

The render is a ray cast straight down (Open3D) from just below the lowest
ceiling, coloured by the hit triangle's interpolated vertex colours and
lightly shaded by its normal, so it shows exactly what the PLY carries.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from aclkit import fileio
from aclkit.scene_format import TraversableMap


def top_view(vertices: np.ndarray, colors: np.ndarray, faces: np.ndarray, tmap: TraversableMap,
             ceiling_clearance_z: float) -> np.ndarray:
    """(H, W, 3) uint8 sRGB top view on the map's grid; rays start at ``ceiling_clearance_z`` (metres) going down."""
    import open3d as o3d

    h, w = tmap.free.shape
    res = tmap.resolution
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(vertices, np.float32)),
                        o3d.core.Tensor(np.ascontiguousarray(faces, np.uint32)))
    xs = tmap.origin[0] + (np.arange(w) + 0.5) * res
    ys = tmap.origin[1] + (h - 1 - np.arange(h) + 0.5) * res
    xx, yy = np.meshgrid(xs, ys)
    rays = np.zeros((h * w, 6), np.float32)
    rays[:, 0], rays[:, 1], rays[:, 2], rays[:, 5] = xx.ravel(), yy.ravel(), ceiling_clearance_z, -1.0
    hit = scene.cast_rays(o3d.core.Tensor(rays))
    prim = hit["primitive_ids"].numpy().astype(np.int64)
    ok = prim != scene.INVALID_ID
    uv = hit["primitive_uvs"].numpy()
    img = np.zeros((h * w, 3), np.float64)
    tri = np.asarray(faces)[prim[ok]]
    c = np.asarray(colors, np.float64)
    bu, bv = uv[ok, 0:1], uv[ok, 1:2]
    img[ok] = c[tri[:, 0]] * (1 - bu - bv) + c[tri[:, 1]] * bu + c[tri[:, 2]] * bv
    # Depth cue: higher surfaces (furniture tops) brighter than the floor.
    z = ceiling_clearance_z - hit["t_hit"].numpy()
    shade = np.clip(0.75 + 0.25 * z / max(ceiling_clearance_z, 1e-6), 0.0, 1.0)
    img[ok] *= shade[ok, None]
    return np.clip(np.rint(img), 0, 255).astype(np.uint8).reshape(h, w, 3)  # vertex colours are sRGB already


def write_preview(path: Path | str, vertices: np.ndarray, colors: np.ndarray, faces: np.ndarray,
                  tmap: TraversableMap, ceiling_clearance_z: float, title: str) -> None:
    """PNG with the top view (left) and the top view with free cells tinted green (right)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    img = top_view(vertices, colors, faces, tmap, ceiling_clearance_z)
    overlay = img.astype(np.float64)
    overlay[tmap.free] = 0.45 * overlay[tmap.free] + 0.55 * np.array([40.0, 200.0, 60.0])
    overlay[~tmap.free] *= 0.5
    h, w = tmap.free.shape
    extent = (tmap.origin[0], tmap.origin[0] + w * tmap.resolution, tmap.origin[1], tmap.origin[1] + h * tmap.resolution)
    fig, axes = plt.subplots(1, 2, figsize=(12, 6 * h / max(w, 1) + 0.8), dpi=110)
    for ax, im, name in zip(axes, (img, overlay.astype(np.uint8)), ("top view (mesh vertex colours)", "traversable (green)")):
        ax.imshow(im, extent=extent, interpolation="nearest")
        ax.set_title(name)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
    fig.suptitle(title)
    fig.tight_layout()
    with fileio.atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
