"""The ``uncertainty`` dataset stage: camera-driven U_cd, world-driven U_wd and the test starts.

Outputs (format: ``aclkit.uncertainty_format``, ``datasets/FORMAT.md``)::

    uncertainty/world_driven.npy, .json    U_wd points (x, y, z, U_wd) and how they were made
    uncertainty/world_driven.png           top view of U_wd
    uncertainty/lattice.npz                relocaliser + camera-uncertainty results on the pose lattice
    uncertainty/camera_driven.npy, .png    U_cd on the traversable map's grid (-1 off the map), colour bar
    uncertainty/agreement.png              U_cd and U_wd side by side (the paper's Figure 3) and their agreement
    uncertainty/info.json                  settings, statistics, timings
    test_starts.txt                        the start poses (``policy.scene_uncertainty.test_starts``)

U_cd (paper Sec. 3.2): every node of a square lattice of traversable
positions (``lattice_spacing_m``) is rendered at N_cd uniformly spaced
headings with the fast renderer at the dense basis stream's intrinsics and
localised with the adapted relocaliser (``FAST_QUERY``);
U_cd = 1 - the fraction of frames whose hypothesis 0 is within lambda_cd.
Every hypothesis, its error and the camera uncertainty of hypothesis 0
(``policy.camera_uncertainty.icp``) are kept in the lattice, so the environment
can replay any lattice pose without rendering or localising. A traversable
cell of the map takes the U_cd of its nearest node: that is exactly what the
environment's cached mode, which snaps poses to the nearest node, sees.

U_wd: ``policy.scene_uncertainty.world_driven``. It is computed first, so that every
lattice frame can also record the mean U_wd of the points it sees; how that
relates to the frame's success and the node's U_cd measures how well the two
maps agree (the paper's Figure 3 claim; ``agreement``).

Work is spread over a pool of processes, each loading the renderer and the
relocaliser once. They are spawned, not forked: a fork would copy the
parent's numba (OpenMP), Dr.Jit and Open3D thread pools, which is unsafe; so
a script calling ``build_uncertainty`` with more than one worker needs the
usual ``if __name__ == "__main__":`` guard. Work items (a few lattice nodes,
or a batch of U_wd frames) are written to hidden cache files as they finish,
so an interrupted stage resumes where it stopped; a finished part is reused
on a rerun when its recorded settings and input checksums match.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import hashlib
import json
import logging
import math
import multiprocessing
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from aclkit import fileio
from aclkit import uncertainty_format as uf
from aclkit.conventions import Intrinsics, PlanarPose, pose_error, world_from_cam_planar
from aclkit.fileio import FormatError
from aclkit.recipe import UncertaintyParams
from aclkit.scene_format import SceneLayout, TraversableMap, read_intrinsics, read_traversable_map

log = logging.getLogger("aclkit.policy.uncertainty")

INFO_FILE = "info.json"
WORLD_INFO_FILE = "world_driven.json"
TOP_VIEW_Z_M = (0.1, 2.0)  # heights (world z, floor at 0) of the points drawn in the U_wd top view
SEEN_PIXEL_STEP = 8  # lattice frames: every 8th pixel is back-projected to find the U_wd points it sees
# Seed parts under (scene seed, seed_stream): one stream per random draw of the stage.
PART_CD, PART_WD_POSES, PART_WD_POINTS, PART_STARTS = 0, 1, 2, 3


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


# ------------------------------------------------------------------ worker processes


class SceneWorker:
    """What one process needs: the fast renderer, the relocaliser, and lazily the leaf examples,
    the camera-uncertainty estimator and the U_wd points."""

    def __init__(self, scene_dir: Path | str, intr: Intrinsics, threads: int = 1, own_process: bool = False):
        """``threads``: numba threads of the relocaliser's kernels. Few threads per process: a query runs
        ~25 short parallel kernels that each wait for their slowest thread, so on a shared machine one
        thread is several times faster (measured 62 ms against 390 ms at 320x240 under load). A worker
        process (``own_process``) also sets its Dr.Jit and numba thread pools to ``threads``."""
        from policy.relocaliser.relocaliser import FAST_QUERY, Relocaliser
        from policy.scene.renderer import scene_renderer

        self.scene_dir = Path(scene_dir)
        self.intr = intr
        self.threads = threads
        self.renderer = scene_renderer(self.scene_dir, intr)
        if own_process:
            import numba

            self.renderer.dr.set_thread_count(threads)
            numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
        loaded = Relocaliser.load(SceneLayout(self.scene_dir).relocaliser)
        # FAST_QUERY's query side on the model's own adaptation settings (with_query_settings insists on those).
        query = dataclasses.replace(loaded.config, query_keypoint_step=FAST_QUERY.query_keypoint_step,
                                    max_modes_per_pixel=FAST_QUERY.max_modes_per_pixel, ransac=FAST_QUERY.ransac,
                                    num_threads=threads)
        self.reloc = loaded.with_query_settings(query)
        self._examples = None
        self._icp = None
        self._stop_checker = None
        self._wd: tuple[Any, np.ndarray] | None = None

    @property
    def examples(self):
        from policy.scene_uncertainty.world_driven import LeafExamples

        if self._examples is None:
            self._examples = LeafExamples.from_relocaliser(self.reloc)
        return self._examples

    @property
    def icp(self):
        if self._icp is None:
            from policy.camera_uncertainty.estimator import CameraUncertaintyEstimator

            self._icp = CameraUncertaintyEstimator(self.scene_dir, self.intr)
        return self._icp

    @property
    def stop_checker(self):
        """Measures the stop-rule evidence of candidates (refined U_cu, the other hypotheses' checks)."""
        if self._stop_checker is None:
            from policy.camera_uncertainty.estimator import CameraUncertaintyEstimator
            from policy.camera_uncertainty.stop_rules import AMBIGUITY_RULE, REFINE_ICP, StopRuleChecker

            self._stop_checker = StopRuleChecker(AMBIGUITY_RULE, self.icp,
                                                 CameraUncertaintyEstimator(self.scene_dir, self.intr, REFINE_ICP))
        return self._stop_checker

    def wd_points(self):
        """A k-d tree over the scene's U_wd points and their U_wd, read once (the stage writes the
        points before any lattice task asks for them)."""
        from scipy.spatial import cKDTree

        if self._wd is None:
            pts = uf.read_world_driven(self.scene_dir)
            self._wd = (cKDTree(pts[:, :3]), pts[:, 3].astype(np.float64))
        return self._wd


_WORKER: SceneWorker | None = None


def _init_worker(scene_dir: str, intr: dict, threads: int) -> None:
    global _WORKER
    _WORKER = SceneWorker(scene_dir, Intrinsics(**intr), threads, own_process=True)


def _cd_task(task: dict) -> dict:
    """Render and localise the lattice frames of a few nodes; write them to the task's cache file."""
    wk = _WORKER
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
    times = np.zeros(4)  # render, localise, icp, seen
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
            times += [t1 - t0, t2 - t1, t3 - t2, time.perf_counter() - t3]
    out = dict(hypotheses=hyps, n_hypotheses=n_hyp, error_deg=err_deg, error_cm=err_cm, cu_deg=cu_deg, cu_cm=cu_cm,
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
    STOP_EVIDENCE_BELOW) the refined U_cu and the other hypotheses' checks, into ``stop``."""
    from policy.camera_uncertainty.stop_rules import STOP_EVIDENCE_BELOW

    checker = wk.stop_checker
    estimate = found[0].world_from_cam
    reg = checker.estimator.register(frame.color, frame.depth, estimate)
    cu = reg.uncertainty()
    cu_deg[i, j] = _clip_cu(cu.rotation_deg)
    cu_cm[i, j] = _clip_cu(cu.translation_cm)
    stop["reference_overlap"][i, j] = reg.reference_overlap
    stop["source_overlap"][i, j] = reg.source_overlap
    # decided on the stored (float32) values, as check_lattice decides where evidence must be
    if not (cu_deg[i, j] < STOP_EVIDENCE_BELOW and cu_cm[i, j] < STOP_EVIDENCE_BELOW):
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


def _clip_cu(value: float) -> float:
    """Camera uncertainty as stored: at most CU_NONE (what a failed ICP gives), CU_NONE if not finite."""
    return min(float(value), uf.CU_NONE) if math.isfinite(value) else uf.CU_NONE


def _wd_task(task: dict) -> dict:
    """Render a batch of random frames, test their pixels' routing and count them onto the candidates."""
    from policy.relocaliser.relocaliser import numba_threads
    from policy.scene_uncertainty.world_driven import render_chunk_counts

    wk = _WORKER
    t0 = time.perf_counter()
    candidates = np.load(task["candidates"], allow_pickle=False)
    with numba_threads(wk.threads):
        counts = render_chunk_counts(wk.renderer, wk.reloc.forest, wk.examples, wk.intr, candidates,
                                     np.asarray(task["poses"]), task["lambda_wd_m"], task["pixel_step"])
    fileio.write_npz(Path(task["cache"]), dict(seen=counts.seen, missed=counts.missed, items=np.asarray(task["items"]),
                                               pixels=np.array([counts.pixels, counts.pixels_missed], np.int64)))
    return {"cache": task["cache"], "frames": len(task["poses"]), "seconds": time.perf_counter() - t0}


def _read_cache(path: Path, items: np.ndarray | None = None) -> dict[str, np.ndarray] | None:
    """A finished work item's arrays, or None when missing, damaged or made for other ``items`` (its
    recorded lattice nodes or frame indices differ: the chunk size changed); the item is then redone."""
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as e:  # a damaged file (zipfile.BadZipFile, EOFError, ValueError, ...): redo the item
        log.warning("%s: damaged cache file, recomputing (%s)", path, e)
        return None
    if items is not None and not np.array_equal(arrays.get("items", np.zeros(0)), items):
        return None
    return arrays


class WorkerPool:
    """Runs work items in spawned worker processes (or in this process when ``workers == 1``)."""

    def __init__(self, scene_dir: Path, intr: Intrinsics, workers: int):
        self.scene_dir, self.intr, self.workers = scene_dir, intr, workers
        self._executor: cf.ProcessPoolExecutor | None = None

    def run(self, fn, tasks: list[dict], desc: str, unit_of=lambda r: 1, total: int | None = None) -> list[dict]:
        global _WORKER
        if not tasks:
            return []
        results = []
        bar = tqdm(total=total or len(tasks), desc=desc, unit="frame" if total else "item", leave=False)
        try:
            if self.workers == 1:
                if _WORKER is None or _WORKER.scene_dir != self.scene_dir or _WORKER.intr != self.intr:
                    _WORKER = SceneWorker(self.scene_dir, self.intr, 1)
                for t in tasks:
                    results.append(fn(t))
                    bar.update(unit_of(results[-1]))
            else:
                if self._executor is None:
                    threads = max(1, available_cores() // self.workers)
                    self._executor = cf.ProcessPoolExecutor(
                        self.workers, mp_context=multiprocessing.get_context("spawn"), initializer=_init_worker,
                        initargs=(str(self.scene_dir), dataclasses.asdict(self.intr), threads))
                futures = [self._executor.submit(fn, t) for t in tasks]
                for fut in cf.as_completed(futures):
                    results.append(fut.result())
                    bar.update(unit_of(results[-1]))
        finally:
            bar.close()
        return results

    def close(self) -> None:
        global _WORKER
        if self._executor is not None:
            self._executor.shutdown(cancel_futures=True)
            self._executor = None
        _WORKER = None


def available_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


# ------------------------------------------------------------------ settings and reuse


def _fingerprint(paths: dict[str, Path]) -> dict[str, str]:
    """SHA-256 of each input file; a folder stands for every file in it (e.g. ``mesh/``: whichever
    mesh the fast renderer picks)."""
    out = {}
    for name, p in paths.items():
        files = sorted(f for f in p.iterdir() if f.is_file() and not f.name.startswith(".")) if p.is_dir() else [p]
        for f in files:
            out[name if f == p else f"{name}/{f.name}"] = fileio.sha256_file(f)
    return out


def _key(settings: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:16]


def world_settings(layout: SceneLayout, params: UncertaintyParams, seed: int, intr: Intrinsics) -> dict[str, Any]:
    return {"n_wd_r": params.n_wd_r, "lambda_wd_m": params.lambda_wd_m, "n_wd_p": params.n_wd_p,
            "wd_pixel_step": params.wd_pixel_step, "wd_candidate_factor": params.wd_candidate_factor,
            "seed": [seed, params.seed_stream], "intrinsics": dataclasses.asdict(intr),
            "inputs": _fingerprint({"relocaliser": layout.relocaliser, "mesh": layout.mesh.parent,
                                    "points": layout.scene_model / "points.ply",
                                    "map": layout.traversable_map.with_suffix(".png")})}


def lattice_settings(layout: SceneLayout, params: UncertaintyParams, seed: int, intr: Intrinsics,
                     world_key: str) -> dict[str, Any]:
    from policy.camera_uncertainty.icp import DEFAULT_ICP
    from policy.camera_uncertainty.stop_rules import REFINE_ICP, STOP_EVIDENCE_BELOW
    from policy.relocaliser.relocaliser import FAST_QUERY

    return {"lattice_spacing_m": params.lattice_spacing_m, "n_cd": params.n_cd, "seed": [seed, params.seed_stream],
            "intrinsics": dataclasses.asdict(intr), "query": FAST_QUERY.to_dict(),
            "icp": _jsonable(dataclasses.asdict(DEFAULT_ICP)), "world_driven": world_key,
            # the stop-rule evidence (lattice version 2): a lattice without it is rebuilt
            "lattice_version": uf.LATTICE_VERSION, "refine_icp": _jsonable(dataclasses.asdict(REFINE_ICP)),
            "stop_evidence_below": STOP_EVIDENCE_BELOW,
            "seen_pixel_step": SEEN_PIXEL_STEP,
            "inputs": _fingerprint({"relocaliser": layout.relocaliser, "mesh": layout.mesh.parent,
                                    "model_mesh": layout.scene_model / "mesh.ply",
                                    "map": layout.traversable_map.with_suffix(".png")})}


def _jsonable(obj: Any) -> Any:
    return json.loads(json.dumps(obj, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))


def _clear_caches(folder: Path, prefix: str, keep_key: str | None = None) -> None:
    """Remove the hidden work-item files of a part (all, or those of other settings than ``keep_key``)."""
    for p in folder.glob(f".{prefix}-*"):
        if keep_key is None or not p.name.startswith(f".{prefix}-{keep_key}-"):
            p.unlink(missing_ok=True)


# ------------------------------------------------------------------ the two maps


def compute_world_driven(layout: SceneLayout, params: UncertaintyParams, seed: int, intr: Intrinsics,
                         pool: WorkerPool) -> tuple[np.ndarray, dict[str, Any], bool]:
    """U_wd points (P, 4), their info record and whether a finished result was reused."""
    from policy.scene_uncertainty.world_driven import candidate_points, random_traversable_poses, select_points

    folder = layout.uncertainty
    settings = world_settings(layout, params, seed, intr)
    key = _key(settings)
    info_path = folder / WORLD_INFO_FILE
    try:
        if fileio.read_json(info_path).get("key") == key:
            return uf.read_world_driven(layout.root), fileio.read_json(info_path), True
    except FormatError:
        pass  # nothing reusable: compute
    t0 = time.perf_counter()
    folder.mkdir(parents=True, exist_ok=True)
    _clear_caches(folder, "wd", keep_key=key)
    tmap = read_traversable_map(layout.traversable_map)
    poses = random_traversable_poses(tmap, params.n_wd_r,
                                     np.random.default_rng([seed, params.seed_stream, PART_WD_POSES]))
    point_rng = np.random.default_rng([seed, params.seed_stream, PART_WD_POINTS])
    candidates = candidate_points(layout.scene_model / "points.ply", params.wd_candidate_factor * params.n_wd_p,
                                  point_rng)
    cand_path = _candidates_npy(folder, key, candidates)
    tasks, cached = [], []
    for c, s in enumerate(range(0, len(poses), params.wd_chunk_frames)):
        cache = folder / f".wd-{key}-{c:04d}.npz"
        frames = np.arange(s, min(s + params.wd_chunk_frames, len(poses)))
        if _read_cache(cache, frames) is not None:
            cached.append(cache)
        else:
            tasks.append({"poses": poses[frames].tolist(), "items": frames.tolist(), "cache": str(cache),
                          "candidates": str(cand_path),
                          "lambda_wd_m": params.lambda_wd_m, "pixel_step": params.wd_pixel_step})
    done = pool.run(_wd_task, tasks, f"{layout.name}: U_wd", unit_of=lambda r: r["frames"],
                    total=sum(len(t["poses"]) for t in tasks))
    seen = np.zeros(len(candidates), np.int64)
    missed = np.zeros(len(candidates), np.int64)
    pixels = np.zeros(2, np.int64)
    for cache in cached + [Path(r["cache"]) for r in done]:
        arrays = _read_cache(cache)
        if arrays is None:
            raise RuntimeError(f"{cache}: a finished U_wd work item could not be read back")
        seen += arrays["seen"]
        missed += arrays["missed"]
        pixels += arrays["pixels"]
    points, observed = select_points(candidates, seen, missed, params.n_wd_p, point_rng)
    uf.write_world_driven(layout.root, points)
    u = points[:, 3]
    info = {"key": key, "settings": settings, "seconds": time.perf_counter() - t0,
            "frames": len(poses), "pixels": int(pixels[0]), "pixel_miss_rate": float(pixels[1] / max(pixels[0], 1)),
            "candidates": len(candidates), "candidates_observed": int((seen > 0).sum()),
            "points": len(points), "points_observed": observed,
            "u_wd_mean": float(u.mean()), "u_wd_median": float(np.median(u)),
            "pixels_per_observed_point_median": float(np.median(seen[seen > 0])) if (seen > 0).any() else 0.0,
            "worker_seconds": float(sum(r["seconds"] for r in done))}
    fileio.write_json(info_path, info)
    _clear_caches(folder, "wd")
    return points, info, False


def _candidates_npy(folder: Path, key: str, candidates: np.ndarray) -> Path:
    """The candidates as a plain .npy beside the caches (workers np.load it), written once."""
    path = folder / f".wd-{key}-candidates.npy"
    if not path.is_file():
        with fileio.atomic_path(path) as tmp:
            np.save(tmp, candidates)
    return path


def compute_lattice(layout: SceneLayout, params: UncertaintyParams, seed: int, intr: Intrinsics,
                    world_key: str, pool: WorkerPool) -> tuple[uf.PoseLattice, dict[str, Any], bool]:
    """The pose lattice, its meta record and whether a finished result was reused."""
    folder = layout.uncertainty
    settings = lattice_settings(layout, params, seed, intr, world_key)
    key = _key(settings)
    try:
        lat, meta = uf._load_lattice(uf.lattice_path(layout.root))
        if meta.get("key") == key:
            return lat, meta, True
    except FormatError:
        pass
    t0 = time.perf_counter()
    folder.mkdir(parents=True, exist_ok=True)
    _clear_caches(folder, "cd", keep_key=key)
    tmap = read_traversable_map(layout.traversable_map)
    positions = lattice_nodes(tmap, params.lattice_spacing_m)
    headings = 2.0 * np.pi * np.arange(params.n_cd) / params.n_cd
    chunks = [np.arange(s, min(s + params.cd_chunk_nodes, len(positions)))
              for s in range(0, len(positions), params.cd_chunk_nodes)]
    tasks, cached = [], []
    for c, nodes in enumerate(chunks):
        cache = folder / f".cd-{key}-{c:04d}.npz"
        if _read_cache(cache, nodes) is not None:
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
            "seen_cnt": np.zeros((n, k), np.int64),
            **{f"stop_{name}": a for name, a in _empty_stop_evidence(n, k).items()}}
    filled = np.zeros(n, bool)
    times = np.zeros(4)
    icp_errors = 0
    for cache in cached + [Path(r["cache"]) for r in done]:
        arrays = _read_cache(cache)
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
    from policy.camera_uncertainty.stop_rules import STOP_EVIDENCE_BELOW

    stop = uf.LatticeStopEvidence(STOP_EVIDENCE_BELOW,
                                  *(full[f"stop_{name}"] for name in uf.LatticeStopEvidence.ARRAYS))
    lat = uf.PoseLattice(positions, headings, float(params.lattice_spacing_m), full["hypotheses"],
                         full["n_hypotheses"], full["error_deg"], full["error_cm"], full["cu_deg"], full["cu_cm"],
                         seen_mean.astype(np.float32), stop)
    frames = n * k
    meta = {"key": key, "settings": settings, "seconds": time.perf_counter() - t0, "frames": frames,
            "icp_errors": icp_errors,
            "worker_ms_per_frame": {name: 1000.0 * float(t) / frames
                                    for name, t in zip(("render", "localise", "icp", "seen_points"), times)}}
    uf.write_lattice(layout.root, lat, meta)
    _clear_caches(folder, "cd")
    return lat, meta, False


# ------------------------------------------------------------------ statistics and pictures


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


def _extent(tmap: TraversableMap) -> list[float]:
    h, w = tmap.shape
    x0, y0 = tmap.origin
    return [x0, x0 + w * tmap.resolution, y0, y0 + h * tmap.resolution]


def _draw_camera_driven(ax, u: np.ndarray, tmap: TraversableMap):
    import matplotlib.pyplot as plt

    cmap = plt.get_cmap("RdYlGn_r").with_extremes(bad="#d9d9d9")
    im = ax.imshow(np.ma.masked_where(~tmap.free, u), cmap=cmap, vmin=0.0, vmax=1.0, extent=_extent(tmap),
                   interpolation="nearest")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal")
    return im


def _draw_world_driven(ax, points: np.ndarray, tmap: TraversableMap, bin_m: float = 0.1):
    """Top view: mean U_wd of the points in each bin_m x bin_m column, over the heights of TOP_VIEW_Z_M
    (floor and ceiling would otherwise cover the walls and furniture the camera looks at)."""
    import matplotlib.pyplot as plt

    band = (points[:, 2] > TOP_VIEW_Z_M[0]) & (points[:, 2] < TOP_VIEW_Z_M[1])
    points = points[band] if band.any() else points
    ext = _extent(tmap)
    pad = 0.5
    xe = np.arange(min(ext[0], points[:, 0].min()) - pad, max(ext[1], points[:, 0].max()) + pad + bin_m, bin_m)
    ye = np.arange(min(ext[2], points[:, 1].min()) - pad, max(ext[3], points[:, 1].max()) + pad + bin_m, bin_m)
    cnt, _, _ = np.histogram2d(points[:, 0], points[:, 1], [xe, ye])
    tot, _, _ = np.histogram2d(points[:, 0], points[:, 1], [xe, ye], weights=points[:, 3])
    mean = np.where(cnt > 0, tot / np.maximum(cnt, 1), np.nan)
    ax.imshow(np.where(tmap.free, 0.9, 1.0), cmap="gray", vmin=0, vmax=1, extent=ext, interpolation="nearest")
    cmap = plt.get_cmap("RdYlGn_r").with_extremes(bad=(0, 0, 0, 0))
    im = ax.imshow(np.ma.masked_invalid(mean.T), origin="lower", cmap=cmap, vmin=0.0, vmax=1.0,
                   extent=[xe[0], xe[-1], ye[0], ye[-1]], interpolation="nearest")
    ax.set_xlim(xe[0], xe[-1])
    ax.set_ylim(ye[0], ye[-1])
    ax.set_xlabel("x (m)")
    ax.set_aspect("equal")
    return im


def write_pictures(layout: SceneLayout, u_map: np.ndarray, tmap: TraversableMap, points: np.ndarray,
                   lat: uf.PoseLattice, u_node: np.ndarray, agree: dict[str, Any], starts: list[PlanarPose],
                   params: UncertaintyParams) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = layout.uncertainty
    name = layout.name
    lam = f"{params.lambda_cd_cm:g} cm / {params.lambda_cd_deg:g}\N{DEGREE SIGN}"

    fig, ax = plt.subplots(figsize=(7, 5))
    im = _draw_camera_driven(ax, u_map, tmap)
    fig.colorbar(im, ax=ax, label=f"U_cd = 1 - fraction localised within {lam}")
    ax.set_title(f"{name}: camera-driven uncertainty\n{lat.n_nodes} nodes x {lat.n_headings} headings, "
                 f"{lat.spacing_m:g} m lattice")
    _save(fig, folder / "camera_driven.png")

    fig, ax = plt.subplots(figsize=(7, 5))
    im = _draw_world_driven(ax, points, tmap)
    fig.colorbar(im, ax=ax, label=f"U_wd (mean over the points of each 10 cm column, "
                                  f"z {TOP_VIEW_Z_M[0]:g}-{TOP_VIEW_Z_M[1]:g} m)")
    ax.set_title(f"{name}: world-driven uncertainty\n{len(points)} points, top view")
    _save(fig, folder / "world_driven.png")

    fig, axes = plt.subplots(1, 3, figsize=(17, 5), gridspec_kw={"width_ratios": [1, 1, 0.8]})
    im = _draw_camera_driven(axes[0], u_map, tmap)
    if starts:
        sx = np.array([[p.x, p.y, p.yaw] for p in starts])
        axes[0].quiver(sx[:, 0], sx[:, 1], -np.sin(sx[:, 2]), np.cos(sx[:, 2]), color="k", scale=40, width=0.004)
    axes[0].set_title("U_cd (arrows: test starts)")
    _draw_world_driven(axes[1], points, tmap)
    axes[1].set_title(f"U_wd, top view (points at z {TOP_VIEW_Z_M[0]:g}-{TOP_VIEW_Z_M[1]:g} m)")
    axes[0].set_xlim(axes[1].get_xlim())  # the same window, so the two maps line up side by side
    axes[0].set_ylim(axes[1].get_ylim())
    fig.colorbar(im, ax=axes[:2].tolist(), label="uncertainty", shrink=0.8)
    seen = agree.get("node_u_wd_seen")
    if seen is not None:
        ok = np.isfinite(seen)
        axes[2].scatter(u_node[ok], seen[ok], s=8, alpha=0.6)
        axes[2].set_xlim(-0.05, 1.05)
        axes[2].set_ylim(-0.05, 1.05)
    r = agree.get("pearson_r")
    axes[2].set_xlabel("U_cd of the node")
    axes[2].set_ylabel("mean U_wd of the points its frames see")
    auc = agree.get("frame_auc")
    axes[2].set_title("nodes: " + (f"Pearson r = {r:.2f}, Spearman = {agree['spearman_rho']:.2f}"
                                   if r is not None else "not enough variation")
                      + (f"\nframes: AUC(seen U_wd -> failure) = {auc:.2f}" if auc is not None else ""))
    fig.suptitle(f"{name}: scene uncertainty (cf. the paper's Figure 3)")
    _save(fig, folder / "agreement.png")


def _save(fig, path: Path) -> None:
    import matplotlib.pyplot as plt

    with fileio.atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight")
    plt.close(fig)


# ------------------------------------------------------------------ the stage


def build_uncertainty(scene_dir: Path | str, params: UncertaintyParams | None = None, seed: int = 0,
                      workers: int | None = None) -> dict[str, Any]:
    """Write every output of the stage into ``scene_dir`` (a scene folder with model/ and relocaliser/);
    returns the info record (also ``uncertainty/info.json``). ``workers`` overrides ``params.workers``."""
    from policy.scene_uncertainty.test_starts import select_test_starts

    params = params or UncertaintyParams()
    layout = SceneLayout(scene_dir)
    t_start = time.perf_counter()
    plan = fileio.read_json(layout.scan_plan)
    intr = read_intrinsics(layout.stream(plan["stream"]) / "intrinsics.yaml")
    n_workers = workers if workers is not None else (params.workers or available_cores())
    pool = WorkerPool(layout.root, intr, max(1, n_workers))
    timings: dict[str, float] = {}
    try:
        t = time.perf_counter()
        points, wd_info, wd_reused = compute_world_driven(layout, params, seed, intr, pool)
        timings["world_driven_s"] = time.perf_counter() - t
        t = time.perf_counter()
        lat, cd_meta, cd_reused = compute_lattice(layout, params, seed, intr, wd_info["key"], pool)
        timings["lattice_s"] = time.perf_counter() - t
    finally:
        pool.close()
    t = time.perf_counter()
    tmap = read_traversable_map(layout.traversable_map)
    u_node = lat.camera_driven(params.lambda_cd_cm, params.lambda_cd_deg)
    u_map = fill_camera_driven(tmap, lat.positions, u_node)
    uf.write_camera_driven(layout.root, u_map)
    timings["camera_driven_map_s"] = time.perf_counter() - t
    t = time.perf_counter()
    sel = select_test_starts(u_map, tmap, params.test_starts, params.test_start_min_distance_m,
                             params.test_start_max_uncertainty,
                             np.random.default_rng([seed, params.seed_stream, PART_STARTS]))
    uf.write_test_starts(layout.root, sel.poses, [
        f"test starts of {layout.name}: x y yaw per line (metres, metres, radians; PlanarPose)",
        f"rule: traversable cell centres >= {params.test_start_min_distance_m:g} m from every traversable cell "
        f"with U_cd <= {params.test_start_max_uncertainty:g}; heading uniform",
        f"qualifying fraction of the traversable area: {sel.qualifying_fraction:.4f}",
        f"distance used: {sel.min_distance_used_m:g} m" + ("" if sel.min_distance_used_m
                                                           == params.test_start_min_distance_m else " (relaxed)"),
        f"seed: {[seed, params.seed_stream, PART_STARTS]}"])
    timings["test_starts_s"] = time.perf_counter() - t
    t = time.perf_counter()
    agree = agreement(lat, u_node, params.lambda_cd_cm, params.lambda_cd_deg)
    write_pictures(layout, u_map, tmap, points, lat, u_node, agree, sel.poses, params)
    timings["pictures_s"] = time.perf_counter() - t
    timings["total_s"] = time.perf_counter() - t_start
    free = tmap.free
    success = lat.success(params.lambda_cd_cm, params.lambda_cd_deg)
    confident = (lat.cu_cm < 5.0) & (lat.cu_deg < 5.0)
    info = {
        "scene": layout.name, "seed": seed, "params": dataclasses.asdict(params), "workers": max(1, n_workers),
        "reused": {"world_driven": wd_reused, "lattice": cd_reused},
        "timings_s": timings,
        "lattice": {"nodes": lat.n_nodes, "headings": lat.n_headings, "spacing_m": lat.spacing_m,
                    "frames": int(lat.n_nodes * lat.n_headings), "seconds": cd_meta["seconds"],
                    "worker_ms_per_frame": cd_meta.get("worker_ms_per_frame"),
                    "icp_errors": cd_meta.get("icp_errors", 0),
                    "estimate_fraction": float((lat.n_hypotheses > 0).mean()),
                    "localised_fraction": float(success.mean()),
                    # The stop rule on the lattice: how often "ICP says within 5 cm / 5 deg" is true.
                    "icp_confident_fraction": float(confident.mean()),
                    "icp_confident_precision": float(success[confident].mean()) if confident.any() else None,
                    "icp_recall": float(confident[success].mean()) if success.any() else None,
                    # Every stop rule replayed from the stored evidence, as the cached environment does.
                    "stop_rules": lattice_stop_rules(lat, success)},
        "camera_driven": {"u_cd_node_mean": float(u_node.mean()), "u_cd_cell_mean": float(u_map[free].mean()),
                          "easy_area_fraction": float((u_map[free] <= params.test_start_max_uncertainty).mean()),
                          "histogram": np.histogram(u_map[free], bins=np.linspace(0, 1, 6))[0].tolist()},
        "world_driven": {k: v for k, v in wd_info.items() if k not in ("settings", "key")},
        "agreement": {k: v for k, v in agree.items() if k != "node_u_wd_seen"},
        "test_starts": {"count": len(sel.poses), "qualifying_fraction": sel.qualifying_fraction,
                        "min_distance_used_m": sel.min_distance_used_m},
    }
    fileio.write_json(layout.uncertainty / INFO_FILE, info)
    log.info("%s: U_cd mean %.3f over cells, U_wd mean %.3f, agreement r = %s, %.0f s", layout.name,
             info["camera_driven"]["u_cd_cell_mean"], wd_info["u_wd_mean"], agree.get("pearson_r"), timings["total_s"])
    return info


def stage_uncertainty(spec: Any, recipe_file: Path, work: Path) -> str | None:
    """Dataset stage: the uncertainty maps and test starts of the scene in ``work`` (see the module docstring)."""
    from aclkit.recipe import load_recipe

    try:
        import policy.camera_uncertainty.icp  # noqa: F401  (the lattice needs the ICP camera uncertainty)
    except ImportError as e:
        return f"policy.camera_uncertainty.icp is not available: {e}"
    params = load_recipe(recipe_file).uncertainty
    try:
        build_uncertainty(work, params, seed=int(spec.seed))
    except (FormatError, ValueError, RuntimeError) as e:
        return str(e)
    return None
