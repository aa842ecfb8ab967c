"""Plan a scene's basis scan: rooms, trajectory, keyframes, measured coverage (no bpy).

Reads the scene's traversable map and mesh and splits the free space into
rooms: the rooms ``scene.yaml`` records for a procedural scene
(``room_footprints``: rectangles, L shapes, open-plan rooms, corridors),
otherwise regions of the traversable map separated by doorway-like narrows (a
bring-your-own mesh).
The operator's walk (``pipeline.scan_trajectory``) enters and scans every
room; incompleteness is simulated inside rooms (viewpoints skipped, surfaces
not looked at), never by cutting the tour. Then the plan is checked, and
replanned where it falls short (each replan is recorded in ``rescans``):

- a room without a keyframe gets all its viewpoints and turns back; if it
  still has none the stage fails with the reason (``ScanFailed``);
- keyframes that leave more than ``far_area_max_share`` of the traversable
  area farther than ``far_radius_m`` (geodesic) get every skipped viewpoint
  back, then ever closer viewpoints; if that never fits, the stage fails;
- a room whose keyframes see less than ``coverage_target`` of its observable
  surface (``pipeline.coverage``) gets back what was left out there (turns,
  then skipped viewpoints), one at a time while its coverage grows.

So the order of precedence is: every room entered, the far-area bound, the
coverage goal, the frame budget (``min_keyframes`` / ``max_keyframes``).

Writes ``basis/scan.json`` (with a record per room) and a top-view picture
``basis/scan.png``; the renderer stage turns the keyframes into RGB-D frames.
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
from aclkit.scene_format import SceneLayout, TraversableMap, read_metadata, read_traversable_map, stream_name
from pipeline.coverage import FarArea, far_area, observable_points, point_regions, sample_surface, seen_mask
from pipeline.scan_trajectory import (ScanWalk, plan_scan_walk, region_labels_from_map, region_labels_from_rooms,
                                      sparse_keyframes)

COVERAGE_SCALE = 0.25  # coverage is measured on quarter-resolution depth: ample for a surface fraction
SCAN_SEED_STREAM = 4  # derive_seed(scene seed, this) seeds the scan, independent of the scene's own draws
SURFACE_STREAM, WALK_STREAM = 0, 1  # sub-streams: surface samples, the walk (each unaffected by the other's settings)
DENSIFY_ATTEMPTS = 3  # tours planned with ever closer viewpoints when the far-area bound is out of reach
DENSIFY_FACTOR = 0.7
COVERAGE_RESCANS = 8  # at most this many replans (each re-measures coverage) for rooms below the coverage goal
ROOM_TINTS = [(0.75, 0.85, 0.95), (0.8, 0.92, 0.78), (0.97, 0.92, 0.7), (0.87, 0.8, 0.93), (0.75, 0.92, 0.92),
              (0.96, 0.85, 0.75), (0.9, 0.9, 0.9)]  # light, none red: the far area is drawn red


class ScanFailed(ValueError):
    """The scan cannot cover the scene as required; the message is the reason the stage reports."""


@dataclasses.dataclass
class Rooms:
    """The rooms the scan must enter: a label per traversable map cell, a name per room."""

    labels: np.ndarray  # (H, W) int, -1 off the free space
    names: list[str]
    source: str  # "scene.yaml" or "traversable map"
    note: str = ""  # why scene.yaml's rooms were not used, when they were not


def scene_rooms(layout: SceneLayout, tmap: TraversableMap, params: ScanParams) -> Rooms:
    """The rooms ``scene.yaml`` records (``room_footprints``: any union of rectangles), else traversable
    regions split at narrows (a bring-your-own mesh, or a scene whose scene.yaml records no rooms)."""
    try:
        rooms, names = read_rooms(layout)
        return Rooms(region_labels_from_rooms(tmap, rooms), names, "scene.yaml")
    except (ValueError, OSError) as e:
        labels = region_labels_from_map(tmap, params.region_core_clearance_m, params.min_region_m2)
        n = int(labels.max()) + 1
        return Rooms(labels, [f"region {i}" for i in range(n)], "traversable map", str(e))


def read_rooms(layout: SceneLayout) -> tuple[list[list[tuple[float, float, float, float]]], list[str]]:
    """Each room's rectangles (x0, y0, x1, y1) and its name, from ``scene.yaml``'s ``room_footprints``;
    ValueError (a FormatError is one) when there is no scene.yaml or it records no rooms."""
    if not layout.metadata.is_file():
        raise ValueError("no scene.yaml")
    meta = read_metadata(layout)
    if not meta.room_footprints:
        raise ValueError("scene.yaml records no room footprints")
    rooms = [[tuple(float(v) for v in r) for r in fp.rectangles] for fp in meta.room_footprints]
    return rooms, [fp.name for fp in meta.room_footprints]


def _room_of(tmap: TraversableMap, labels: np.ndarray, xy: np.ndarray) -> np.ndarray:
    rc = tmap.world_to_cell(xy)
    h, w = tmap.shape
    inside = (rc[:, 0] >= 0) & (rc[:, 0] < h) & (rc[:, 1] >= 0) & (rc[:, 1] < w)
    out = -np.ones(len(xy), dtype=np.int64)
    out[inside] = labels[rc[inside, 0], rc[inside, 1]]
    return out


class WalkPlanner:
    """Plans walks over one scene's rooms from the scan's seed; the same call gives the same walk."""

    def __init__(self, tmap: TraversableMap, rooms: Rooms, scan_seed: int):
        self.tmap, self.rooms, self.scan_seed = tmap, rooms, scan_seed

    def walk(self, params: ScanParams, keep: np.ndarray | None = None, look: np.ndarray | None = None) -> ScanWalk:
        rng = np.random.default_rng(derive_seed(self.scan_seed, WALK_STREAM))
        return plan_scan_walk(self.tmap, self.rooms.labels, params, rng, keep, look)

    def keyframe_rooms(self, w: ScanWalk) -> np.ndarray:
        return _room_of(self.tmap, self.rooms.labels, w.trajectory.positions[w.keyframes, :2])

    def check(self, w: ScanWalk, params: ScanParams) -> tuple[list[int], FarArea]:
        """Rooms without a keyframe, and the far area of the keyframes."""
        counts = np.bincount(np.maximum(self.keyframe_rooms(w), 0), minlength=len(self.rooms.names))
        empty = [r for r in range(len(self.rooms.names)) if counts[r] == 0]
        return empty, far_area(self.tmap, w.trajectory.positions[w.keyframes, :2], params.far_radius_m)


@dataclasses.dataclass
class CheckedWalk:
    """The walk that passed the room and far-area checks (or the last one tried, with ``problem``)."""

    walk: ScanWalk
    far: FarArea
    params: ScanParams  # the settings it was planned with (denser viewpoints after a far-area rescan)
    rescans: list[str]
    problem: str | None


def plan_checked_walk(planner: WalkPlanner, params: ScanParams) -> CheckedWalk:
    """Plan the walk and replan until every room has a keyframe and the far-area bound holds (see the
    module docstring); ``problem`` says why that never happened."""
    names = planner.rooms.names
    rescans: list[str] = []
    current = params
    walk = planner.walk(current)
    current = dataclasses.replace(params, viewpoint_spacing_m=walk.spacing_m)  # a rescan keeps its viewpoints
    rescans += walk.events
    empty, far = planner.check(walk, params)
    if empty:
        restore = np.isin(walk.plan.region, empty)
        rescans.append(f"{', '.join(names[r] for r in empty)}: no keyframe; rescanned with every viewpoint")
        walk = planner.walk(current, restore | walk.kept, restore)
        empty, far = planner.check(walk, params)
    spacing = current.viewpoint_spacing_m
    if not empty and far.share > params.far_area_max_share:
        for attempt in range(DENSIFY_ATTEMPTS + 1):
            if attempt:
                spacing *= DENSIFY_FACTOR
            rescans.append(f"far area {far.share:.3f} > {params.far_area_max_share}: rescanned with no viewpoint "
                           f"skipped, spacing {spacing:.2f} m")
            current = dataclasses.replace(params, viewpoint_spacing_m=spacing, skip_probability=0.0, max_keyframes=0)
            walk = planner.walk(current)
            current = dataclasses.replace(current, viewpoint_spacing_m=walk.spacing_m)
            spacing = walk.spacing_m
            empty, far = planner.check(walk, params)
            if empty or far.share <= params.far_area_max_share:
                break
    problem = None
    if empty:
        unplanned = set(walk.plan.unplanned)
        problem = "; ".join(f"{names[r]} has no keyframe" + (" (no free cell on the planning grid)"
                                                             if r in unplanned else "") for r in empty)
    elif far.share > params.far_area_max_share:
        problem = (f"{100 * far.share:.1f} % of the traversable area is farther than {params.far_radius_m} m from "
                   f"every keyframe (bound {100 * params.far_area_max_share:.0f} %), even with every viewpoint")
    return CheckedWalk(walk, far, current, rescans, problem)


def plan_basis_scan(scene_dir: Path | str, recipe: Recipe, seed: int, overwrite: bool = False) -> dict:
    """Plan and write ``basis/scan.json`` for one scene; returns its content. Skips if present.

    Raises ``ScanFailed`` (after drawing ``scan.png``, without writing ``scan.json``) when a room gets no
    keyframe or the far-area bound cannot be met.
    """
    layout = SceneLayout(Path(scene_dir))
    if layout.scan_plan.is_file() and not overwrite:
        return fileio.read_json(layout.scan_plan)
    from policy.scene.renderer import MitsubaRenderer

    params: ScanParams = recipe.scan
    tmap = read_traversable_map(layout.traversable_map)
    rooms = scene_rooms(layout, tmap, params)
    n_rooms = len(rooms.names)
    scan_seed = derive_seed(seed, SCAN_SEED_STREAM)
    planner = WalkPlanner(tmap, rooms, scan_seed)
    checked = plan_checked_walk(planner, params)
    walk, far, rescans = checked.walk, checked.far, checked.rescans
    if checked.problem:
        draw_scan(layout.scan_plan.with_suffix(".png"), tmap, walk, rooms, far, None, checked.problem)
        raise ScanFailed(f"{layout.root.name}: {checked.problem}")
    intr = Intrinsics(recipe.render.width, recipe.render.height, recipe.render.focal_px, recipe.render.focal_px,
                      recipe.render.width / 2.0, recipe.render.height / 2.0)

    # Coverage of each room's observable surface.
    small = intr.scaled(COVERAGE_SCALE)
    vertices, triangles, _ = fileio.read_mesh_ply(layout.mesh)
    points = sample_surface(vertices, triangles, params.coverage_samples,
                            np.random.default_rng(derive_seed(scan_seed, SURFACE_STREAM)))
    renderer = MitsubaRenderer(layout.mesh, small)
    depth_at = lambda p: renderer.render(p).depth  # noqa: E731
    height = float(np.median(walk.trajectory.positions[:, 2]))
    observable = observable_points(points, tmap, height, depth_at, small, params.coverage_range_m,
                                   params.coverage_depth_tolerance_m)
    if not observable.any():
        raise ScanFailed(f"{layout.root.name}: no surface is observable from the traversable map")
    pts = points[observable]
    pt_room = point_regions(pts, tmap, rooms.labels)

    def room_coverage(w: ScanWalk) -> tuple[np.ndarray, np.ndarray]:
        seen = seen_mask(pts, w.trajectory.poses(w.keyframes), depth_at, small, params.coverage_range_m,
                         params.coverage_depth_tolerance_m).any(axis=0)
        cov = np.array([seen[pt_room == r].mean() if (pt_room == r).any() else np.nan for r in range(n_rooms)])
        return seen, cov

    seen, cov = room_coverage(walk)
    # A room seen less than the coverage goal gets back what was left out there (its turns, then its skipped
    # viewpoints), one at a time while that helps; the budget may then leave out more elsewhere.
    force_keep, force_look = np.zeros(len(walk.kept), bool), np.zeros(len(walk.kept), bool)
    trials = 0
    for r in sorted((r for r in range(n_rooms) if cov[r] < params.coverage_target), key=lambda r: cov[r]):
        in_r = walk.plan.region == r
        force_keep |= walk.kept & in_r
        force_look |= walk.looks & in_r
        items = [j for j in np.nonzero(walk.kept & ~walk.looks & in_r)[0]] + \
                [j for j in np.nonzero(~walk.kept & in_r)[0]]
        before, restored = cov[r], 0
        for j in items:
            if trials >= COVERAGE_RESCANS or cov[r] >= params.coverage_target:
                break
            trials += 1
            keep, look = force_keep.copy(), force_look.copy()
            keep[j] = look[j] = True
            again = planner.walk(checked.params, keep, look)
            a_empty, a_far = planner.check(again, params)
            if a_empty or a_far.share > params.far_area_max_share:
                continue
            a_seen, a_cov = room_coverage(again)
            if a_cov[r] <= cov[r]:
                continue
            force_keep, force_look, restored = keep, look, restored + 1
            walk, far, seen, cov = again, a_far, a_seen, a_cov
        if restored:
            rescans.append(f"{rooms.names[r]}: coverage {before:.2f} < {params.coverage_target}, {restored} "
                           f"viewpoint(s) or turn(s) restored: {cov[r]:.2f}, {len(walk.keyframes)} keyframes")

    traj, keys = walk.trajectory, walk.keyframes
    key_room = planner.keyframe_rooms(walk)
    room_cells = [rooms.labels == r for r in range(n_rooms)]
    room_records = []
    for r in range(n_rooms):
        in_r = walk.plan.region == r
        cells = int(room_cells[r].sum())
        room_records.append({
            "room": r,
            "name": rooms.names[r],
            "traversable_m2": round(cells * tmap.resolution ** 2, 4),
            "keyframes": int((key_room == r).sum()),
            "coverage": None if math.isnan(cov[r]) else round(float(cov[r]), 4),
            "observable_points": int((pt_room == r).sum()),
            "viewpoints": int((in_r & walk.kept).sum()),
            "viewpoints_skipped": int((in_r & walk.skipped).sum()),
            "turns_left_out": int((in_r & walk.kept & ~walk.looks).sum()),
            "far_area_share": round(float(far.far[room_cells[r]].sum()) / max(cells, 1), 4),
        })
    dense_name = stream_name(params.keyframe_translation_m, params.keyframe_rotation_deg)
    plan = {
        "stream": dense_name,
        "sparse_stream": stream_name(params.keyframe_translation_m, params.keyframe_rotation_deg, sparse=True)
        if params.sparse else None,
        "intrinsics": {"width": intr.width, "height": intr.height, "fx": intr.fx, "fy": intr.fy,
                       "cx": intr.cx, "cy": intr.cy},
        "keyframes": [{"name": f"frame-{i:06d}", "trajectory_index": int(k), "room": int(key_room[i]),
                       "world_from_cam": traj.pose(int(k)).tolist()} for i, k in enumerate(keys)],
        "sparse_keyframes": [f"frame-{i:06d}" for i in sparse_keyframes(np.arange(len(keys)))]
        if params.sparse else [],
        "coverage": round(float(seen.mean()), 6),  # of the observable surface
        "observable_surface_fraction": round(float(observable.mean()), 6),
        "coverage_target": params.coverage_target,
        "rooms_from": rooms.source,
        "rooms_note": rooms.note,
        "rooms": room_records,
        "far_area": {"radius_m": params.far_radius_m, "share": round(far.share, 6),
                     "largest_region_m2": round(far.largest_m2, 4), "max_share": params.far_area_max_share},
        "frame_budget": {"min_keyframes": params.min_keyframes, "max_keyframes": params.max_keyframes,
                         "met": bool(walk.budget_met and len(keys) >= params.min_keyframes)},
        "rescans": rescans,
        "trajectory_length_m": round(traj.length_m, 3),
        "viewpoints": traj.viewpoints.round(3).tolist(),
        "viewpoints_skipped": walk.plan.grid.to_world(walk.plan.cells[walk.skipped]).round(3).tolist(),
        "viewpoint_spacing_m": round(checked.params.viewpoint_spacing_m, 4),
        "skip_probability": params.skip_probability,
        "seed": int(seed),
    }
    draw_scan(layout.scan_plan.with_suffix(".png"), tmap, walk, rooms, far, room_records)
    fileio.write_json(layout.scan_plan, plan)
    return plan


def draw_scan(path: Path, tmap: TraversableMap, walk: ScanWalk, rooms: Rooms, far, records: list[dict] | None,
              problem: str | None = None) -> None:
    """Top view: rooms tinted, far area hatched red, walked path, keyframes as small view cones, skipped
    viewpoints as crosses, and per room its keyframes and coverage."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    traj, keys = walk.trajectory, walk.keyframes
    h, w = tmap.shape
    extent = (tmap.origin[0], tmap.origin[0] + w * tmap.resolution, tmap.origin[1], tmap.origin[1] + h * tmap.resolution)
    fig, ax = plt.subplots(figsize=(6.5, 6.5 * h / max(w, 1) + 0.9), dpi=110)
    rgb = np.full((h, w, 3), 0.35)
    for r in range(len(rooms.names)):
        rgb[rooms.labels == r] = ROOM_TINTS[r % len(ROOM_TINTS)]
    rgb[far.far] = 0.3 * rgb[far.far] + 0.7 * np.array([0.85, 0.1, 0.1])
    ax.imshow(rgb, extent=extent, interpolation="nearest")
    ax.plot(traj.positions[:, 0], traj.positions[:, 1], "-", color="tab:blue", lw=1, label="scan path")
    for k in keys:
        x, y = traj.positions[k, :2]
        yaw = traj.yaw[k]
        for side in (-0.5, 0.5):  # a 60-degree view cone, 0.4 m long
            a = yaw + side * math.radians(60)
            ax.plot([x, x - 0.4 * math.sin(a)], [y, y + 0.4 * math.cos(a)], "-", color="tab:orange", lw=0.8)
    ax.plot(traj.positions[keys, 0], traj.positions[keys, 1], "o", color="tab:red", ms=2.5, label=f"{len(keys)} keyframes")
    if walk.skipped.any():
        sk = walk.plan.grid.to_world(walk.plan.cells[walk.skipped])
        ax.plot(sk[:, 0], sk[:, 1], "x", color="black", ms=5, label=f"{int(walk.skipped.sum())} viewpoints skipped")
    for r in range(len(rooms.names)):
        rc = np.argwhere(rooms.labels == r)
        if not len(rc):
            continue
        cx, cy = tmap.cell_to_world(rc.mean(axis=0)[None].round().astype(np.int64))[0]
        text = rooms.names[r]
        if records is not None:
            rec = records[r]
            cov = "-" if rec["coverage"] is None else f"{100 * rec['coverage']:.0f} %"
            text += f"\n{rec['keyframes']} kf, cov {cov}"
        ax.text(cx, cy, text, fontsize=6.5, ha="center", va="center",
                bbox={"boxstyle": "round,pad=0.2", "fc": "white", "alpha": 0.7, "lw": 0})
    title = f"far > {far.radius_m:g} m: {100 * far.share:.1f} % of the traversable area (red)"
    if problem:
        title = "SCAN FAILED: " + problem
    ax.set_title(title, fontsize=7.5, color="tab:red" if problem else "black", wrap=True)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal")
    ax.legend(loc="upper right", fontsize=6.5)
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
    try:
        plan = plan_basis_scan(args.scene, load_recipe(args.recipe), args.seed, args.overwrite)
    except ScanFailed as e:
        print(f"scan failed: {e}")
        return 1
    rooms = ", ".join(f"{r['name']} {r['keyframes']}" for r in plan["rooms"])
    print(f"{len(plan['keyframes'])} keyframes ({rooms}), coverage {plan['coverage']:.3f}, "
          f"far area {plan['far_area']['share']:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
