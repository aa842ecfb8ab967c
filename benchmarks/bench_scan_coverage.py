"""How the basis scans cover the acl-synthetic scenes: keyframes per scene, far area, rooms without keyframes.

Builds the ``scene`` and ``scan`` stages of the recipe's scenes (``orchestrate.build``) and reads each
scene's ``basis/scan.json``:

- keyframes per train / val / test scene (mean, min, max) against the paper's 58.0 train and 54.45 test
  (supplement, Table 6);
- the far area: the share of the traversable area farther than 2 m (geodesic, along the traversable map)
  from every keyframe position, recomputed here from the map and the keyframe poses; its largest
  connected region;
- rooms without a keyframe (rooms of scene.yaml, as ``scan.json`` records them), scan-stage failures
  and scenes whose rooms could not be taken from the plan;
- coverage of the observable surface, overall and of the worst room; the scan stage's time per scene.

Environment: ``ACLKIT_BENCH_SCAN_RECIPE`` (default ``acl-synthetic``), ``ACLKIT_BENCH_SCAN_WORK`` (a folder
to build in and keep: a rerun reuses its scene stage and scans again; default a temporary folder),
``ACLKIT_BENCH_SCAN_LIMIT`` (at most this many scenes of each split; default all).

The planner before this benchmark (keyframes in walking order until 60 % of the observable surface was
seen, so the end of the tour was cut), run once by hand on the same 40 scenes as
``results/scan_coverage.json`` (not in this benchmark: that planner is gone): keyframes per train / val /
test scene 28.9 (11-67) / 47.4 / 34.6 (14-73); far area 0.199 on average, at most 0.526, above 0.10 in
11 of 15 train, 2 of 5 val and 15 of 20 test scenes, largest far region 20.6 m^2; 6 of 95 rooms without a
keyframe; coverage 0.61. The issue measured 32.0 (8-57) keyframes per test scene on its build.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np

PAPER_KEYFRAMES = {"train": 58.0, "test": 54.45}
FAR_RADIUS_M = 2.0
FAR_BOUND = 0.10


def _build(recipe_name: str, work: Path, limit: int | None) -> tuple[list, float, float, Path]:
    """The scene stage into ``work/scene-stage`` (kept: a rerun reuses it), then the scan stage of today's
    planner on hard-linked copies in ``work/scan``. Returns ((spec, scan result) pairs, scene seconds, scan
    seconds, the dataset folder scanned)."""
    import shutil

    from aclkit import recipe as recipes
    from orchestrate.build import SceneTask, run_scene_task, write_dataset_skeleton

    recipe = recipes.load_recipe(recipe_name)
    scenes_out, scan_out = work / "scene-stage", work / "scan"
    specs = write_dataset_skeleton(recipe, scenes_out)
    if limit is not None:
        specs = [s for s in specs if s.index < limit]
    t0 = time.perf_counter()
    built = {s.scene_id: run_scene_task(SceneTask(s, scenes_out / "recipe.yaml", scenes_out / "scenes" / s.scene_id,
                                                  ("scene",))) for s in specs}
    scene_s = time.perf_counter() - t0
    if scan_out.exists():
        shutil.rmtree(scan_out)
    write_dataset_skeleton(recipe, scan_out)
    t0 = time.perf_counter()
    results = []
    for s in specs:
        src, dst = scenes_out / "scenes" / s.scene_id, scan_out / "scenes" / s.scene_id
        if built[s.scene_id].status == "failed":
            results.append((s, built[s.scene_id]))
            continue
        shutil.copytree(src, dst, copy_function=os.link)  # stages write new files: the links stay intact
        results.append((s, run_scene_task(SceneTask(s, scan_out / "recipe.yaml", dst, ("scene", "scan")))))
    return results, scene_s, time.perf_counter() - t0, scan_out


def _scene_row(spec, result, scene_dir: Path) -> dict:
    from aclkit import fileio
    from aclkit.scene_format import SceneLayout, read_build_failure, read_traversable_map
    from pipeline.coverage import far_area

    layout = SceneLayout(scene_dir)
    row = {"scene": spec.scene_id, "split": spec.split, "status": result.status}
    if result.status == "failed":
        row["failure"] = result.detail or read_build_failure(scene_dir)
        return row
    plan = fileio.read_json(layout.scan_plan)
    tmap = read_traversable_map(layout.traversable_map)
    poses = np.array([k["world_from_cam"] for k in plan["keyframes"]])
    far = far_area(tmap, poses[:, :2, 3], FAR_RADIUS_M)
    rooms = plan["rooms"]
    row.update({
        "keyframes": len(plan["keyframes"]),
        "far_area_share": round(far.share, 4),
        "far_largest_m2": round(far.largest_m2, 3),
        "rooms_from": plan["rooms_from"],
        "rooms": [{"name": r["name"], "keyframes": r["keyframes"], "coverage": r["coverage"]} for r in rooms],
        "rooms_without_keyframes": sum(r["keyframes"] == 0 for r in rooms),
        "coverage": plan["coverage"],
        "room_coverage_min": min((r["coverage"] for r in rooms if r["coverage"] is not None), default=None),
        "traversable_m2": round(float(tmap.free.sum()) * tmap.resolution ** 2, 3),
        "trajectory_length_m": plan["trajectory_length_m"],
        "rescans": plan["rescans"],
    })
    return row


def run() -> dict:
    recipe_name = os.environ.get("ACLKIT_BENCH_SCAN_RECIPE", "acl-synthetic")
    limit = int(os.environ["ACLKIT_BENCH_SCAN_LIMIT"]) if os.environ.get("ACLKIT_BENCH_SCAN_LIMIT") else None
    work = os.environ.get("ACLKIT_BENCH_SCAN_WORK")
    with tempfile.TemporaryDirectory(prefix="bench-scan-") as tmp:
        built, scene_s, scan_s, out = _build(recipe_name, Path(work) if work else Path(tmp), limit)
        rows = [_scene_row(spec, res, out / "scenes" / spec.scene_id) for spec, res in built]
    ok = [r for r in rows if r["status"] != "failed"]
    metrics: dict[str, dict] = {}

    def put(name, value, unit):
        metrics[name] = {"value": value if not isinstance(value, float) else round(value, 4), "unit": unit}

    for split in ("train", "val", "test"):
        counts = [r["keyframes"] for r in ok if r["split"] == split]
        if not counts:
            continue
        put(f"keyframes_{split}_mean", float(np.mean(counts)), "keyframes per scene")
        put(f"keyframes_{split}_min", int(min(counts)), "keyframes")
        put(f"keyframes_{split}_max", int(max(counts)), "keyframes")
        if split in PAPER_KEYFRAMES:
            put(f"keyframes_{split}_vs_paper", float(np.mean(counts)) / PAPER_KEYFRAMES[split] - 1.0,
                f"relative difference to the paper's {PAPER_KEYFRAMES[split]} (target within +-0.15)")
    shares = [r["far_area_share"] for r in ok]
    if ok:
        put("far_area_share_mean", float(np.mean(shares)), f"share of traversable area > {FAR_RADIUS_M} m from keyframes")
        put("far_area_share_max", float(np.max(shares)), "share (bound 0.10)")
        put("scenes_over_far_bound", int(sum(s > FAR_BOUND for s in shares)), "scenes")
        put("far_largest_region_m2_max", float(max(r["far_largest_m2"] for r in ok)), "m^2")
        put("rooms_without_keyframes", int(sum(r["rooms_without_keyframes"] for r in ok)), "rooms")
        put("rooms", int(sum(len(r["rooms"]) for r in ok)), "rooms")
        put("scenes_rooms_from_map", int(sum(r["rooms_from"] != "scene.yaml" for r in ok)),
            "scenes (rooms not taken from scene.yaml)")
        put("coverage_mean", float(np.mean([r["coverage"] for r in ok])), "share of the observable surface")
        put("room_coverage_min", float(min(r["room_coverage_min"] for r in ok if r["room_coverage_min"] is not None)),
            "share of a room's observable surface")
        put("scenes_rescanned", int(sum(bool(r["rescans"]) for r in ok)), "scenes (a budget or check replanned)")
    put("scenes", len(rows), "scenes")
    put("scan_failures", int(sum(r["status"] == "failed" for r in rows)), "scenes (scene or scan stage failed)")
    put("scan_s_per_scene", scan_s / max(len(rows), 1), "s (scan stage, this machine)")
    put("scene_s_per_scene", scene_s / max(len(rows), 1), "s (scene stage, about 0 when reused)")
    return {"name": "scan_coverage", "metrics": metrics,
            "settings": {"recipe": recipe_name, "limit_per_split": limit, "far_radius_m": FAR_RADIUS_M,
                         "paper_keyframes": PAPER_KEYFRAMES, "scenes": rows}}
