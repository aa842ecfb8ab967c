"""The ``uncertainty`` stage's pictures: U_cd on the map, U_wd from above, and the two side by side.

``uncertainty/camera_driven.png`` (U_cd on the traversable map's grid, colour
bar), ``uncertainty/world_driven.png`` (top view of U_wd) and
``uncertainty/agreement.png`` (U_cd with the test starts and U_wd side by side,
the paper's Figure 3, and the agreement of the two per lattice node).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from aclkit import fileio
from aclkit import uncertainty_format as uf
from aclkit.conventions import PlanarPose
from aclkit.recipe import UncertaintyParams
from aclkit.scene_format import SceneLayout, TraversableMap

TOP_VIEW_Z_M = (0.1, 2.0)  # heights (world z, floor at 0) of the points drawn in the U_wd top view


def _extent(tmap: TraversableMap) -> list[float]:
    h, w = tmap.shape
    x0, y0 = tmap.origin
    return [x0, x0 + w * tmap.resolution, y0, y0 + h * tmap.resolution]


def _draw_camera_driven(ax, u: np.ndarray, tmap: TraversableMap):
    import matplotlib.pyplot as plt

    cmap = plt.get_cmap("RdYlGn_r").with_extremes(bad="#d9d9d9")
    im = ax.imshow(np.ma.masked_where(~tmap.free, u), cmap=cmap, vmin=0.0, vmax=1.0, extent=_extent(tmap),
                   interpolation="nearest")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal")
    return im


def _draw_world_driven(ax, points: np.ndarray, tmap: TraversableMap, bin_m: float = 0.1):
    """Top view: mean U_wd of the points in each bin_m x bin_m column, over the heights of TOP_VIEW_Z_M
    (floor and ceiling would otherwise cover the walls and furniture the camera looks at)."""
    import matplotlib.pyplot as plt

    band = (points[:, 2] > TOP_VIEW_Z_M[0]) & (points[:, 2] < TOP_VIEW_Z_M[1])
    points = points[band] if band.any() else points
    ext = _extent(tmap)
    pad = 0.5
    xe = np.arange(min(ext[0], points[:, 0].min()) - pad, max(ext[1], points[:, 0].max()) + pad + bin_m, bin_m)
    ye = np.arange(min(ext[2], points[:, 1].min()) - pad, max(ext[3], points[:, 1].max()) + pad + bin_m, bin_m)
    cnt, _, _ = np.histogram2d(points[:, 0], points[:, 1], [xe, ye])
    tot, _, _ = np.histogram2d(points[:, 0], points[:, 1], [xe, ye], weights=points[:, 3])
    mean = np.where(cnt > 0, tot / np.maximum(cnt, 1), np.nan)
    ax.imshow(np.where(tmap.free, 0.9, 1.0), cmap="gray", vmin=0, vmax=1, extent=ext, interpolation="nearest")
    cmap = plt.get_cmap("RdYlGn_r").with_extremes(bad=(0, 0, 0, 0))
    im = ax.imshow(np.ma.masked_invalid(mean.T), origin="lower", cmap=cmap, vmin=0.0, vmax=1.0,
                   extent=[xe[0], xe[-1], ye[0], ye[-1]], interpolation="nearest")
    ax.set_xlim(xe[0], xe[-1])
    ax.set_ylim(ye[0], ye[-1])
    ax.set_xlabel("x (m)")
    ax.set_aspect("equal")
    return im


def write_pictures(layout: SceneLayout, u_map: np.ndarray, tmap: TraversableMap, points: np.ndarray,
                   lat: uf.PoseLattice, u_node: np.ndarray, agree: dict[str, Any], starts: list[PlanarPose],
                   params: UncertaintyParams) -> None:
    """camera_driven.png, world_driven.png and agreement.png in the scene's ``uncertainty/``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = layout.uncertainty
    name = layout.name
    lam = f"{params.lambda_cd_cm:g} cm / {params.lambda_cd_deg:g}\N{DEGREE SIGN}"

    fig, ax = plt.subplots(figsize=(7, 5))
    im = _draw_camera_driven(ax, u_map, tmap)
    fig.colorbar(im, ax=ax, label=f"U_cd = 1 - fraction localised within {lam}")
    ax.set_title(f"{name}: camera-driven uncertainty\n{lat.n_nodes} nodes x {lat.n_headings} headings, "
                 f"{lat.spacing_m:g} m lattice")
    _save(fig, folder / "camera_driven.png")

    fig, ax = plt.subplots(figsize=(7, 5))
    im = _draw_world_driven(ax, points, tmap)
    fig.colorbar(im, ax=ax, label=f"U_wd (mean over the points of each 10 cm column, "
                                  f"z {TOP_VIEW_Z_M[0]:g}-{TOP_VIEW_Z_M[1]:g} m)")
    ax.set_title(f"{name}: world-driven uncertainty\n{len(points)} points, top view")
    _save(fig, folder / "world_driven.png")

    fig, axes = plt.subplots(1, 3, figsize=(17, 5), gridspec_kw={"width_ratios": [1, 1, 0.8]})
    im = _draw_camera_driven(axes[0], u_map, tmap)
    if starts:
        sx = np.array([[p.x, p.y, p.yaw] for p in starts])
        axes[0].quiver(sx[:, 0], sx[:, 1], -np.sin(sx[:, 2]), np.cos(sx[:, 2]), color="k", scale=40, width=0.004)
    axes[0].set_title("U_cd (arrows: test starts)")
    _draw_world_driven(axes[1], points, tmap)
    axes[1].set_title(f"U_wd, top view (points at z {TOP_VIEW_Z_M[0]:g}-{TOP_VIEW_Z_M[1]:g} m)")
    axes[0].set_xlim(axes[1].get_xlim())  # the same window, so the two maps line up side by side
    axes[0].set_ylim(axes[1].get_ylim())
    fig.colorbar(im, ax=axes[:2].tolist(), label="uncertainty", shrink=0.8)
    seen = agree.get("node_u_wd_seen")
    if seen is not None:
        ok = np.isfinite(seen)
        axes[2].scatter(u_node[ok], seen[ok], s=8, alpha=0.6)
        axes[2].set_xlim(-0.05, 1.05)
        axes[2].set_ylim(-0.05, 1.05)
    r = agree.get("pearson_r")
    axes[2].set_xlabel("U_cd of the node")
    axes[2].set_ylabel("mean U_wd of the points its frames see")
    auc = agree.get("frame_auc")
    axes[2].set_title("nodes: " + (f"Pearson r = {r:.2f}, Spearman = {agree['spearman_rho']:.2f}"
                                   if r is not None else "not enough variation")
                      + (f"\nframes: AUC(seen U_wd -> failure) = {auc:.2f}" if auc is not None else ""))
    fig.suptitle(f"{name}: scene uncertainty (cf. the paper's Figure 3)")
    _save(fig, folder / "agreement.png")


def _save(fig, path: Path) -> None:
    import matplotlib.pyplot as plt

    with fileio.atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight")
    plt.close(fig)
