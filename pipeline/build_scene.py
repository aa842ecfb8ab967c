"""Build one procedural scene folder: ``python -m pipeline.build_scene --recipe R --scene-id ID --split S --seed N --out DIR``.

Runs in its own process (``orchestrate.build`` starts one per scene). Steps:

1. the scene's target floor area: its stratum of the split's area
   distribution when the scene belongs to the recipe, else a draw from its seed;
2. attempts: plan (pure Python), checks on the plan (intersections, rooms,
   doorways), mesh, traversable map, checks on the map (free area, every room
   and doorway reachable); a rejected attempt moves on to the next derived
   seed ``derive_seed(seed, attempt)`` and is recorded;
3. writes mesh/scene.ply, mesh/scene.xml, maps/traversable.{yaml,png},
   preview.png, scene.blend (bpy), scene.yaml (with every room's footprint,
   which the scan stage reads) and finally manifest.json.

Success is the manifest; the exit code is 0 on success, 1 when every attempt
was rejected, 2 on bad input.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from aclkit import recipe as recipes
from aclkit.fileio import FormatError
from aclkit.recipe import Recipe
from aclkit.scene_format import SceneLayout, SceneMetadata, write_manifest, write_metadata
from pipeline.checks import map_problems, plan_problems
from pipeline.meshing import SceneMesh, build_mesh
from pipeline.scene_folder import GENERATOR, emitters_from_lights, map_statistics, plain, write_mesh_map_preview
from pipeline.scene_plan import (ScenePlan, object_counts, plan_scene, plan_statistics, room_footprints,
                                 stratified_quantile, target_area)
from pipeline.shapes import off_axis_area_fraction
from pipeline.traversable import MapResult, compute_map

log = logging.getLogger("aclkit.pipeline")

_AREA_STREAM = 101  # derive_seed stream for the area strata, apart from scene seeds


@dataclass
class BuiltScene:
    plan: ScenePlan
    mesh: SceneMesh
    map_result: MapResult
    seed_used: int
    attempts: list[dict[str, Any]]
    area_target_m2: float


def area_target(recipe: Recipe, scene_id: str, split: str, seed: int) -> tuple[float, str]:
    """Target floor area (m^2) and how it was chosen ("stratum i/n" or "seed draw")."""
    specs = [s for s in recipes.scene_specs(recipe) if s.scene_id == scene_id and s.split == split]
    jitter = float(np.random.Generator(np.random.PCG64(recipes.derive_seed(seed, _AREA_STREAM))).uniform())
    if specs:
        count = recipe.splits.count(split)
        split_seed = recipes.derive_seed(recipe.seed, _AREA_STREAM, recipes.SPLIT_STREAMS[split])
        q = stratified_quantile(specs[0].index, count, split_seed, jitter)
        return target_area(recipe.scene, split, q), f"stratum {specs[0].index}/{count}"
    return target_area(recipe.scene, split, jitter), "seed draw"


def attempt_seed(seed: int, attempt: int) -> int:
    """Attempt 0 uses the scene's seed; regenerations use derived seeds."""
    return seed if attempt == 0 else recipes.derive_seed(seed, attempt)


def generate(recipe: Recipe, seed: int, area_m2: float) -> BuiltScene:
    """Plan, mesh and map a scene, regenerating until every check passes; RuntimeError if none does."""
    attempts: list[dict[str, Any]] = []
    for k in range(recipe.scene.max_attempts):
        s = attempt_seed(seed, k)
        rng = np.random.Generator(np.random.PCG64(s))
        try:
            plan = plan_scene(recipe.scene, area_m2, rng, s)
        except ValueError as e:
            attempts.append({"seed": s, "rejected": f"floor plan: {e}"})
            continue
        problems = plan_problems(plan, recipe.scene)
        if problems:
            attempts.append({"seed": s, "rejected": "; ".join(problems[:3])})
            continue
        mesh = build_mesh(plan.object_panels(), plan.materials, recipe.scene.texture_spacing_m,
                          recipe.scene.plain_spacing_m)
        b = plan.bounds
        result = compute_map(mesh.vertices, mesh.faces, recipe.map, floor_z=0.0,
                             xy_bounds=(np.array(b.lo[:2]), np.array(b.hi[:2])))
        problems = map_problems(plan, result.tmap, recipe.map)
        if problems:
            attempts.append({"seed": s, "rejected": "; ".join(problems[:3])})
            continue
        attempts.append({"seed": s, "rejected": None})
        return BuiltScene(plan, mesh, result, s, attempts, area_m2)
    raise RuntimeError(f"no acceptable scene in {recipe.scene.max_attempts} attempts: {attempts}")


def build(recipe: Recipe, scene_id: str, split: str, seed: int, out: Path, with_blend: bool = True) -> SceneMetadata:
    """Generate and write one scene folder (see the module docstring)."""
    t0 = time.perf_counter()
    area, how = area_target(recipe, scene_id, split, seed)
    built = generate(recipe, seed, area)
    t1 = time.perf_counter()
    log.info("%s: plan + mesh + map in %.1f s (%d attempt(s)), %d triangles", scene_id, t1 - t0,
             len(built.attempts), len(built.mesh.faces))
    layout = SceneLayout(out)
    plan, mesh = built.plan, built.mesh
    # The top view looks down from just under the ceiling, past the ceiling fittings.
    ceiling = min(r.height for r in plan.floor.rooms)
    fittings = [i for i, name in enumerate(mesh.object_names) if name.endswith("-lights") or name.endswith("-ceiling")]
    shown = mesh.faces[~np.isin(mesh.face_object, fittings)]
    write_mesh_map_preview(layout, mesh.vertices, mesh.colors, mesh.faces, emitters_from_lights(plan.lights),
                           built.map_result, ceiling - 1e-4, f"{scene_id} (seed {built.seed_used})",
                           f"aclkit scene {scene_id} seed {built.seed_used}", preview_faces=shown)
    stats = plan_statistics(plan)
    stats.update(map_statistics(built.map_result))
    stats.update({
        "requested_seed": seed,
        "area_target_m2": round(area, 4),
        "area_target_from": how,
        "attempts": built.attempts,
        "vertices": int(len(mesh.vertices)),
        "triangles": int(len(mesh.faces)),
        "off_axis_area_fraction": round(off_axis_area_fraction(mesh.vertices, mesh.faces), 4),
        "objects_in_mesh": len(mesh.object_names),
    })
    if with_blend:
        from pipeline.blender_scene import build_blend

        counts = build_blend(plan, mesh, recipe.render, layout.blend,
                             {"aclkit_scene_id": scene_id, "aclkit_seed": built.seed_used, "aclkit_recipe": recipe.name})
        stats["blender"] = counts
    log.info("%s: written in %.1f s", scene_id, time.perf_counter() - t1)
    vmin, vmax = mesh.vertices.min(0), mesh.vertices.max(0)
    meta = SceneMetadata(scene_id=scene_id, seed=built.seed_used, recipe=recipe.name, generator=GENERATOR, split=split,
                         area_m2=round(plan.floor.floor_area, 4), rooms=len(plan.floor.rooms),
                         bounds_min=[float(v) for v in vmin], bounds_max=[float(v) for v in vmax],
                         object_counts=object_counts(plan), statistics=plain(stats),
                         room_footprints=room_footprints(plan))
    write_metadata(layout, meta)
    write_manifest(out)
    return meta


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pipeline.build_scene", description=__doc__.splitlines()[0])
    ap.add_argument("--recipe", required=True, help="recipe name or YAML path")
    ap.add_argument("--scene-id", required=True)
    ap.add_argument("--split", required=True, choices=(*recipes.SPLITS, "unassigned"))
    ap.add_argument("--seed", required=True, type=int)
    ap.add_argument("--out", required=True, type=Path, help="scene folder to write")
    ap.add_argument("--no-blend", action="store_true", help="skip Blender (mesh, map and metadata only)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        recipe = recipes.load_recipe(args.recipe)
        build(recipe, args.scene_id, args.split, args.seed, args.out, with_blend=not args.no_blend)
    except FormatError as e:
        log.error("%s", e)
        return 2
    except RuntimeError as e:
        log.error("%s", e)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
