"""Where a U_cd lattice frame's time goes, and what the RANSAC attempt cap costs in accuracy.

The uncertainty stage spends almost all of its time on lattice frames: each
lattice pose is rendered from the world (what the camera sees), localised,
and its estimate checked by coloured ICP (with the stop-rule evidence for
stop candidates); for the paper's U_cd the same pose is also rendered from
the scene model D_scene and localised. This benchmark replays those parts on
lattice poses of one acl-synthetic scene in one process with one thread (a
stage worker's setting) and times each in process CPU time, which a shared
machine disturbs less than wall time.

It then localises the same world frames with the same seeds under several
caps on RANSAC's hypothesis-generation attempts (``max_generation_attempts``)
and reports, against the reference's 6000, the share of frames within
5 cm / 5 deg, the frames whose verdict changes, and the time per query: the
evidence behind ``FAST_QUERY``'s cap. "Before" (a lattice pose as the stage
ran it before the scene-model frames, the cap and the overlap gate of the
stop evidence) and "now" are measured on the same frames in the same run.

Scene: ``$ACL_BENCH_SCENE`` (a scene folder with mesh, model and relocaliser),
else the first of acl-synthetic-test-00 / -train-00 that has them.
"""

from __future__ import annotations

import dataclasses
import os
import time
from pathlib import Path

import numpy as np

from aclkit import fileio
from aclkit.conventions import PlanarPose, pose_error, world_from_cam_planar
from aclkit.recipe import REPO_ROOT
from orchestrate.benchrun import bench_scene
from aclkit.scene_format import SceneLayout, read_intrinsics, read_traversable_map

CANDIDATES = ("acl-synthetic-test-00", "acl-synthetic-train-00")
NODES = 30  # lattice nodes sampled (x 12 headings)
SEED = 11
CAPS = (6000, 3000, 2000, 1000)  # 6000: the reference relocaliser's setting


def _scene() -> Path:
    return bench_scene([f"data/acl-synthetic/scenes/{c}" for c in CANDIDATES],
                       ("relocaliser/model.npz", "model/mesh.ply"), "acl-synthetic scene")


def _cpu(fn, *args):
    t = time.process_time()
    out = fn(*args)
    return out, 1000.0 * (time.process_time() - t)


def run() -> dict:
    from policy.camera_uncertainty.stop_rules import STOP_EVIDENCE_BELOW
    from policy.relocaliser.relocaliser import FAST_QUERY
    from policy.scene.renderer import scene_mesh_for_rendering
    from policy.scene_uncertainty.camera_driven import _empty_stop_evidence, _stop_evidence, lattice_nodes
    from policy.scene_uncertainty.workers import SceneWorker

    root = _scene()
    lay = SceneLayout(root)
    intr = read_intrinsics(lay.stream(fileio.read_json(lay.scan_plan)["stream"]) / "intrinsics.yaml")
    wk = SceneWorker(root, intr, threads=1, own_process=True)
    tmap = read_traversable_map(lay.traversable_map)
    nodes = lattice_nodes(tmap, 0.25)
    pick = nodes[np.random.default_rng(SEED).choice(len(nodes), min(NODES, len(nodes)), replace=False)]
    poses = [world_from_cam_planar(PlanarPose(float(x), float(y), 2.0 * np.pi * j / 12))
             for x, y in pick for j in range(12)]
    # warm-up: kernels compiled / loaded from numba's cache, renderers' first frames
    f0 = wk.renderer.render(poses[0])
    wk.model_renderer.render(poses[0])
    wk.reloc.localise(f0.color, f0.depth, intr, np.random.default_rng(0))
    checker = wk.stop_checker
    # The stage's parts, as its work items run them (camera_driven._cd_task), with today's FAST_QUERY ...
    parts = {k: [] for k in ("render_world", "localise_world", "icp_and_stop_evidence", "render_model",
                             "localise_model")}
    # ... and what the lattice's stop evidence cost before it was gated on the reference overlap: the
    # extra checks of the frames the old gate (U_cu alone) measured and the new one skips, run here too.
    ungated_extra = []
    frames, candidates, ungated = [], 0, 0
    for f, pose in enumerate(poses):
        world, ms = _cpu(wk.renderer.render, pose)
        parts["render_world"].append(ms)
        found, ms = _cpu(wk.reloc.localise, world.color, world.depth, intr, np.random.default_rng([SEED, f]))
        parts["localise_world"].append(ms)
        frames.append(world)
        if found:
            cu_deg, cu_cm = np.zeros((1, 1), np.float32), np.zeros((1, 1), np.float32)
            stop = _empty_stop_evidence(1, 1)
            _, ms = _cpu(_stop_evidence, wk, world, found, 0, 0, cu_deg, cu_cm, stop)
            parts["icp_and_stop_evidence"].append(ms)
            candidates += int(np.isfinite(stop["refined_deg"][0, 0]))
            if (cu_deg[0, 0] < STOP_EVIDENCE_BELOW and cu_cm[0, 0] < STOP_EVIDENCE_BELOW
                    and not np.isfinite(stop["refined_deg"][0, 0])):
                ungated += 1
                reg = checker.estimator.register(world.color, world.depth, found[0].world_from_cam)
                _, ms = _cpu(checker.extra, world.color, world.depth, found[0].world_from_cam, reg,
                             [h.world_from_cam for h in found[1:]])
                ungated_extra.append(ms)
        model, ms = _cpu(wk.model_renderer.render, pose)
        parts["render_model"].append(ms)
        _, ms = _cpu(wk.reloc.localise, model.color, model.depth, intr, np.random.default_rng([SEED, f, 1]))
        parts["localise_model"].append(ms)
    n = len(poses)
    mean = {k: float(np.sum(v)) / n for k, v in parts.items()}
    metrics = {f"{k}_cpu_ms_per_frame": {"value": round(v, 1), "unit": f"ms (mean over {n} lattice poses)"}
               for k, v in mean.items()}
    total = sum(mean.values())
    metrics["lattice_pose_cpu_ms"] = {"value": round(total, 1), "unit": "ms (every part, both renders)"}
    for k, v in mean.items():
        metrics[f"{k}_share"] = {"value": round(v / total, 3), "unit": "of a lattice pose"}
    metrics["stop_evidence_frames"] = {"value": candidates,
                                       "unit": f"of {n} (U_cu < {STOP_EVIDENCE_BELOW:g}, reference overlap gate)"}
    metrics["stop_evidence_frames_ungated"] = {"value": candidates + ungated,
                                               "unit": f"of {n} (U_cu < {STOP_EVIDENCE_BELOW:g} alone: before)"}

    reference, cap_ms = None, {}
    for cap in CAPS:
        cfg = dataclasses.replace(wk.reloc.config, ransac=dataclasses.replace(FAST_QUERY.ransac,
                                                                              max_generation_attempts=cap))
        reloc = wk.reloc.with_query_settings(cfg)
        ok, found, ms = np.zeros(n, bool), np.zeros(n, bool), []
        for f, (pose, fr) in enumerate(zip(poses, frames)):
            hyps, t = _cpu(reloc.localise, fr.color, fr.depth, intr, np.random.default_rng([SEED, f]))
            ms.append(t)
            if hyps:
                found[f] = True
                deg, cm = pose_error(hyps[0].world_from_cam, pose)
                ok[f] = deg < 5.0 and cm < 5.0
        if reference is None:
            reference = ok
        cap_ms[cap] = float(np.mean(ms))
        metrics[f"cap{cap}_localise_cpu_ms"] = {"value": round(cap_ms[cap], 1), "unit": "ms per query"}
        metrics[f"cap{cap}_success"] = {"value": round(100.0 * ok.mean(), 2), "unit": "% within 5 cm / 5 deg"}
        metrics[f"cap{cap}_estimates"] = {"value": int(found.sum()), "unit": f"of {n} frames"}
        metrics[f"cap{cap}_verdicts_changed"] = {
            "value": int((ok != reference).sum()),
            "unit": f"frames vs cap {CAPS[0]} ({int((ok & ~reference).sum())} gained, "
                    f"{int((~ok & reference).sum())} lost)"}
    # Before this benchmark's changes a lattice pose was the world frame alone: render, a query capped at
    # 6000 attempts, ICP and the evidence of every frame with U_cu < 20 (measured above, same frames).
    before = (mean["render_world"] + cap_ms[CAPS[0]] + mean["icp_and_stop_evidence"]
              + float(np.sum(ungated_extra)) / n)
    world_now = mean["render_world"] + mean["localise_world"] + mean["icp_and_stop_evidence"]
    metrics["before_world_pose_cpu_ms"] = {"value": round(before, 1),
                                           "unit": "ms (world frame only, cap 6000, ungated evidence)"}
    metrics["now_world_pose_cpu_ms"] = {"value": round(world_now, 1), "unit": "ms (world frame only)"}
    metrics["world_pose_speedup"] = {"value": round(before / world_now, 2), "unit": "x (same frames, same run)"}
    metrics["now_with_model_frame_vs_before"] = {"value": round(total / before, 2),
                                                 "unit": "x (world + scene-model frame now / world frame before)"}
    return {"name": "lattice_frame", "metrics": metrics,
            "settings": {"scene": str(root.relative_to(REPO_ROOT) if root.is_relative_to(REPO_ROOT) else root),
                         "world_mesh": scene_mesh_for_rendering(root).name, "model_mesh": "model/mesh.ply",
                         "nodes": len(pick), "headings": 12, "frame": [intr.width, intr.height],
                         "threads": 1, "fast_query": FAST_QUERY.to_dict(), "caps": list(CAPS),
                         "timing": "process CPU time (time.process_time), one thread",
                         "load_average_1min_start": os.getloadavg()[0]}}
