"""Camera-driven scene uncertainty U_cd on the pose lattice, and how it agrees with U_wd.

U_cd (paper Sec. 3.2): at every node of a square lattice of traversable
positions (``lattice_spacing_m``) and N_cd uniformly spaced headings, a frame
is rendered from the scene model D_scene (``model/mesh.ply``, fused from the
basis stream: what any scan, real or synthetic, provides) at the dense basis
stream's intrinsics and localised with the adapted relocaliser
(``FAST_QUERY``); U_cd = 1 - the fraction of a node's frames whose hypothesis
0 is within lambda_cd. U_cd is thus the scene's *predicted* localisability.

The same poses are also rendered from the world (the scene's fast renderer:
what the camera sees there) and localised: every hypothesis, its error and
the camera uncertainty of hypothesis 0 (``policy.camera_uncertainty.icp``)
are kept in the lattice, with the stop-rule evidence of the stop candidates
(``lattice_stop_rules`` replays every rule from it), so the environment can
replay any lattice pose without rendering or localising. A traversable cell
of the map takes the U_cd of its nearest node, the node the environment's
cached mode snaps a pose to. The U_cd of the world frames is kept for
comparison (``compare_camera_driven``).

U_wd is computed first, so that every lattice frame can also record the mean
U_wd of the points it sees; how that relates to the frame's success and the
node's U_cd measures how well the two maps agree (the paper's Figure 3 claim;
``agreement``).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from aclkit import fileio
from aclkit import uncertainty_format as uf
from aclkit.conventions import Intrinsics, PlanarPose, pose_error, world_from_cam_planar
from aclkit.fileio import FormatError
from aclkit.recipe import UncertaintyParams
from aclkit.scene_format import SceneLayout, TraversableMap, read_traversable_map
from policy.scene_uncertainty.reuse import PART_CD, clear_caches, fingerprint, jsonable, read_cache, settings_key
from policy.scene_uncertainty.workers import SceneWorker, WorkerPool, current_worker

log = logging.getLogger("aclkit.policy.uncertainty")

SEEN_PIXEL_STEP = 8  # lattice frames: every 8th pixel is back-projected to find the U_wd points it sees
MODEL_STREAM = 1  # appended to a world frame's seed: the random stream of the scene-model frame's query
WORKER_PARTS = ("render", "localise", "icp", "seen_points", "model_render", "model_localise")


# ------------------------------------------------------------------ lattice and map


def lattice_nodes(tmap: TraversableMap, spacing_m: float) -> np.ndarray:
    """(N, 2) world x, y of the lattice nodes: the traversable points of a square grid of ``spacing_m``
    centred on the map, plus greedy extra nodes at free cells farther than ``spacing_m`` from every node
    (narrow passages the grid misses), so every traversable cell has a node within ``spacing_m``."""
    h, w = tmap.shape
    res = tmap.resolution
    axes = []
    for extent, origin in ((w * res, tmap.origin[0]), (h * res, tmap.origin[1])):
        n = max(1, int(math.floor(extent / spacing_m)))
        axes.append(origin + (extent - (n - 1) * spacing_m) / 2.0 + spacing_m * np.arange(n))
    gx, gy = np.meshgrid(axes[0], axes[1])
    grid = np.column_stack([gx.ravel(), gy.ravel()])
    nodes = list(grid[tmap.is_free(grid)])
    cells = tmap.cell_to_world(np.argwhere(tmap.free))
    if len(cells) == 0:
        raise ValueError("the traversable map has no free cell")
    dist = np.full(len(cells), np.inf)
    for p in nodes:
        dist = np.minimum(dist, np.hypot(cells[:, 0] - p[0], cells[:, 1] - p[1]))
    while dist.max() > spacing_m:
        p = cells[int(np.argmax(dist))]
        nodes.append(p)
        dist = np.minimum(dist, np.hypot(cells[:, 0] - p[0], cells[:, 1] - p[1]))
    return np.asarray(nodes, dtype=np.float64).reshape(-1, 2)


def fill_camera_driven(tmap: TraversableMap, positions: np.ndarray, node_values: np.ndarray) -> np.ndarray:
    """(H, W) float32: each traversable cell takes the value of its nearest node; -1 elsewhere."""
    from scipy.spatial import cKDTree

    out = np.full(tmap.shape, uf.OFF_MAP, dtype=np.float32)
    rc = np.argwhere(tmap.free)
    _, idx = cKDTree(positions).query(tmap.cell_to_world(rc))
    out[rc[:, 0], rc[:, 1]] = node_values[idx]
    return out


def lattice_settings(layout: SceneLayout, params: UncertaintyParams, seed: int, intr: Intrinsics,
                     world_key: str) -> dict[str, Any]:
    from policy.camera_uncertainty.icp import DEFAULT_ICP
    from policy.camera_uncertainty.stop_rules import REFINE_ICP, STOP_EVIDENCE_BELOW, STOP_EVIDENCE_MIN_OVERLAP
    from policy.relocaliser.relocaliser import FAST_QUERY

    return {"lattice_spacing_m": params.lattice_spacing_m, "n_cd": params.n_cd, "seed": [seed, params.seed_stream],
            "intrinsics": dataclasses.asdict(intr), "query": FAST_QUERY.to_dict(),
            "icp": jsonable(dataclasses.asdict(DEFAULT_ICP)), "world_driven": world_key,
            # the stop-rule evidence (lattice version 2): a lattice without it is rebuilt
            "lattice_version": uf.LATTICE_VERSION, "refine_icp": jsonable(dataclasses.asdict(REFINE_ICP)),
            "stop_evidence_below": STOP_EVIDENCE_BELOW, "stop_evidence_min_overlap": STOP_EVIDENCE_MIN_OVERLAP,
            "seen_pixel_step": SEEN_PIXEL_STEP, "u_cd_frames": "scene model (model/mesh.ply)",
            "inputs": fingerprint({"relocaliser": layout.relocaliser, "mesh": layout.mesh.parent,
                                    "model_mesh": layout.scene_model / "mesh.ply",
                                    "map": layout.traversable_map.with_suffix(".png")})}


# ------------------------------------------------------------------ the lattice's work items


def _cd_task(task: dict) -> dict:
    """Render and localise the lattice frames of a few nodes; write them to the task's cache file."""
    wk = current_worker()
    n, k = len(task["nodes"]), len(task["headings"])
    hyps = np.full((n, k, uf.MAX_HYPOTHESES, 4, 4), np.nan, dtype=np.float32)
    n_hyp = np.zeros((n, k), np.int8)
    err_deg = np.full((n, k), np.inf, np.float32)
    err_cm = np.full((n, k), np.inf, np.float32)
    cu_deg = np.full((n, k), uf.CU_NONE, np.float32)
    cu_cm = np.full((n, k), uf.CU_NONE, np.float32)
    stop = _empty_stop_evidence(n, k)
    seen_sum = np.zeros((n, k), np.float64)
    seen_cnt = np.zeros((n, k), np.int64)
    model_deg = np.full((n, k), np.inf, np.float32)
    model_cm = np.full((n, k), np.inf, np.float32)
    times = np.zeros(len(WORKER_PARTS))
    icp_errors = 0
    tree, wd_u = wk.wd_points()
    radius = task["lambda_wd_m"]
    rays = None
    for i, (node, (x, y)) in enumerate(zip(task["nodes"], task["positions"])):
        for j, yaw in enumerate(task["headings"]):
            pose = world_from_cam_planar(PlanarPose(float(x), float(y), float(yaw)))
            t0 = time.perf_counter()
            frame = wk.renderer.render(pose)
            t1 = time.perf_counter()
            rng = np.random.default_rng([*task["seed"], int(node), j])
            found = wk.reloc.localise(frame.color, frame.depth, wk.intr, rng)[:uf.MAX_HYPOTHESES]
            t2 = time.perf_counter()
            n_hyp[i, j] = len(found)
            for h, hyp in enumerate(found):
                hyps[i, j, h] = hyp.world_from_cam
            if found:
                err_deg[i, j], err_cm[i, j] = pose_error(found[0].world_from_cam, pose)
                try:
                    _stop_evidence(wk, frame, found, i, j, cu_deg, cu_cm, stop)
                except np.linalg.LinAlgError:
                    # The estimator promises never to raise on a failed ICP; a singular system
                    # slipping through is a failed ICP all the same (100 / 100), and counted.
                    icp_errors += 1
                    cu_deg[i, j] = cu_cm[i, j] = uf.CU_NONE
                    for name, a in stop.items():
                        a[i, j] = 0.0 if name.endswith("_overlap") and a.ndim == 2 else np.nan
            t3 = time.perf_counter()
            # The U_wd points this frame sees: within lambda_wd of a back-projected (true-pose) pixel.
            grid = (slice(SEEN_PIXEL_STEP // 2, None, SEEN_PIXEL_STEP),) * 2
            if rays is None:
                rays = wk.intr.pixel_rays()[grid]
            d = frame.depth[grid]
            ok = d > 0
            if ok.any():
                cam = rays[ok] * d[ok, None]
                world = cam @ pose[:3, :3].T + pose[:3, 3]
                dist, idx = tree.query(world, k=1, distance_upper_bound=radius)
                hit = np.unique(idx[np.isfinite(dist)])
                seen_sum[i, j] = wd_u[hit].sum()
                seen_cnt[i, j] = len(hit)
            t4 = time.perf_counter()
            # U_cd's frame: the same pose rendered from the scene model, localised on its own random stream.
            model = wk.model_renderer.render(pose)
            t5 = time.perf_counter()
            found = wk.reloc.localise(model.color, model.depth, wk.intr,
                                      np.random.default_rng([*task["seed"], int(node), j, MODEL_STREAM]))
            if found:
                model_deg[i, j], model_cm[i, j] = pose_error(found[0].world_from_cam, pose)
            times += [t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4, time.perf_counter() - t5]
    out = dict(hypotheses=hyps, n_hypotheses=n_hyp, error_deg=err_deg, error_cm=err_cm, cu_deg=cu_deg, cu_cm=cu_cm,
               model_error_deg=model_deg, model_error_cm=model_cm,
               **{f"stop_{name}": a for name, a in stop.items()}, seen_sum=seen_sum, seen_cnt=seen_cnt, times=times,
               items=np.asarray(task["nodes"], np.int64),
               icp_errors=np.array(icp_errors, np.int64))
    fileio.write_npz(Path(task["cache"]), out)
    return {"cache": task["cache"], "frames": n * k, "times": times.tolist()}


def _empty_stop_evidence(n: int, k: int) -> dict[str, np.ndarray]:
    """``LatticeStopEvidence``'s arrays before anything is measured: overlaps 0, the rest NaN."""
    r = uf.MAX_HYPOTHESES - 1
    return {name: (np.zeros((n, k), np.float32) if name in ("reference_overlap", "source_overlap") else
                   np.full((n, k, r) if name.startswith("rival_") else (n, k), np.nan, np.float32))
            for name in uf.LatticeStopEvidence.ARRAYS}


def _stop_evidence(wk: SceneWorker, frame, found: list, i: int, j: int, cu_deg: np.ndarray, cu_cm: np.ndarray,
                   stop: dict[str, np.ndarray]) -> None:
    """U_cu of hypothesis 0 into cu_deg / cu_cm [i, j], its overlaps, and for a stop candidate (U_cu below
    STOP_EVIDENCE_BELOW, reference overlap at least STOP_EVIDENCE_MIN_OVERLAP) the refined U_cu and the
    other hypotheses' checks, into ``stop``."""
    from policy.camera_uncertainty.stop_rules import STOP_EVIDENCE_BELOW, STOP_EVIDENCE_MIN_OVERLAP

    checker = wk.stop_checker
    estimate = found[0].world_from_cam
    reg = checker.estimator.register(frame.color, frame.depth, estimate)
    cu = reg.uncertainty()
    cu_deg[i, j] = _clip_cu(cu.rotation_deg)
    cu_cm[i, j] = _clip_cu(cu.translation_cm)
    stop["reference_overlap"][i, j] = reg.reference_overlap
    stop["source_overlap"][i, j] = reg.source_overlap
    # decided on the stored (float32) values, as check_lattice decides where evidence must be
    if not (cu_deg[i, j] < STOP_EVIDENCE_BELOW and cu_cm[i, j] < STOP_EVIDENCE_BELOW
            and stop["reference_overlap"][i, j] >= STOP_EVIDENCE_MIN_OVERLAP):
        return
    refined, rivals = checker.extra(frame.color, frame.depth, estimate, reg, [h.world_from_cam for h in found[1:]])
    stop["refined_deg"][i, j] = _clip_cu(refined.rotation_deg)
    stop["refined_cm"][i, j] = _clip_cu(refined.translation_cm)
    for r, rival in enumerate(rivals):
        stop["rival_deg"][i, j, r] = _clip_cu(rival.uncertainty.rotation_deg)
        stop["rival_cm"][i, j, r] = _clip_cu(rival.uncertainty.translation_cm)
        stop["rival_overlap"][i, j, r] = rival.reference_overlap
        stop["rival_separation_deg"][i, j, r] = rival.separation_deg
        stop["rival_separation_cm"][i, j, r] = rival.separation_cm


def _clip_cu(value: float) -> float:
    """Camera uncertainty as stored: at most CU_NONE (what a failed ICP gives), CU_NONE if not finite."""
    return min(float(value), uf.CU_NONE) if math.isfinite(value) else uf.CU_NONE


# ------------------------------------------------------------------ the lattice


def compute_lattice(layout: SceneLayout, params: UncertaintyParams, seed: int, intr: Intrinsics,
                    world_key: str, pool: WorkerPool) -> tuple[uf.PoseLattice, dict[str, Any], bool]:
    """The pose lattice, its meta record and whether a finished result was reused."""
    folder = layout.uncertainty
    settings = lattice_settings(layout, params, seed, intr, world_key)
    key = settings_key(settings)
    try:
        lat, meta = uf._load_lattice(uf.lattice_path(layout.root))
        if meta.get("key") == key:
            return lat, meta, True
    except FormatError:
        pass
    t0 = time.perf_counter()
    folder.mkdir(parents=True, exist_ok=True)
    clear_caches(folder, "cd", keep_key=key)
    tmap = read_traversable_map(layout.traversable_map)
    positions = lattice_nodes(tmap, params.lattice_spacing_m)
    headings = 2.0 * np.pi * np.arange(params.n_cd) / params.n_cd
    chunks = [np.arange(s, min(s + params.cd_chunk_nodes, len(positions)))
              for s in range(0, len(positions), params.cd_chunk_nodes)]
    tasks, cached = [], []
    for c, nodes in enumerate(chunks):
        cache = folder / f".cd-{key}-{c:04d}.npz"
        if read_cache(cache, nodes) is not None:
            cached.append(cache)
        else:
            tasks.append({"nodes": nodes.tolist(), "positions": positions[nodes].tolist(),
                          "headings": headings.tolist(),
                          "seed": [seed, params.seed_stream, PART_CD], "cache": str(cache),
                          "lambda_wd_m": params.lambda_wd_m})
    done = pool.run(_cd_task, tasks, f"{layout.name}: U_cd lattice", unit_of=lambda r: r["frames"],
                    total=sum(len(t["nodes"]) * params.n_cd for t in tasks))
    n, k = len(positions), params.n_cd
    full = {"hypotheses": np.full((n, k, uf.MAX_HYPOTHESES, 4, 4), np.nan, np.float32),
            "n_hypotheses": np.zeros((n, k), np.int8), "error_deg": np.full((n, k), np.inf, np.float32),
            "error_cm": np.full((n, k), np.inf, np.float32), "cu_deg": np.full((n, k), uf.CU_NONE, np.float32),
            "cu_cm": np.full((n, k), uf.CU_NONE, np.float32), "seen_sum": np.zeros((n, k)),
            "seen_cnt": np.zeros((n, k), np.int64), "model_error_deg": np.full((n, k), np.inf, np.float32),
            "model_error_cm": np.full((n, k), np.inf, np.float32),
            **{f"stop_{name}": a for name, a in _empty_stop_evidence(n, k).items()}}
    filled = np.zeros(n, bool)
    times = np.zeros(len(WORKER_PARTS))
    icp_errors = 0
    for cache in cached + [Path(r["cache"]) for r in done]:
        arrays = read_cache(cache)
        if arrays is None:
            raise RuntimeError(f"{cache}: a finished lattice work item could not be read back")
        nodes = arrays["items"]
        for name, a in full.items():
            a[nodes] = arrays[name]
        filled[nodes] = True
        times += arrays["times"]
        icp_errors += int(arrays["icp_errors"])
    if icp_errors:
        log.warning("%s: %d ICP runs raised instead of reporting a failure; counted as failed (100 / 100)",
                    layout.name, icp_errors)
    if not filled.all():
        raise RuntimeError(f"{folder}: {int((~filled).sum())} lattice nodes have no result")
    seen_mean = np.where(full["seen_cnt"] > 0, full["seen_sum"] / np.maximum(full["seen_cnt"], 1), np.nan)
    from policy.camera_uncertainty.stop_rules import STOP_EVIDENCE_BELOW, STOP_EVIDENCE_MIN_OVERLAP

    stop = uf.LatticeStopEvidence(STOP_EVIDENCE_BELOW,
                                  *(full[f"stop_{name}"] for name in uf.LatticeStopEvidence.ARRAYS),
                                  measured_min_overlap=STOP_EVIDENCE_MIN_OVERLAP)
    lat = uf.PoseLattice(positions, headings, float(params.lattice_spacing_m), full["hypotheses"],
                         full["n_hypotheses"], full["error_deg"], full["error_cm"], full["cu_deg"], full["cu_cm"],
                         seen_mean.astype(np.float32), stop, full["model_error_deg"], full["model_error_cm"])
    frames = n * k
    meta = {"key": key, "settings": settings, "seconds": time.perf_counter() - t0, "frames": frames,
            "icp_errors": icp_errors,
            "worker_ms_per_frame": {name: 1000.0 * float(t) / frames
                                    for name, t in zip(WORKER_PARTS, times)}}
    uf.write_lattice(layout.root, lat, meta)
    clear_caches(folder, "cd")
    return lat, meta, False


# ------------------------------------------------------------------ statistics


def lattice_stop_rules(lat: uf.PoseLattice, success: np.ndarray) -> dict[str, Any] | None:
    """Share of frames each stop rule of ``STOP_RULES`` stops on (5 / 5), its precision and recall against
    ``success`` (N, K); None for a lattice without stop-rule evidence."""
    from policy.camera_uncertainty.stop_rules import STOP_RULES, lattice_stop_evidence
    from policy.camera_uncertainty.uncertainty import CameraUncertainty

    if lat.stop is None:
        return None
    out = {}
    for name, rule in STOP_RULES.items():
        fires = np.zeros(success.shape, bool)
        for i, j in np.argwhere(lat.n_hypotheses > 0):
            d, c = float(lat.cu_deg[i, j]), float(lat.cu_cm[i, j])
            u = CameraUncertainty(d, c, max(d, c) < uf.CU_NONE)
            fires[i, j] = rule.fires(lattice_stop_evidence(lat.stop, int(i), int(j), u))
        out[name] = {"fraction": float(fires.mean()),
                     "precision": float(success[fires].mean()) if fires.any() else None,
                     "recall": float(fires[success].mean()) if success.any() else None}
    return out


def agreement(lat: uf.PoseLattice, u_node: np.ndarray, cm: float = 5.0, deg: float = 5.0) -> dict[str, Any]:
    """How well U_cd and U_wd agree, at two scales.

    Nodes: correlation (Pearson, Spearman) of a node's U_cd with the mean U_wd of the points its frames
    see (over its headings); mean U_wd seen from easy (U_cd <= 0.5) and hard nodes. Frames: the AUC of
    a frame's seen U_wd as a predictor of its localisation failure (the probability that a frame that
    fails sees points of higher U_wd than one that succeeds; 0.5 = no agreement). A node's frames look
    all around it, which averages its seen U_wd over most of a room; single frames keep the contrast.
    """
    from scipy.stats import mannwhitneyu, pearsonr, spearmanr

    s = lat.seen_wd_mean
    if s is None:
        return {"nodes": 0}
    views = np.isfinite(s).sum(axis=1)
    seen = np.where(views > 0, np.nansum(s, axis=1) / np.maximum(views, 1), np.nan)
    ok = np.isfinite(seen)
    out: dict[str, Any] = {"nodes": int(ok.sum())}
    if ok.sum() >= 3 and np.ptp(u_node[ok]) > 0 and np.ptp(seen[ok]) > 0:
        out["pearson_r"] = float(pearsonr(u_node[ok], seen[ok])[0])
        out["spearman_rho"] = float(spearmanr(u_node[ok], seen[ok])[0])
    easy, hard = ok & (u_node <= 0.5), ok & (u_node > 0.5)
    out["u_wd_seen_from_easy_nodes"] = float(seen[easy].mean()) if easy.any() else None
    out["u_wd_seen_from_hard_nodes"] = float(seen[hard].mean()) if hard.any() else None
    frame_ok = np.isfinite(s)
    fail = ~lat.success(cm, deg)
    failed, succeeded = s[frame_ok & fail], s[frame_ok & ~fail]
    out["frames"] = int(frame_ok.sum())
    if len(failed) and len(succeeded):
        out["frame_auc"] = float(mannwhitneyu(failed, succeeded).statistic / (len(failed) * len(succeeded)))
        out["u_wd_seen_by_failed_frames"] = float(failed.mean())
        out["u_wd_seen_by_localised_frames"] = float(succeeded.mean())
    out["node_u_wd_seen"] = seen
    return out


def compare_camera_driven(lat: uf.PoseLattice, cm: float = 5.0, deg: float = 5.0,
                          easy_below: float = 0.5) -> dict[str, Any] | None:
    """How U_cd from the scene model (the paper's, what the map holds) differs from U_cd of the world frames
    (what the camera sees at the same poses); None for a lattice without scene-model frames.

    Nodes: means, mean absolute difference, Pearson r, and how often the two agree on "easy" (U_cd <=
    ``easy_below``, the threshold of the test starts and of Scene-descent's goal). Frames: the localised
    share of each, and how often a frame localised from the model is localised from the world too.
    """
    from scipy.stats import pearsonr

    if not lat.has_model_frames:
        return None
    model_ok, world_ok = lat.success(cm, deg, "model"), lat.success(cm, deg, "world")
    u_model, u_world = 1.0 - model_ok.mean(axis=1), 1.0 - world_ok.mean(axis=1)
    out: dict[str, Any] = {
        "nodes": int(lat.n_nodes), "u_cd_model_mean": float(u_model.mean()), "u_cd_world_mean": float(u_world.mean()),
        "mean_abs_difference": float(np.abs(u_model - u_world).mean()),
        "pearson_r": (float(pearsonr(u_model, u_world)[0])
                      if lat.n_nodes >= 3 and np.ptp(u_model) > 0 and np.ptp(u_world) > 0 else None),
        "easy_agreement": float(((u_model <= easy_below) == (u_world <= easy_below)).mean()),
        "easy_fraction_model": float((u_model <= easy_below).mean()),
        "easy_fraction_world": float((u_world <= easy_below).mean()),
        "frames_localised_model": float(model_ok.mean()), "frames_localised_world": float(world_ok.mean()),
        "frame_agreement": float((model_ok == world_ok).mean()),
        "world_localised_given_model": float(world_ok[model_ok].mean()) if model_ok.any() else None}
    return out
