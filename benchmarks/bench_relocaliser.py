"""Passive relocaliser and scene model on the shared real 7-Scenes redkitchen frames.

Split: alternate 50-frame blocks. Map = even blocks (frames 0-49, 100-149,
..., 900-949: 500 frames); query = odd blocks (50-99, 150-199, ...; 350
frames, as 250-299, 550-599 and 850-899 are withheld from the shared copy).
The shipped split functions were trained on the synthetic acl-synthetic train
split only, so the real kitchen is a novel scene for the forest: only the
leaves are adapted to it, as in the paper.

Measured:
* accuracy at 5 cm / 5 deg (no estimate = failure) and median errors, after
  adapting to all 500 map frames and after adapting to a 60-frame stream
  (every 8th map frame, the paper's basis-stream scale);
* adaptation time of the 60-frame stream (target <= 5 s) and query time per
  640x480 frame (target <= 50 ms median); wall and process CPU seconds, and
  the machine's load average (this 2-core machine is shared); also on one
  numba thread, which is faster whenever another process holds a core;
* the same with the FAST_QUERY setting (stride-8 query grid, 256 hypotheses);
* memory: resident-set growth while building and adapting the relocaliser
  (target <= 2 GB per adapted scene) and the saved model's size;
* scene model: TSDF fusion (1.5 cm) of every 2nd map frame, rendered at
  every 10th query pose against the captured depth.
Synthetic scenes (mini / acl-synthetic) do not exist yet: that part is skipped.
"""

from __future__ import annotations

import dataclasses
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from aclkit.conventions import pose_error
from aclkit.exchange import list_7scenes_frames, read_7scenes_frame, read_7scenes_intrinsics
from policy.relocaliser.forest import DEFAULT_FOREST, REDKITCHEN, load_default_forest
from policy.relocaliser.relocaliser import FAST_QUERY, Relocaliser, RelocaliserConfig
from policy.scene.renderer import Open3DRenderer
from policy.scene.model import FusionConfig, build_scene_model, compare_depth, read_mesh

SEED = 0
BASIS_STRIDE = 8  # 500 map frames / 8 -> 63; the first 60 are the 60-frame stream
QUERY_STRIDE_60 = 5  # the 60-frame model is scored on every 5th query frame


def _rss_bytes() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    raise RuntimeError("no VmRSS in /proc/self/status")


def _load() -> float:
    return os.getloadavg()[0]


def _localise_all(reloc: Relocaliser, frames, intr, rng) -> dict:
    errs, wall, cpu, n_est = [], [], [], 0
    for f in frames:
        t, c = time.perf_counter(), time.process_time()
        hyps = reloc.localise(f.color, f.depth, intr, rng)
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
        if hyps:
            n_est += 1
            errs.append(pose_error(hyps[0].world_from_cam, f.world_from_cam))
        else:
            errs.append((np.inf, np.inf))
    e = np.array(errs)
    ok = (e[:, 0] < 5.0) & (e[:, 1] < 5.0)
    return {"accuracy": float(ok.mean()), "median_deg": float(np.median(e[:, 0])),
            "median_cm": float(np.median(e[:, 1])), "estimates": n_est, "frames": len(frames),
            "wall_ms_median": 1000 * float(np.median(wall)), "wall_ms_p90": 1000 * float(np.percentile(wall, 90)),
            "cpu_ms_median": 1000 * float(np.median(cpu))}


def _warm_up(forest, frames, intr) -> None:
    """Compile (or load from numba's cache) every kernel before anything is timed."""
    r = Relocaliser(forest)
    r.adapt(frames[:2], intr, np.random.default_rng(0))
    r.localise(frames[0].color, frames[0].depth, intr, np.random.default_rng(0))


def run() -> dict:
    names = list_7scenes_frames(REDKITCHEN)
    index = {n: int(n[-6:]) for n in names}
    map_names = [n for n in names if (index[n] // 50) % 2 == 0]
    query_names = [n for n in names if (index[n] // 50) % 2 == 1]
    intr = read_7scenes_intrinsics(REDKITCHEN, 640, 480)
    map_frames = [read_7scenes_frame(REDKITCHEN, n)[0] for n in map_names]
    query_frames = [read_7scenes_frame(REDKITCHEN, n)[0] for n in query_names]
    forest = load_default_forest()
    _warm_up(forest, map_frames, intr)
    load_start = _load()

    # 60-frame basis stream: adaptation time and its accuracy.
    basis = map_frames[::BASIS_STRIDE][:60]
    reloc60 = Relocaliser(forest, RelocaliserConfig(num_threads=1))
    t = time.perf_counter()
    reloc60.adapt(basis, intr, np.random.default_rng(SEED))
    adapt60_wall_1t = time.perf_counter() - t
    del reloc60
    reloc60 = Relocaliser(forest)
    t, c = time.perf_counter(), time.process_time()
    reloc60.adapt(basis, intr, np.random.default_rng(SEED))
    adapt60_wall, adapt60_cpu = time.perf_counter() - t, time.process_time() - c
    q60 = _localise_all(reloc60, query_frames[::QUERY_STRIDE_60], intr, np.random.default_rng(SEED + 1))
    del reloc60

    # All 500 map frames: the main accuracy figure, query time and memory.
    rss0 = _rss_bytes()
    reloc = Relocaliser(forest)
    t = time.perf_counter()
    reloc.adapt(map_frames, intr, np.random.default_rng(SEED))
    adapt500_wall = time.perf_counter() - t
    rss_adapted = _rss_bytes() - rss0
    full = _localise_all(reloc, query_frames, intr, np.random.default_rng(SEED + 2))
    fast = _localise_all(reloc.with_query_settings(FAST_QUERY), query_frames, intr, np.random.default_rng(SEED + 3))
    # The same queries on one thread (this machine's second core is often busy with other jobs).
    one = dataclasses.replace(reloc.config, num_threads=1)
    full_1t = _localise_all(reloc.with_query_settings(one), query_frames[::QUERY_STRIDE_60], intr,
                            np.random.default_rng(SEED + 2))
    fast_1t = _localise_all(reloc.with_query_settings(dataclasses.replace(FAST_QUERY, num_threads=1)),
                            query_frames[::QUERY_STRIDE_60], intr, np.random.default_rng(SEED + 3))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "model.npz"
        reloc.save(path)
        model_bytes = path.stat().st_size
        stats = reloc.stats()
        del reloc

        # Scene model from the map frames, rendered at held-out query poses.
        t = time.perf_counter()
        info = build_scene_model(map_frames[::2], intr, Path(tmp) / "model", FusionConfig())
        fuse_s = time.perf_counter() - t
        renderer = Open3DRenderer.from_mesh(read_mesh(Path(tmp) / "model" / "mesh.ply"), intr)
        depth_stats = [compare_depth(renderer.render(f.world_from_cam).depth, f.depth) for f in query_frames[::10]]
    load_end = _load()

    def mean(key: str) -> float:
        return float(np.mean([d[key] for d in depth_stats]))

    return {
        "name": "relocaliser",
        "metrics": {
            "accuracy_5cm5deg_map500": {"value": 100 * full["accuracy"], "unit": "%"},
            "median_rotation_error_map500": {"value": full["median_deg"], "unit": "deg"},
            "median_translation_error_map500": {"value": full["median_cm"], "unit": "cm"},
            "estimates_map500": {"value": full["estimates"], "unit": f"of {full['frames']} frames"},
            "accuracy_5cm5deg_basis60": {"value": 100 * q60["accuracy"], "unit": "%"},
            "median_translation_error_basis60": {"value": q60["median_cm"], "unit": "cm"},
            "median_rotation_error_basis60": {"value": q60["median_deg"], "unit": "deg"},
            "adaptation_60_frames_wall": {"value": adapt60_wall, "unit": "s"},
            "adaptation_60_frames_cpu": {"value": adapt60_cpu, "unit": "s (process CPU, both threads)"},
            "adaptation_60_frames_wall_1thread": {"value": adapt60_wall_1t, "unit": "s"},
            "adaptation_500_frames_wall": {"value": adapt500_wall, "unit": "s"},
            "query_median_wall_map500": {"value": full["wall_ms_median"], "unit": "ms"},
            "query_p90_wall_map500": {"value": full["wall_ms_p90"], "unit": "ms"},
            "query_median_cpu_map500": {"value": full["cpu_ms_median"], "unit": "ms (process CPU, both threads)"},
            "query_median_wall_basis60": {"value": q60["wall_ms_median"], "unit": "ms"},
            "accuracy_5cm5deg_map500_fast_query": {"value": 100 * fast["accuracy"], "unit": "%"},
            "median_translation_error_map500_fast_query": {"value": fast["median_cm"], "unit": "cm"},
            "query_median_wall_map500_fast_query": {"value": fast["wall_ms_median"], "unit": "ms"},
            "query_median_cpu_map500_fast_query": {"value": fast["cpu_ms_median"], "unit": "ms (process CPU)"},
            "query_median_wall_map500_1thread": {"value": full_1t["wall_ms_median"], "unit": "ms"},
            "query_median_wall_map500_fast_query_1thread": {"value": fast_1t["wall_ms_median"], "unit": "ms"},
            "accuracy_5cm5deg_map500_1thread_subset": {"value": 100 * full_1t["accuracy"], "unit": "%"},
            "memory_adapted_scene_rss_growth": {"value": rss_adapted / 2**20, "unit": "MiB"},
            "saved_model_size": {"value": model_bytes / 2**20, "unit": "MiB"},
            "scene_model_fusion_time": {"value": fuse_s, "unit": "s"},
            "scene_model_depth_coverage": {"value": 100 * mean("coverage"), "unit": "%"},
            "scene_model_depth_median_abs_error": {"value": mean("median_abs_cm"), "unit": "cm"},
            "scene_model_depth_within_2cm": {"value": 100 * mean("within_2cm"), "unit": "%"},
        },
        "settings": {
            "data": "7-Scenes redkitchen (shared copy), 640x480, fx = fy = 585",
            "split": "alternate 50-frame blocks: map = even blocks (500 frames), query = odd blocks (350)",
            "forest": DEFAULT_FOREST.name,
            "forest_training_data": {k: forest.provenance.get(k) for k in ("data", "scenes", "frames")},
            "novel_scene": True,
            "forest_leaves": forest.n_leaves,
            "relocaliser": "defaults (RelocaliserConfig()): stride-4 keypoints, 1024-slot reservoirs, "
                           "1024 hypotheses, batches of 512, cull to 64, LM refinement",
            "fast_query": "FAST_QUERY: stride-8 query keypoints (4800), 256 hypotheses; same adapted model",
            "1thread": f"num_threads=1 (numba); queries on every {QUERY_STRIDE_60}th query frame",
            "basis60": f"every {BASIS_STRIDE}th map frame, first 60; scored on every {QUERY_STRIDE_60}th query frame "
                       f"({q60['frames']})",
            "adapted_model_map500": stats,
            "scene_model": {"voxel_size_m": 0.015, "frames_fused": len(info["frames"]),
                            "triangles": info["triangles"], "render_poses": len(depth_stats)},
            "synthetic": "see relocaliser_synthetic.json",
            "seed": SEED,
            "load_average_1min": {"start": load_start, "end": load_end},
            "cpu_count": os.cpu_count(),
        },
    }


if __name__ == "__main__":
    import json

    print(json.dumps(run(), indent=2))
