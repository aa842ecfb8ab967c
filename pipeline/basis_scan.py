"""Plan a scene's basis scan: trajectory, keyframes, measured coverage (no bpy).

Reads the scene's traversable map and mesh, plans the operator's walk
(``pipeline.scan_trajectory``), takes keyframes, and keeps keyframes in walking
order until the measured coverage of the observable surface (see
``pipeline.coverage``) reaches the recipe's target, so the scan "roughly
covers" the scene without seeing all of it. Writes
``basis/scan.json`` (and a top-view picture ``basis/scan.png``); the renderer
stage turns the keyframes into RGB-D frames.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from pathlib import Path

import numpy as np

from aclkit import fileio
from aclkit.conventions import Intrinsics
from aclkit.recipe import Recipe, ScanParams, derive_seed, load_recipe
from aclkit.scene_format import SceneLayout, read_traversable_map, stream_name
from pipeline.coverage import cumulative_coverage, observable_points, sample_surface, truncate_to_target
from pipeline.scan_trajectory import plan_trajectory, select_keyframes, sparse_keyframes

COVERAGE_SCALE = 0.25  # coverage is measured on quarter-resolution depth: ample for a surface fraction
SCAN_SEED_STREAM = 4  # derive_seed(scene seed, this) seeds the scan, independent of the scene's own draws
DENSIFY_ATTEMPTS = 4  # tours planned with ever closer viewpoints when the coverage target is out of reach
DENSIFY_FACTOR = 0.7


def plan_basis_scan(scene_dir: Path | str, recipe: Recipe, seed: int, overwrite: bool = False) -> dict:
    """Plan and write ``basis/scan.json`` for one scene; returns its content. Skips if present."""
    layout = SceneLayout(Path(scene_dir))
    if layout.scan_plan.is_file() and not overwrite:
        return fileio.read_json(layout.scan_plan)
    from policy.scene.renderer import MitsubaRenderer

    params: ScanParams = recipe.scan
    rng = np.random.default_rng(derive_seed(seed, SCAN_SEED_STREAM))
    tmap = read_traversable_map(layout.traversable_map)
    intr = Intrinsics(recipe.render.width, recipe.render.height, recipe.render.focal_px, recipe.render.focal_px,
                      recipe.render.width / 2.0, recipe.render.height / 2.0)
    small = intr.scaled(COVERAGE_SCALE)
    vertices, triangles, _ = fileio.read_mesh_ply(layout.mesh)
    points = sample_surface(vertices, triangles, params.coverage_samples, rng)
    renderer = MitsubaRenderer(layout.mesh, small)
    depth_at = lambda p: renderer.render(p).depth  # noqa: E731

    # Densify the tour until walking all of it would reach the coverage target.
    spacing = params.viewpoint_spacing_m
    observable = None
    for attempt in range(DENSIFY_ATTEMPTS):
        traj = plan_trajectory(tmap, dataclasses.replace(params, viewpoint_spacing_m=spacing), rng)
        keys = select_keyframes(traj, params.keyframe_translation_m, params.keyframe_rotation_deg)
        if observable is None:
            observable = observable_points(points, tmap, float(np.median(traj.positions[:, 2])), depth_at, small,
                                           params.coverage_range_m, params.coverage_depth_tolerance_m)
            if not observable.any():
                raise ValueError(f"{layout.root}: no surface is observable from the traversable map")
        cumulative = cumulative_coverage(points[observable], traj.poses(keys), depth_at, small,
                                         params.coverage_range_m, params.coverage_depth_tolerance_m)
        if cumulative[-1] >= params.coverage_target or attempt == DENSIFY_ATTEMPTS - 1:
            break
        spacing *= DENSIFY_FACTOR
    n_keep = truncate_to_target(cumulative, params.coverage_target)
    keys = keys[:n_keep]
    dense_name = stream_name(params.keyframe_translation_m, params.keyframe_rotation_deg)
    plan = {
        "stream": dense_name,
        "sparse_stream": stream_name(params.keyframe_translation_m, params.keyframe_rotation_deg, sparse=True)
        if params.sparse else None,
        "intrinsics": {"width": intr.width, "height": intr.height, "fx": intr.fx, "fy": intr.fy,
                       "cx": intr.cx, "cy": intr.cy},
        "keyframes": [{"name": f"frame-{i:06d}", "trajectory_index": int(k),
                       "world_from_cam": traj.pose(int(k)).tolist()} for i, k in enumerate(keys)],
        "sparse_keyframes": [f"frame-{i:06d}" for i in sparse_keyframes(np.arange(len(keys)))]
        if params.sparse else [],
        "coverage": float(cumulative[n_keep - 1]),  # of the observable surface
        "observable_surface_fraction": float(observable.mean()),
        "coverage_target": params.coverage_target,
        "coverage_full_tour": float(cumulative[-1]),
        "keyframes_full_tour": int(len(cumulative)),
        "trajectory_length_m": round(float(np.linalg.norm(np.diff(traj.positions[: keys[-1] + 1, :2], axis=0),
                                                          axis=1).sum()), 3),
        "viewpoints": traj.viewpoints.round(3).tolist(),
        "viewpoint_spacing_m": round(spacing, 4),
        "seed": int(seed),
    }
    draw_scan(layout.scan_plan.with_suffix(".png"), tmap, traj, keys)
    fileio.write_json(layout.scan_plan, plan)
    return plan


def draw_scan(path: Path, tmap, traj, keys: np.ndarray) -> None:
    """Top view: traversable map, walked path, keyframes as small view cones."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h, w = tmap.shape
    extent = (tmap.origin[0], tmap.origin[0] + w * tmap.resolution, tmap.origin[1], tmap.origin[1] + h * tmap.resolution)
    fig, ax = plt.subplots(figsize=(6, 6 * h / max(w, 1) + 0.5), dpi=110)
    ax.imshow(tmap.free, cmap="Greys_r", extent=extent, vmin=-0.5, vmax=1.2, interpolation="nearest")
    last = keys[-1] + 1
    ax.plot(traj.positions[:last, 0], traj.positions[:last, 1], "-", color="tab:blue", lw=1, label="scan path")
    for k in keys:
        x, y = traj.positions[k, :2]
        yaw = traj.yaw[k]
        for side in (-0.5, 0.5):  # a 60-degree view cone, 0.4 m long
            a = yaw + side * math.radians(60)
            ax.plot([x, x - 0.4 * math.sin(a)], [y, y + 0.4 * math.cos(a)], "-", color="tab:orange", lw=0.8)
    ax.plot(traj.positions[keys, 0], traj.positions[keys, 1], "o", color="tab:red", ms=2.5, label=f"{len(keys)} keyframes")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal")
    ax.legend(loc="upper right", fontsize=7)
    fig.tight_layout()
    with fileio.atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m pipeline.basis_scan", description=__doc__.splitlines()[0])
    p.add_argument("scene", help="scene folder (with maps/traversable.yaml and mesh/scene.ply)")
    p.add_argument("--recipe", required=True, help="recipe name or YAML")
    p.add_argument("--seed", type=int, required=True, help="the scene's seed")
    p.add_argument("--overwrite", action="store_true")
    args = p.parse_args(argv)
    plan = plan_basis_scan(args.scene, load_recipe(args.recipe), args.seed, args.overwrite)
    print(f"{len(plan['keyframes'])} keyframes, coverage {plan['coverage']:.3f} "
          f"(target {plan['coverage_target']}, full tour {plan['coverage_full_tour']:.3f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
