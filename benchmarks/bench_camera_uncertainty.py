"""Camera uncertainty U_cu: ours (DEFAULT_ICP) against the paper's configuration (PAPER_ICP), same pairs.

Scene: the first complete acl-synthetic test scene (640x480, the scene model
fused from its Cycles basis stream), else the mini test scene (320x240).
Pairs: observed frame = fast renderer at a random free pose (1 m, level);
estimate = for half the pairs the relocaliser's top hypothesis (FAST_QUERY),
for the other half the true pose moved by a random rotation and shift of up
to 10 deg / 10 cm (the range where the 5/5 verdict is decided). Pairs with no
estimate are skipped. Both configurations judge the same observation and
estimate:

* ours: the scene model rendered at the estimate at the kept pixels only
  (fx <= 120: 160x120 at 640x480), our single-threaded coloured ICP;
* paper: the model rendered at full resolution, Open3D's coloured ICP on full
  clouds with the original's loop (normals of both clouds).

Measured: ms per U_cu (median, p90; wall clock including the reference
render) and its stages, the ratio paper / ours, verdict agreement at 5/5 and
20/20, and each one's precision against the true error on these pairs (also
for ``CHECKED_ICP``: ours plus the reference-overlap check, same registration).
Target: ours <= 30 ms median, the same verdicts. The machine's load average is
recorded: the 2-core machine is shared, and when it is oversubscribed wall
times stretch; the process-CPU times (``*_cpu``, summed over threads) show
what a call costs. Our ICP runs on one thread, so its CPU time is its
running time on a free core.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from aclkit.conventions import pose_error, world_from_cam_planar
from aclkit.recipe import REPO_ROOT
from policy.camera_uncertainty.clouds import colored_cloud
from policy.camera_uncertainty.estimator import CameraUncertaintyEstimator
from policy.camera_uncertainty.icp import CHECKED_ICP, DEFAULT_ICP, PAPER_ICP, register
from policy.camera_uncertainty.analysis import SceneSampler, perturb, random_free_pose, test_scenes

N_PAIRS = 80  # half relocaliser estimates, half perturbations
SEED = 11
DATASETS = (REPO_ROOT / "data" / "acl-synthetic", REPO_ROOT / "data" / "mini")


def _scene() -> Path:
    for data in DATASETS:
        if (data / "scenes").is_dir():
            scenes = test_scenes([data])
            if scenes:
                return scenes[0]
    raise FileNotFoundError(f"no complete test scene with a scene model in {[str(d) for d in DATASETS]}: "
                            "run `make dataset` first")


def _timed(fn, *args):
    """fn(*args), its wall-clock ms and its process-CPU ms (all threads)."""
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn(*args)
    return out, 1e3 * (time.perf_counter() - t0), 1e3 * (time.process_time() - c0)


def _judge(est: CameraUncertaintyEstimator, color, depth, estimate) -> tuple:
    """U_cu with per-stage wall and CPU times: reference render, back-projection, ICP (ms)."""
    ref, t_render, c_render = _timed(est.reference, estimate)
    (src, tgt), t_cloud, c_cloud = _timed(lambda: (colored_cloud(color, depth, est.intr, est.stride),
                                                   colored_cloud(ref.color, ref.depth, est.sub_intr)))
    reg, t_icp, c_icp = _timed(register, *src, *tgt, est.config)
    return reg, {"render": t_render, "cloud": t_cloud, "icp": t_icp,
                                           "total": t_render + t_cloud + t_icp, "render_cpu": c_render,
                                           "icp_cpu": c_icp, "points": (len(src[0]), len(tgt[0]))}


def run() -> dict:
    root = _scene()
    scene = SceneSampler(root, paper=False, threads=None)
    ours, paper = scene.estimator, CameraUncertaintyEstimator(root, scene.intr, PAPER_ICP)
    rng = np.random.default_rng(SEED)
    pairs = []
    while len(pairs) < N_PAIRS + 1:  # the first pair only warms up (JIT, caches)
        truth = world_from_cam_planar(random_free_pose(scene.free_xy, scene.resolution, rng))
        frame = scene.renderer.render(truth)
        if len(pairs) % 2 == 0:
            hyps = scene.reloc.localise(frame.color, frame.depth, scene.intr, rng)
            if not hyps:
                continue
            estimate = hyps[0].world_from_cam
        else:
            estimate = perturb(truth, 10.0, rng)
        pairs.append((frame, estimate, pose_error(estimate, truth)))
    load_before = os.getloadavg()[0]
    rows = []
    cpu0 = time.process_time()
    checked = []
    for k, (frame, estimate, true) in enumerate(pairs):
        reg, ta = _judge(ours, frame.color, frame.depth, estimate)
        if k:
            rows.append((true, reg.uncertainty(), ta))
            checked.append(reg.uncertainty(CHECKED_ICP.min_reference_overlap))
    cpu_ours = time.process_time() - cpu0
    cpu0 = time.process_time()
    for k, (frame, estimate, true) in enumerate(pairs):
        reg, tb = _judge(paper, frame.color, frame.depth, estimate)
        if k:
            rows[k - 1] += (reg.uncertainty(), tb)
    cpu_paper = time.process_time() - cpu0
    load_after = os.getloadavg()[0]

    true = np.array([r[0] for r in rows])
    stages = ("render", "cloud", "icp", "total", "render_cpu", "icp_cpu")
    t_ours = {s: np.array([r[2][s] for r in rows]) for s in stages}
    t_paper = {s: np.array([r[4][s] for r in rows]) for s in stages}
    metrics = {
        "ours_ms_median": {"value": round(float(np.median(t_ours["total"])), 1), "unit": "ms"},
        "ours_ms_p90": {"value": round(float(np.percentile(t_ours["total"], 90)), 1), "unit": "ms"},
        "paper_ms_median": {"value": round(float(np.median(t_paper["total"])), 1), "unit": "ms"},
        "speedup_paper_over_ours": {"value": round(float(np.median(t_paper["total"]) / np.median(t_ours["total"])), 1),
                                    "unit": "x"},
        "ours_cpu_ms_per_cu": {"value": round(1e3 * cpu_ours / (N_PAIRS + 1), 1), "unit": "ms (process CPU)"},
        "paper_cpu_ms_per_cu": {"value": round(1e3 * cpu_paper / (N_PAIRS + 1), 1), "unit": "ms (process CPU)"},
    }
    for stage in ("render", "cloud", "icp", "render_cpu", "icp_cpu"):
        metrics[f"ours_{stage}_ms_median"] = {"value": round(float(np.median(t_ours[stage])), 2), "unit": "ms"}
        metrics[f"paper_{stage}_ms_median"] = {"value": round(float(np.median(t_paper[stage])), 2), "unit": "ms"}
    for t in (5.0, 20.0):
        va = np.array([r[1].confident(t, t) for r in rows])
        vb = np.array([r[3].confident(t, t) for r in rows])
        truly = (true[:, 0] < t) & (true[:, 1] < t)
        key = f"{t:g}_{t:g}"
        metrics[f"verdict_agreement_{key}"] = {"value": round(100 * float(np.mean(va == vb)), 2), "unit": "%"}
        metrics[f"disagreements_{key}"] = {"value": int(np.sum(va != vb)), "unit": f"of {len(rows)} pairs"}
        vc = np.array([c.confident(t, t) for c in checked])
        for name, v in (("ours", va), ("paper", vb), ("checked", vc)):
            metrics[f"{name}_precision_{key}"] = {
                "value": round(100 * float(np.sum(v & truly) / v.sum()), 2) if v.any() else None,
                "unit": f"% of {int(v.sum())} confident"}
    diff = np.array([[abs(r[1].rotation_deg - r[3].rotation_deg), abs(r[1].translation_cm - r[3].translation_cm)]
                     for r in rows if r[1].converged and r[3].converged])
    if len(diff):
        metrics["median_abs_diff_ours_vs_paper_deg"] = {"value": round(float(np.median(diff[:, 0])), 3), "unit": "deg"}
        metrics["median_abs_diff_ours_vs_paper_cm"] = {"value": round(float(np.median(diff[:, 1])), 3), "unit": "cm"}
    for name, idx in (("ours", 1), ("paper", 3)):
        err = np.array([[abs(r[idx].rotation_deg - r[0][0]), abs(r[idx].translation_cm - r[0][1])] for r in rows
                        if r[idx].converged and r[0][0] < 20 and r[0][1] < 20])
        if len(err):
            metrics[f"{name}_median_abs_error_vs_truth_cm"] = {"value": round(float(np.median(err[:, 1])), 3),
                                                               "unit": "cm (pairs truly within 20/20)"}
    return {
        "name": "camera_uncertainty",
        "metrics": metrics,
        "settings": {"scene": root.name, "width": scene.intr.width, "height": scene.intr.height,
                     "pairs": len(rows), "ours_pixels": [ours.sub_intr.width, ours.sub_intr.height],
                     "ours_points_median": [int(np.median([r[2]["points"][0] for r in rows])),
                                            int(np.median([r[2]["points"][1] for r in rows]))],
                     "paper_points_median": [int(np.median([r[4]["points"][0] for r in rows])),
                                             int(np.median([r[4]["points"][1] for r in rows]))],
                     "load_average_1min": [round(load_before, 2), round(load_after, 2)],
                     "ours": repr(DEFAULT_ICP), "paper": repr(PAPER_ICP)},
    }
