"""How faithfully the cached mode's pose lattice stands for live perception, pose by pose.

The evaluation's live and cached modes agree for the heuristics but not for the learned policy, whose live
episodes stop about twice as early (``results/acl-synthetic/live/ambiguity/live_vs_cached.json``). A cached
step replaces perception at the true pose by the lattice frame of the nearest node and heading: one frozen
RANSAC draw, taken at a pose up to ~18 cm and 15 deg away. This benchmark separates the two effects on
random traversable poses of the validation scenes (it tunes nothing on test). At each pose it perceives

* ``cached``: the environment's cached perception (``perceive_cached``);
* ``live_a`` and ``live_b``: live perception (render, localise, ICP, stop rule) at the pose with two
  independent RANSAC streams: what two visits of the same pose in live mode get;
* ``live_node``: live perception at the snapped lattice pose itself, on a third stream: what the lattice
  frame would be with another draw.

and records, for each, whether the stop rule fires, whether hypothesis 0 is within 5 cm / 5 deg of the pose
perceived, and whether it stops correctly (both). Reported: the correct-stop rate of each, the agreement of
pairs (``live_a``/``live_b`` isolates the draw; ``cached``/``live_node`` too, at the same pose;
``live_a``/``live_node`` adds the snap), and the second-look gain P(``live_b`` stops correctly | ``live_a``
does not), which the cached mode sets to 0 by construction: a pose that fails once fails on every revisit.

Scenes: ``$ACL_BENCH_FIDELITY_SCENES`` (comma list of scene folders), else every complete
``data/acl-synthetic/scenes/acl-synthetic-val-*``; poses per scene: ``$ACL_BENCH_FIDELITY_POSES`` (120).
"""

from __future__ import annotations

import math
import os
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from aclkit.conventions import PlanarPose, pose_error, world_from_cam_planar
from aclkit.recipe import REPO_ROOT
from aclkit.scene_format import verify_manifest

SEED = 23
KINDS = ("cached", "live_a", "live_b", "live_node")
PAIRS = (("live_a", "live_b"), ("cached", "live_node"), ("live_a", "live_node"), ("cached", "live_a"))


def _scenes() -> list[Path]:
    if os.environ.get("ACL_BENCH_FIDELITY_SCENES"):
        return [Path(p) for p in os.environ["ACL_BENCH_FIDELITY_SCENES"].split(",") if p]
    found = [p for p in sorted((REPO_ROOT / "data" / "acl-synthetic" / "scenes").glob("acl-synthetic-val-*"))
             if p.is_dir() and not verify_manifest(p)]
    if not found:
        raise FileNotFoundError("no complete acl-synthetic val scene under data/acl-synthetic/scenes: build them "
                                "(`aclkit dataset --recipe acl-synthetic --split val`) or set ACL_BENCH_FIDELITY_SCENES")
    return found


def wilson(k: int, n: int) -> list[float] | None:
    """95 % Wilson interval of k / n in percent, rounded for the report (``eval.episodes.wilson_interval``)."""
    from eval.episodes import wilson_interval

    ci = wilson_interval(k, n)
    return None if ci is None else [round(v, 1) for v in ci]


def _outcome(perception, pose_wfc: np.ndarray, cm: float, deg: float) -> tuple[bool, bool]:
    """(stop fires, hypothesis 0 within cm / deg of the pose perceived)."""
    est = perception.estimate
    correct = False
    if est is not None:
        e_deg, e_cm = pose_error(est, pose_wfc)
        correct = e_deg < deg and e_cm < cm
    return bool(perception.stop), correct


def sample_poses(free_xy: np.ndarray, cell_m: float, n: int, rng: np.random.Generator) -> list[PlanarPose]:
    """``n`` poses uniform over the traversable cells (jittered within the cell), yaw uniform."""
    picks = free_xy[rng.integers(len(free_xy), size=n)] + rng.uniform(-0.5, 0.5, (n, 2)) * cell_m
    return [PlanarPose(float(x), float(y), float(rng.uniform(-math.pi, math.pi))) for x, y in picks]


def run() -> dict:
    from policy.agent.env import (EnvConfig, lattice_pose, perceive_cached, perceive_live, scene_data,
                                  scene_lattice, set_render_threads)

    cfg = EnvConfig(mode="cached")
    set_render_threads(1)
    n_per = int(os.environ.get("ACL_BENCH_FIDELITY_POSES", "120"))
    rows: list[dict] = []
    t0, c0 = time.perf_counter(), time.process_time()
    scenes = _scenes()
    for s, root in enumerate(scenes):
        data = scene_data(str(root), cfg.hard_start_distance_m, cfg.hard_start_ucd)
        lat = scene_lattice(str(root))
        rng = np.random.default_rng([SEED, s])
        poses = sample_poses(data.free_xy, data.tmap.resolution, n_per, rng)
        for i, pose in enumerate(tqdm(poses, desc=f"{root.name}: poses", unit="pose")):
            if not data.tmap.is_free(np.array([[pose.x, pose.y]]))[0]:
                continue  # the jitter left the traversable area
            true = world_from_cam_planar(pose)
            node, heading = lat.nearest(pose.x, pose.y, pose.yaw)
            at_node = lattice_pose(lat, node, heading)
            row = {"scene": root.name, "offset_m": float(np.hypot(*(lat.positions[node] - [pose.x, pose.y]))),
                   "offset_deg": abs(math.degrees(math.remainder(pose.yaw - float(lat.headings[heading]),
                                                                 2 * math.pi)))}
            got = {"cached": (perceive_cached(data, cfg, pose), true)}
            for k, (kind, where) in enumerate((("live_a", true), ("live_b", true), ("live_node", at_node))):
                got[kind] = (perceive_live(data, cfg, where, np.random.default_rng([SEED, s, i, k])), where)
            for kind, (p, where) in got.items():
                stop, correct = _outcome(p, where, cfg.stop_cm, cfg.stop_deg)
                row[kind] = {"stop": stop, "correct": correct, "good": stop and correct}
            rows.append(row)
    return summarise(rows, scenes, n_per, time.perf_counter() - t0, time.process_time() - c0, cfg)


def summarise(rows: list[dict], scenes: list[Path], n_per: int, wall_s: float, cpu_s: float, cfg) -> dict:
    n = len(rows)
    metrics: dict[str, dict] = {"poses": {"value": n, "unit": f"traversable poses ({len(scenes)} val scenes)"}}
    for what in ("good", "correct", "stop"):
        for kind in KINDS:
            k = sum(r[kind][what] for r in rows)
            metrics[f"{kind}_{what}_pct"] = {"value": round(100 * k / max(n, 1), 1),
                                             "unit": f"% of poses, 95 % interval {wilson(k, n)}"}
    for a, b in PAIRS:
        k = sum(r[a]["good"] == r[b]["good"] for r in rows)
        metrics[f"agree_{a}_vs_{b}_pct"] = {"value": round(100 * k / max(n, 1), 1),
                                            "unit": f"% of poses with the same correct-stop verdict, {wilson(k, n)}"}
    fail_a = [r for r in rows if not r["live_a"]["good"]]
    k = sum(r["live_b"]["good"] for r in fail_a)
    metrics["second_look_gain_pct"] = {"value": round(100 * k / max(len(fail_a), 1), 1),
                                       "unit": f"% P(live_b stops correctly | live_a does not), {len(fail_a)} poses, "
                                               f"{wilson(k, len(fail_a))}; the cached mode's is 0"}
    good_a = [r for r in rows if r["live_a"]["good"]]
    k = sum(r["live_b"]["good"] for r in good_a)
    metrics["repeat_given_success_pct"] = {"value": round(100 * k / max(len(good_a), 1), 1),
                                           "unit": f"% P(live_b stops correctly | live_a does), {len(good_a)} poses, "
                                                   f"{wilson(k, len(good_a))}; the cached mode's is 100"}
    metrics["mean_snap_offset_cm"] = {"value": round(100 * float(np.mean([r["offset_m"] for r in rows])), 1),
                                      "unit": "cm from the pose to its lattice node"}
    metrics["mean_snap_offset_deg"] = {"value": round(float(np.mean([r["offset_deg"] for r in rows])), 1),
                                       "unit": "deg from the pose's yaw to its lattice heading"}
    metrics["cpu_s_per_pose"] = {"value": round(cpu_s / max(n, 1), 2), "unit": "s (3 live perceptions + 1 cached)"}
    per_scene = {}
    for root in scenes:
        rs = [r for r in rows if r["scene"] == root.name]
        per_scene[root.name] = {kind: round(100 * sum(r[kind]["good"] for r in rs) / max(len(rs), 1), 1)
                                for kind in KINDS} | {"poses": len(rs)}
    return {"name": "lattice_fidelity", "metrics": metrics,
            "settings": {"scenes": [p.name for p in scenes], "poses_per_scene": n_per, "seed": SEED,
                         "stop_rule": cfg.stop_rule, "success": [cfg.stop_cm, cfg.stop_deg],
                         "render_threads": 1, "wall_s": round(wall_s, 1), "cpu_s": round(cpu_s, 1),
                         "good_stop_pct_per_scene": per_scene,
                         "load_average_1min_end": os.getloadavg()[0]}}
