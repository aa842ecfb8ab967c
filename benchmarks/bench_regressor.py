"""The learned scene-coordinate regressor (policy/regressor/) on the shared real 7-Scenes redkitchen frames.

Split, as benchmarks/bench_relocaliser.py: alternate 50-frame blocks, map =
even blocks (500 frames), query = odd blocks (350 frames; 250-299, 550-599
and 850-899 are withheld from the shared copy). The shipped encoder was
pretrained on 3 synthetic acl-synthetic train scenes only, so the real
kitchen is a novel scene: only the head is fitted to it.

Measured:
* accuracy at 5 cm / 5 deg (no estimate = failure) with its Wilson 95 %
  interval, and median errors, after fitting the head to all 500 map frames
  and to a 60-frame stream (every 8th map frame, the paper's basis-stream
  scale; scored on every 5th query frame);
* mapping time on this 2-core machine: encoding the frames into the buffer
  and the head's Adam steps (wall and process CPU), and the query time per
  640x480 frame (encoder + head + RANSAC); the machine's load average;
* in the same run, the forest relocaliser adapted to the same 60 frames and
  scored on the same query frames (its 500-frame figure is
  benchmarks/results/relocaliser.json's).
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from aclkit import fileio
from aclkit.conventions import pose_error
from aclkit.exchange import list_7scenes_frames, read_7scenes_frame, read_7scenes_intrinsics
from eval.episodes import wilson_interval
from policy.regressor.head_fitting import fit_head
from policy.regressor.localiser import DEFAULT_ENCODER, RegressorLocaliser
from policy.regressor.network import load_encoder
from policy.regressor.settings import HeadFitConfig, LocaliserConfig, plain
from policy.relocaliser.forest import REDKITCHEN, load_default_forest
from policy.relocaliser.relocaliser import Relocaliser

SEED = 0
BASIS_STRIDE = 8  # 500 map frames / 8 -> 63; the first 60 are the 60-frame stream
QUERY_STRIDE_60 = 5  # the 60-frame heads are scored on every 5th query frame


def _load() -> float:
    return os.getloadavg()[0]


def _localise_all(loc, frames, intr, rng) -> dict:
    errs, wall, cpu = [], [], []
    for f in frames:
        t, c = time.perf_counter(), time.process_time()
        hyps = loc.localise(f.color, f.depth, intr, rng)
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
        errs.append(pose_error(hyps[0].world_from_cam, f.world_from_cam) if hyps else (np.inf, np.inf))
    e = np.array(errs)
    ok = (e[:, 0] < 5.0) & (e[:, 1] < 5.0)
    return {"accuracy": 100 * float(ok.mean()), "ci95": wilson_interval(int(ok.sum()), len(frames)),
            "within_10cm_10deg": 100 * float(((e[:, 0] < 10) & (e[:, 1] < 10)).mean()),
            "median_deg": float(np.median(e[:, 0])), "median_cm": float(np.median(e[:, 1])),
            "estimates": int(np.isfinite(e[:, 1]).sum()), "frames": len(frames),
            "wall_ms_median": 1000 * float(np.median(wall)), "wall_ms_p90": 1000 * float(np.percentile(wall, 90)),
            "cpu_ms_median": 1000 * float(np.median(cpu))}


def _fit(encoder, frames, intr, config: HeadFitConfig):
    c = time.process_time()
    head, report = fit_head(encoder, frames, intr, config)
    return head, report, time.process_time() - c


def run() -> dict:
    names = list_7scenes_frames(REDKITCHEN)
    index = {n: int(n[-6:]) for n in names}
    map_names = [n for n in names if (index[n] // 50) % 2 == 0]
    query_names = [n for n in names if (index[n] // 50) % 2 == 1]
    intr = read_7scenes_intrinsics(REDKITCHEN, 640, 480)
    map_frames = [read_7scenes_frame(REDKITCHEN, n)[0] for n in map_names]
    query_frames = [read_7scenes_frame(REDKITCHEN, n)[0] for n in query_names]
    encoder, provenance = load_encoder(DEFAULT_ENCODER)
    fit_cfg, loc_cfg = HeadFitConfig(), LocaliserConfig()
    load_start = _load()

    # All 500 map frames: the main figure.
    head500, rep500, cpu500 = _fit(encoder, map_frames, intr, fit_cfg)
    loc500 = RegressorLocaliser(encoder, head500, loc_cfg)
    RegressorLocaliser(encoder, head500, loc_cfg).localise(query_frames[0].color, query_frames[0].depth, intr,
                                                            np.random.default_rng(0))  # numba compile / warm-up
    full = _localise_all(loc500, query_frames, intr, np.random.default_rng(SEED + 1))

    # The 60-frame basis stream: head and forest on the same frames and queries.
    basis = map_frames[::BASIS_STRIDE][:60]
    queries60 = query_frames[::QUERY_STRIDE_60]
    head60, rep60, cpu60 = _fit(encoder, basis, intr, fit_cfg)
    q60 = _localise_all(RegressorLocaliser(encoder, head60, loc_cfg), queries60, intr, np.random.default_rng(SEED + 2))
    forest = load_default_forest()
    warm = Relocaliser(forest)
    warm.adapt(basis[:2], intr, np.random.default_rng(0))
    warm.localise(basis[0].color, basis[0].depth, intr, np.random.default_rng(0))
    reloc = Relocaliser(forest)
    t = time.perf_counter()
    reloc.adapt(basis, intr, np.random.default_rng(SEED))
    forest_adapt_s = time.perf_counter() - t
    f60 = _localise_all(reloc, queries60, intr, np.random.default_rng(SEED + 2))
    load_end = _load()
    committed = fileio.read_json(Path(__file__).resolve().parent / "results" / "relocaliser.json")
    forest500 = committed["metrics"]["accuracy_5cm5deg_map500"]["value"]

    return {
        "name": "regressor",
        "metrics": {
            "accuracy_5cm5deg_map500": {"value": full["accuracy"], "unit": "%"},
            "accuracy_5cm5deg_map500_ci95_low": {"value": full["ci95"][0], "unit": "% (Wilson)"},
            "accuracy_5cm5deg_map500_ci95_high": {"value": full["ci95"][1], "unit": "% (Wilson)"},
            "accuracy_10cm10deg_map500": {"value": full["within_10cm_10deg"], "unit": "%"},
            "median_rotation_error_map500": {"value": full["median_deg"], "unit": "deg"},
            "median_translation_error_map500": {"value": full["median_cm"], "unit": "cm"},
            "estimates_map500": {"value": full["estimates"], "unit": f"of {full['frames']} frames"},
            "mapping_500_frames_wall": {"value": rep500.total_s, "unit": "s (buffer + fit, 2 threads)"},
            "mapping_500_frames_buffer_wall": {"value": rep500.buffer_s, "unit": "s"},
            "mapping_500_frames_fit_wall": {"value": rep500.fit_s, "unit": "s"},
            "mapping_500_frames_cpu": {"value": cpu500, "unit": "s (process CPU, both threads)"},
            "head_median_train_error_map500": {"value": 100 * rep500.median_error_end_m, "unit": "cm"},
            "query_median_wall_map500": {"value": full["wall_ms_median"], "unit": "ms"},
            "query_p90_wall_map500": {"value": full["wall_ms_p90"], "unit": "ms"},
            "query_median_cpu_map500": {"value": full["cpu_ms_median"], "unit": "ms (process CPU, both threads)"},
            "accuracy_5cm5deg_basis60": {"value": q60["accuracy"], "unit": "%"},
            "accuracy_5cm5deg_basis60_ci95_low": {"value": q60["ci95"][0], "unit": "% (Wilson)"},
            "accuracy_5cm5deg_basis60_ci95_high": {"value": q60["ci95"][1], "unit": "% (Wilson)"},
            "median_translation_error_basis60": {"value": q60["median_cm"], "unit": "cm"},
            "median_rotation_error_basis60": {"value": q60["median_deg"], "unit": "deg"},
            "mapping_60_frames_wall": {"value": rep60.total_s, "unit": "s (buffer + fit, 2 threads)"},
            "mapping_60_frames_cpu": {"value": cpu60, "unit": "s (process CPU, both threads)"},
            "forest_accuracy_5cm5deg_basis60": {"value": f60["accuracy"], "unit": "% (same frames, same run)"},
            "forest_median_translation_error_basis60": {"value": f60["median_cm"], "unit": "cm"},
            "forest_adaptation_60_frames_wall": {"value": forest_adapt_s, "unit": "s"},
            "forest_query_median_wall_basis60": {"value": f60["wall_ms_median"], "unit": "ms"},
            "forest_accuracy_5cm5deg_map500_committed": {"value": forest500, "unit": "% (relocaliser.json)"},
        },
        "settings": {
            "data": "7-Scenes redkitchen (shared copy), 640x480, fx = fy = 585",
            "split": "alternate 50-frame blocks: map = even blocks (500 frames), query = odd blocks (350)",
            "encoder": DEFAULT_ENCODER.name,
            "encoder_sha256": fileio.sha256_file(DEFAULT_ENCODER),
            "encoder_training": {k: provenance.get(k) for k in ("scenes", "frames", "steps", "wall_s", "final")},
            "novel_scene": True,
            "head_fit": plain(fit_cfg),
            "localiser": plain(loc_cfg),
            "buffer_map500": rep500.buffer,
            "buffer_basis60": rep60.buffer,
            "head_curve_map500": rep500.to_dict()["curve"],
            "basis60": f"every {BASIS_STRIDE}th map frame, first 60; scored on every {QUERY_STRIDE_60}th query frame "
                       f"({q60['frames']})",
            "ci95": "Wilson score interval over frames (consecutive frames are correlated: if anything narrow)",
            "seed": SEED,
            "load_average_1min": {"start": load_start, "end": load_end},
            "cpu_count": os.cpu_count(),
        },
    }


if __name__ == "__main__":
    import json

    print(json.dumps(run(), indent=2))
