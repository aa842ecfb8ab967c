"""The ``uncertainty`` dataset stage: camera-driven U_cd, world-driven U_wd and the test starts.

Outputs (format: ``aclkit.uncertainty_format``, ``datasets/FORMAT.md``)::

    uncertainty/world_driven.npy, .json    U_wd points (x, y, z, U_wd) and how they were made
    uncertainty/world_driven.png           top view of U_wd
    uncertainty/lattice.npz                relocaliser + camera-uncertainty results on the pose lattice
    uncertainty/camera_driven.npy, .png    U_cd (from the scene-model frames) on the traversable map's grid
                                           (-1 off the map), colour bar
    uncertainty/agreement.png              U_cd and U_wd side by side (the paper's Figure 3) and their agreement
    uncertainty/info.json                  settings, statistics, timings
    test_starts.txt                        the start poses (``policy.scene_uncertainty.test_starts``)

The parts, in the order the stage runs them: U_wd
(``policy.scene_uncertainty.world_driven``; its work items here,
``compute_world_driven``), then U_cd on the pose lattice
(``policy.scene_uncertainty.camera_driven``), the U_cd map, the test starts,
the pictures (``policy.scene_uncertainty.pictures``) and ``info.json``.

Work is spread over a pool of processes (``policy.scene_uncertainty.workers``),
each loading the renderer and the relocaliser once; a script calling
``build_uncertainty`` with more than one worker needs the usual
``if __name__ == "__main__":`` guard. An interrupted stage resumes where it
stopped, and a finished part is reused on a rerun when its recorded settings
and input checksums match (``policy.scene_uncertainty.reuse``).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

from aclkit import fileio
from aclkit import uncertainty_format as uf
from aclkit.conventions import Intrinsics
from aclkit.fileio import FormatError
from aclkit.recipe import UncertaintyParams
from aclkit.scene_format import SceneLayout, read_intrinsics, read_traversable_map
from policy.scene_uncertainty.camera_driven import (agreement, compare_camera_driven, compute_lattice,
                                                    fill_camera_driven, lattice_stop_rules)
from policy.scene_uncertainty.pictures import write_pictures
from policy.scene_uncertainty.reuse import (PART_STARTS, PART_WD_POINTS, PART_WD_POSES, clear_caches, fingerprint,
                                            read_cache, settings_key)
from policy.scene_uncertainty.workers import WorkerPool, available_cores, current_worker
from policy.scene.model import MESH_NAME as MODEL_MESH

log = logging.getLogger("aclkit.policy.uncertainty")

INFO_FILE = uf.INFO_FILE
WORLD_INFO_FILE = "world_driven.json"


# ------------------------------------------------------------------ the world-driven part


def world_settings(layout: SceneLayout, params: UncertaintyParams, seed: int, intr: Intrinsics) -> dict[str, Any]:
    return {"n_wd_r": params.n_wd_r, "lambda_wd_m": params.lambda_wd_m, "n_wd_p": params.n_wd_p,
            "wd_pixel_step": params.wd_pixel_step, "wd_candidate_factor": params.wd_candidate_factor,
            "seed": [seed, params.seed_stream], "intrinsics": dataclasses.asdict(intr),
            "inputs": fingerprint({"relocaliser": layout.relocaliser, "mesh": layout.mesh.parent,
                                    "points": layout.scene_model / "points.ply",
                                    "map": layout.traversable_map.with_suffix(".png")})}


def _wd_task(task: dict) -> dict:
    """Render a batch of random frames, test their pixels' routing and count them onto the candidates."""
    from policy.relocaliser.relocaliser import numba_threads
    from policy.scene_uncertainty.world_driven import render_chunk_counts

    wk = current_worker()
    t0 = time.perf_counter()
    candidates = np.load(task["candidates"], allow_pickle=False)
    with numba_threads(wk.threads):
        counts = render_chunk_counts(wk.renderer, wk.reloc.forest, wk.examples, wk.intr, candidates,
                                     np.asarray(task["poses"]), task["lambda_wd_m"], task["pixel_step"])
    fileio.write_npz(Path(task["cache"]), dict(seen=counts.seen, missed=counts.missed, items=np.asarray(task["items"]),
                                               pixels=np.array([counts.pixels, counts.pixels_missed], np.int64)))
    return {"cache": task["cache"], "frames": len(task["poses"]), "seconds": time.perf_counter() - t0}


def compute_world_driven(layout: SceneLayout, params: UncertaintyParams, seed: int, intr: Intrinsics,
                         pool: WorkerPool) -> tuple[np.ndarray, dict[str, Any], bool]:
    """U_wd points (P, 4), their info record and whether a finished result was reused."""
    from policy.scene_uncertainty.world_driven import candidate_points, random_traversable_poses, select_points

    folder = layout.uncertainty
    settings = world_settings(layout, params, seed, intr)
    key = settings_key(settings)
    info_path = folder / WORLD_INFO_FILE
    try:
        if fileio.read_json(info_path).get("key") == key:
            return uf.read_world_driven(layout.root), fileio.read_json(info_path), True
    except FormatError:
        pass  # nothing reusable: compute
    t0 = time.perf_counter()
    folder.mkdir(parents=True, exist_ok=True)
    clear_caches(folder, "wd", keep_key=key)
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
        if read_cache(cache, frames) is not None:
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
        arrays = read_cache(cache)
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
    clear_caches(folder, "wd")
    return points, info, False


def _candidates_npy(folder: Path, key: str, candidates: np.ndarray) -> Path:
    """The candidates as a plain .npy beside the caches (workers np.load it), written once."""
    path = folder / f".wd-{key}-candidates.npy"
    if not path.is_file():
        with fileio.atomic_path(path) as tmp:
            np.save(tmp, candidates)
    return path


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
    u_node = lat.camera_driven(params.lambda_cd_cm, params.lambda_cd_deg, frames="model")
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
        "camera_driven": {"rendered_from": f"{layout.scene_model.name}/{MODEL_MESH}",
                          "world_vs_model": compare_camera_driven(lat, params.lambda_cd_cm, params.lambda_cd_deg,
                                                                  params.test_start_max_uncertainty),
                          "u_cd_node_mean": float(u_node.mean()), "u_cd_cell_mean": float(u_map[free].mean()),
                          "easy_area_fraction": float((u_map[free] <= params.test_start_max_uncertainty).mean()),
                          "histogram": np.histogram(u_map[free], bins=np.linspace(0, 1, 6))[0].tolist()},
        "world_driven": {k: v for k, v in wd_info.items() if k not in ("settings", "key")},
        "agreement": {k: v for k, v in agree.items() if k != "node_u_wd_seen"},
        "test_starts": {"count": len(sel.poses), "qualifying_fraction": sel.qualifying_fraction,
                        "min_distance_requested_m": params.test_start_min_distance_m,
                        "min_distance_used_m": sel.min_distance_used_m,
                        "relaxed": sel.min_distance_used_m < params.test_start_min_distance_m},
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
