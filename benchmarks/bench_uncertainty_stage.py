"""The whole ``uncertainty`` stage on one acl-synthetic scene, against the 3-minute target.

Scene: ``$ACL_BENCH_SCENE`` (an acl-synthetic scene folder) if set, else
``acl-synthetic-test-00`` when it is complete with its scene model and
relocaliser, else ``acl-synthetic-train-00`` (the settings say which), copied
to a temporary folder without its Blender file; a copy lacking the model or
the relocaliser gets them from their own stages first (timed separately, not
part of the stage). The stage then runs with the recipe's settings (default
``UncertaintyParams``: 0.25 m lattice x 12 headings, 1000 U_wd frames,
16384 points, one worker process per core). Reported: seconds per part
(U_wd, the U_cd lattice, the map, test starts, pictures), the total against
600 s, per-frame costs inside the workers, and the maps' statistics. The
machine is shared: the load average at start and end is recorded with the
times.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from pathlib import Path

from aclkit import fileio
from orchestrate import build
from aclkit.recipe import REPO_ROOT, load_recipe, scene_specs
from aclkit.scene_format import SceneLayout, verify_manifest

DATASET = REPO_ROOT / "data" / "acl-synthetic"
CANDIDATES = ("acl-synthetic-test-00", "acl-synthetic-train-00")
TARGET_S = 180.0  # issue 27: U_wd, the U_cd lattice with its stop-rule evidence and scene-model frames, starts


def _pick_scene() -> tuple[str, Path]:
    if os.environ.get("ACL_BENCH_SCENE"):  # a scene folder of acl-synthetic (its id from scene.yaml)
        root = Path(os.environ["ACL_BENCH_SCENE"])
        return str(fileio.read_yaml(root / "scene.yaml")["scene_id"]), root
    for scene_id in CANDIDATES:
        root = DATASET / "scenes" / scene_id
        if root.is_dir() and not verify_manifest(root):
            return scene_id, root
    raise FileNotFoundError(f"{DATASET}: none of {CANDIDATES} is a complete scene (build acl-synthetic first)")


def run() -> dict:
    scene_id, source = _pick_scene()
    recipe_file = DATASET / "recipe.yaml"
    recipe = load_recipe(recipe_file)
    spec = next(s for s in scene_specs(recipe) if s.scene_id == scene_id)
    load_start = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="bench-uncertainty-") as tmp:
        work = Path(tmp) / scene_id
        shutil.copytree(source, work, ignore=shutil.ignore_patterns("scene.blend", "*-sparse", "uncertainty",
                                                                    "test_starts.txt", "manifest.json"))
        layout = SceneLayout(work)
        prepared = {}
        for stage, ready in (("model", (layout.scene_model / "points.ply").is_file()),
                             ("relocaliser", layout.relocaliser.is_file())):
            if not ready:
                t = time.perf_counter()
                problem = build.stage_function(stage)(spec, recipe_file, work)
                if problem:
                    raise RuntimeError(f"{scene_id}: stage {stage} failed: {problem}")
                prepared[f"{stage}_stage_s"] = round(time.perf_counter() - t, 1)
        from policy.scene.renderer import scene_mesh_for_rendering
        from policy.scene_uncertainty.stage import build_uncertainty

        mesh = scene_mesh_for_rendering(work).name  # the lit mesh when the scene has had the shade stage
        t = time.perf_counter()
        info = build_uncertainty(work, recipe.uncertainty, seed=spec.seed)
        total = time.perf_counter() - t
    load_end = os.getloadavg()[0]
    timings = info["timings_s"]
    lat, wd, cd = info["lattice"], info["world_driven"], info["camera_driven"]
    metrics = {
        "stage_total_s": {"value": round(total, 1), "unit": "s"},
        "stage_total_vs_target": {"value": round(total / TARGET_S, 2), "unit": f"x of the {TARGET_S:.0f} s target"},
        "world_driven_s": {"value": round(timings["world_driven_s"], 1), "unit": f"s ({wd['frames']} frames)"},
        "lattice_s": {"value": round(timings["lattice_s"], 1), "unit": f"s ({lat['frames']} frames)"},
        "map_and_test_starts_s": {"value": round(timings["camera_driven_map_s"] + timings["test_starts_s"], 2),
                                  "unit": "s"},
        "pictures_s": {"value": round(timings["pictures_s"], 1), "unit": "s"},
        "lattice_wall_ms_per_frame": {"value": round(1000 * timings["lattice_s"] / lat["frames"], 1),
                                      "unit": f"ms ({info['workers']} workers)"},
        "world_driven_wall_ms_per_frame": {"value": round(1000 * timings["world_driven_s"] / wd["frames"], 1),
                                           "unit": f"ms ({info['workers']} workers)"},
        **{f"worker_{k}_ms_per_lattice_frame": {"value": round(v, 1), "unit": "ms (inside one worker)"}
           for k, v in lat["worker_ms_per_frame"].items()},
        "lattice_nodes": {"value": lat["nodes"], "unit": "nodes"},
        "localised_fraction": {"value": round(lat["localised_fraction"], 3), "unit": "of lattice frames"},
        "u_cd_cell_mean": {"value": round(cd["u_cd_cell_mean"], 3), "unit": ""},
        "u_wd_mean": {"value": round(wd["u_wd_mean"], 3), "unit": ""},
        "agreement_pearson_r": {"value": round(info["agreement"].get("pearson_r", float("nan")), 3), "unit": ""},
        **{f"u_cd_world_vs_model_{k}": {"value": round(v, 3), "unit": ""}
           for k, v in (cd.get("world_vs_model") or {}).items() if isinstance(v, float)},
        "test_start_qualifying_fraction": {"value": round(info["test_starts"]["qualifying_fraction"], 3),
                                           "unit": "of the traversable area"},
    }
    return {
        "name": "uncertainty_stage",
        "metrics": metrics,
        "settings": {"scene": scene_id, "scene_split": spec.split, "params": info["params"],
                     "workers": info["workers"], "prepared_in_copy": prepared, "fast_renderer_mesh": mesh,
                     "u_cd_rendered_from": cd.get("rendered_from"),
                     "load_average_1min": {"start": load_start, "end": load_end},
                     "icp_errors": lat.get("icp_errors"), "agreement": info["agreement"],
                     "icp_confident_precision": lat["icp_confident_precision"]},
    }
