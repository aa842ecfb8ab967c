"""Benchmark: seconds and peak memory to build and export one acl-synthetic scene.

Each scene is built exactly as ``make dataset`` builds it: ``python -m
pipeline.build_scene`` in a fresh subprocess (plan, mesh, traversable map,
preview, PLY, Mitsuba XML, .blend, metadata, manifest). Peak memory is the
child's maximum resident set size. Target: <= 60 s and <= 4 GB per scene,
under ~2M triangles, and at least 5 % of the surface area off the world axes
(``off_axis_area_fraction`` of each scene's metadata, also per scene below).
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from aclkit.recipe import REPO_ROOT, load_recipe, recipe_path, scene_specs
from aclkit.scene_format import SceneLayout, read_metadata, verify_manifest

RECIPE = "acl-synthetic"
SCENES = 3  # the first train scene and the first two test scenes


def _build(recipe_file: Path, scene_id: str, split: str, seed: int, out: Path) -> tuple[float, float]:
    """Wall seconds and peak RSS (MB) of one build_scene subprocess."""
    cmd = [sys.executable, "-m", "pipeline.build_scene", "--recipe", str(recipe_file), "--scene-id", scene_id,
           "--split", split, "--seed", str(seed), "--out", str(out)]
    log = out.with_name(out.name + ".log")
    with open(log, "w") as err:
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err, cwd=REPO_ROOT)
        # wait4 gives this child's own rusage, so earlier children do not inflate the peak.
        _, status, usage = os.wait4(proc.pid, 0)
        seconds = time.perf_counter() - t0
    if status != 0 or verify_manifest(out):
        raise RuntimeError(f"{scene_id}: build failed (wait status {status}): {log.read_text()[-2000:]}")
    return seconds, usage.ru_maxrss / 1024.0  # Linux reports kilobytes


def run() -> dict:
    recipe = load_recipe(RECIPE)
    specs = scene_specs(recipe)
    chosen = [s for s in specs if s.split == "train"][:1] + [s for s in specs if s.split == "test"][:SCENES - 1]
    seconds, peaks, triangles, areas, ply_mb, blend_mb, off_axis = [], [], [], [], [], [], {}
    with tempfile.TemporaryDirectory(prefix="bench-scene-") as tmp:
        for spec in chosen:
            out = Path(tmp) / spec.scene_id
            s, peak = _build(recipe_path(RECIPE), spec.scene_id, spec.split, spec.seed, out)
            layout = SceneLayout(out)
            meta = read_metadata(layout)
            seconds.append(s)
            peaks.append(peak)
            triangles.append(meta.statistics["triangles"])
            off_axis[spec.scene_id] = meta.statistics["off_axis_area_fraction"]
            areas.append(meta.area_m2)
            ply_mb.append(layout.mesh.stat().st_size / 2**20)
            blend_mb.append(layout.blend.stat().st_size / 2**20)
    n = len(chosen)
    return {
        "name": "scene_build",
        "metrics": {
            "build_seconds_mean": {"value": round(sum(seconds) / n, 2), "unit": "s"},
            "build_seconds_max": {"value": round(max(seconds), 2), "unit": "s"},
            "peak_memory_max": {"value": round(max(peaks), 1), "unit": "MB"},
            "triangles_mean": {"value": int(sum(triangles) / n), "unit": "triangles"},
            "triangles_max": {"value": int(max(triangles)), "unit": "triangles"},
            "off_axis_area_fraction_min": {"value": round(min(off_axis.values()), 4), "unit": "fraction"},
            "off_axis_area_fraction_mean": {"value": round(sum(off_axis.values()) / n, 4), "unit": "fraction"},
            **{f"off_axis_area_fraction[{k}]": {"value": v, "unit": "fraction"} for k, v in off_axis.items()},
            "floor_area_mean": {"value": round(sum(areas) / n, 2), "unit": "m^2"},
            "ply_size_mean": {"value": round(sum(ply_mb) / n, 2), "unit": "MB"},
            "blend_size_mean": {"value": round(sum(blend_mb) / n, 2), "unit": "MB"},
        },
        "settings": {"recipe": RECIPE, "scenes": [s.scene_id for s in chosen], "target_seconds": 60,
                     "target_memory_mb": 4096},
    }


if __name__ == "__main__":
    import json

    print(json.dumps(run(), indent=2))
