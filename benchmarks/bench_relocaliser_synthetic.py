"""The relocaliser on a synthetic scene: near the basis scan vs anywhere, Cycles vs fast-renderer frames.

One `mini` test scene is built, scanned and rendered (the basis stream, Cycles).
The forest is adapted to that stream. Query poses:

* near: keyframe poses moved by N(0, 10 cm) in x, y and turned by N(0, 10 deg);
* random: uniform over the traversable map, random heading, camera at 1 m
  (the paper's No-movement setting; it reports ~9% on its hard test starts).

Each query pose is rendered three times: by Cycles (as the basis stream), by
the Mitsuba fast renderer the training side uses (``scene_renderer``: the lit
mesh of the "shade" stage, ``pipeline.vertex_lighting``), and by the same
renderer on the unlit albedo mesh (``mesh/scene.ply``, what the fast renderer
showed before the shade stage). The accuracy differences are the colour gap
between the renderers; the colour error (mean absolute difference in 8-bit
levels from the Cycles frame, where both have depth) measures it directly.
"""

from __future__ import annotations

import math
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from aclkit import fileio
from aclkit.conventions import Intrinsics, PlanarPose, planar_from_world_from_cam, world_from_cam_planar
from aclkit.recipe import load_recipe, scene_specs, to_dict
from aclkit.scene_format import (Frame, SceneLayout, read_frame, read_traversable_map, write_frame,
                                 write_intrinsics)

N_QUERIES = 25  # per kind
SEED = 7


def _query_poses(plan: dict, tmap, rng: np.random.Generator) -> dict[str, list[np.ndarray]]:
    keys = [np.array(k["world_from_cam"]) for k in plan["keyframes"]]
    near = []
    while len(near) < N_QUERIES:
        p = planar_from_world_from_cam(keys[int(rng.integers(len(keys)))])
        q = PlanarPose(p.x + rng.normal(0, 0.1), p.y + rng.normal(0, 0.1), p.yaw + math.radians(rng.normal(0, 10)))
        if tmap.is_free(np.array([[q.x, q.y]]))[0]:
            near.append(world_from_cam_planar(q))
    cells = np.argwhere(tmap.free)
    picks = cells[rng.choice(len(cells), N_QUERIES, replace=False)]
    random = [world_from_cam_planar(PlanarPose(float(x), float(y), float(rng.uniform(0, 2 * math.pi))))
              for x, y in tmap.cell_to_world(picks)]
    return {"near": near, "random": random}


def _accuracy(map_stream: Path, query: Path, out: Path) -> tuple[float, float]:
    from policy.relocaliser.tool import relocalise

    summary = relocalise(map_stream, query, out, seed=SEED)
    return 100.0 * summary["accuracy"]["within_5cm_5deg"], summary["query_ms_median"]


def run() -> dict:
    recipe = load_recipe("mini")
    spec = [s for s in scene_specs(recipe) if s.split == "test"][0]
    rng = np.random.default_rng(SEED)
    metrics = {}
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        fileio.write_yaml(work / "recipe.yaml", to_dict(recipe))
        scene = work / "scene"
        subprocess.run([sys.executable, "-m", "pipeline.build_scene", "--recipe", str(work / "recipe.yaml"),
                        "--scene-id", spec.scene_id, "--split", spec.split, "--seed", str(spec.seed),
                        "--out", str(scene)], check=True, capture_output=True)
        from pipeline.basis_scan import plan_basis_scan

        plan = plan_basis_scan(scene, recipe, spec.seed)
        render = [sys.executable, "-m", "pipeline.render_basis", "--recipe", str(work / "recipe.yaml"), "--scene"]
        subprocess.run(render + [str(scene)], check=True, capture_output=True)
        basis = SceneLayout(scene).stream(plan["stream"])
        intr = Intrinsics(**plan["intrinsics"])
        queries = _query_poses(plan, read_traversable_map(SceneLayout(scene).traversable_map), rng)

        from pipeline.vertex_lighting import shade_scene
        from policy.scene.renderer import MitsubaRenderer, scene_renderer

        t0 = time.perf_counter()
        shade = shade_scene(scene, spec.seed, recipe.shade)  # what the dataset's "shade" stage does
        shade_s = time.perf_counter() - t0
        renderers = {"fast_renderer": scene_renderer(scene, intr),  # the lit mesh
                     "fast_renderer_unlit": MitsubaRenderer(SceneLayout(scene).mesh, intr)}
        for kind, poses in queries.items():
            # Cycles frames of the query poses: the same renderer job, on a copy holding only the queries.
            qscene = work / f"query-{kind}"
            shutil.copytree(scene, qscene, ignore=shutil.ignore_patterns("seq-*"))
            qplan = dict(plan, sparse_stream=None, keyframes=[
                {"name": f"frame-{i:06d}", "trajectory_index": -1, "world_from_cam": p.tolist()}
                for i, p in enumerate(poses)])
            fileio.write_json(SceneLayout(qscene).scan_plan, qplan)
            subprocess.run(render + [str(qscene)], check=True, capture_output=True)
            cycles_dir = SceneLayout(qscene).stream(plan["stream"])
            acc_c, ms = _accuracy(basis, cycles_dir, work / f"out-cycles-{kind}")
            metrics[f"accuracy_{kind}_cycles_frames"] = {"value": round(acc_c, 1), "unit": "%"}
            cycles = [read_frame(cycles_dir, f"frame-{i:06d}", intr) for i in range(len(poses))]
            for which, fast in renderers.items():
                fast_dir = work / f"{which}-{kind}"
                write_intrinsics(fast_dir / "intrinsics.yaml", intr)
                errors = []
                for i, p in enumerate(poses):
                    frame = fast.render(p)
                    write_frame(fast_dir, Frame(f"frame-{i:06d}", frame.color, frame.depth, p))
                    both = (frame.depth > 0) & (cycles[i].depth > 0)
                    errors.append(np.abs(frame.color[both].astype(float) - cycles[i].color[both]).mean())
                acc_f, _ = _accuracy(basis, fast_dir, work / f"out-{which}-{kind}")
                metrics[f"accuracy_{kind}_{which}_frames"] = {"value": round(acc_f, 1), "unit": "%"}
                metrics[f"colour_error_{kind}_{which}"] = {"value": round(float(np.mean(errors)), 2),
                                                           "unit": "levels"}
            gap = acc_c - metrics[f"accuracy_{kind}_fast_renderer_frames"]["value"]
            metrics[f"accuracy_gap_{kind}_cycles_minus_fast"] = {"value": round(gap, 1), "unit": "points"}
            metrics[f"query_ms_median_{kind}"] = {"value": round(ms, 1), "unit": "ms"}
        metrics["shade_stage_s"] = {"value": round(shade_s, 1), "unit": "s"}
    return {
        "name": "relocaliser_synthetic",
        "metrics": metrics,
        "settings": {"scene": spec.scene_id, "recipe": "mini", "width": intr.width, "height": intr.height,
                     "basis_frames": len(plan["keyframes"]), "queries_per_kind": N_QUERIES,
                     "near": "keyframe + N(0, 10 cm) in x, y and N(0, 10 deg) yaw, level camera at 1 m",
                     "random": "uniform free cell, uniform yaw, camera at 1 m", "seed": SEED,
                     "forest": "the shipped forest (split functions trained on the acl-synthetic train split)",
                     "fast_renderer": "scene_renderer: mesh/scene_lit.ply (shade stage); _unlit: mesh/scene.ply",
                     "shade": {"exposure": shade["exposure"], "held_out": shade.get("held_out"),
                               "vertices": shade["vertices"], "triangles": shade["triangles"],
                               "seconds": shade["seconds"]}},
    }
