"""Environment step time at 640 x 480 on an acl-synthetic scene, live against cached (target: live p90 <= 100 ms).

Live step: render the instant RGB-D frame, localise it (FAST_QUERY), coloured-ICP
camera uncertainty, the stop rule, observation (maps, point hits); one
environment in this process, the default observation size (64 x 64 map, 1024
points). Cached step: the pose lattice's stored answers plus a small depth
frame for the hits. Both run the same random-action episodes (same seeds).
Reported: median, p90 and p99 of all live steps; the live step split into its
parts on the poses the episodes visited; and, separately, the stop-candidate
steps, whose stop rule runs extra renders and registrations (the default
``ambiguity`` rule's refined ICP and rival checks): random walks rarely reach a
candidate, so candidates are also measured at the basis stream's keyframe
poses, where the relocaliser usually succeeds.

Scene: ``ACL_BENCH_SCENE`` if set, else the first acl-synthetic test (then
train) scene of ``data/acl-synthetic`` with its uncertainty stage outputs.
The smaller mini scenes (320 x 240) are not a fallback: their steps are
cheaper and would be quoted against the 640 x 480 target. The settings
record the scene, its frame size and the machine's load.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from aclkit.conventions import PlanarPose, world_from_cam_planar
from orchestrate.benchrun import bench_scene, bench_scene_id

N_LIVE_STEPS = 200
N_CACHED_STEPS = 300
N_KEYFRAME_POSES = 40
CANDIDATES = ["data/acl-synthetic/scenes/acl-synthetic-test-*", "data/acl-synthetic/scenes/acl-synthetic-train-*"]


def pick_scene() -> Path:
    return bench_scene(CANDIDATES, ("uncertainty/lattice.npz", "relocaliser/model.npz"),
                       "acl-synthetic scene")


def _run(env, n_steps: int, seed: int) -> tuple[list[float], list[PlanarPose], list[float]]:
    """Step times (s), the poses visited, and each step's stop-check cost (ms; > 0: a stop candidate)."""
    rng = np.random.default_rng(seed)
    times, poses, stop_ms = [], [], []
    env.reset(seed=seed)
    env.step(0)  # warm-up: the renderer's first frame compiles its kernel
    episode = 0
    while len(times) < n_steps:
        t0 = time.perf_counter()
        _, _, term, trunc, info = env.step(int(rng.integers(3)))
        times.append(time.perf_counter() - t0)
        poses.append(PlanarPose(*info["pose"]))
        stop_ms.append(float(env._perception.stop_check_ms))  # a timing: kept out of info, which replays exactly
        if term or trunc:
            episode += 1
            env.reset(seed=seed + episode)
    return times, poses, stop_ms


def _keyframe_candidates(env) -> tuple[list[float], list[float]]:
    """Live perception (the step's work) at basis keyframe poses: total seconds and stop-check ms of the
    frames that were stop candidates."""
    from aclkit import fileio
    from aclkit.scene_format import SceneLayout, read_stream
    from policy.agent import env as E

    data = env._data[0]
    layout = SceneLayout(data.root)
    _, frames = read_stream(layout.stream(fileio.read_json(layout.scan_plan)["stream"]))
    rng = np.random.default_rng(1)
    pick = rng.choice(len(frames), min(N_KEYFRAME_POSES, len(frames)), replace=False)
    totals, extra = [], []
    for i in sorted(pick):
        t0 = time.perf_counter()
        p = E.perceive_live(data, env.config, frames[i].world_from_cam, rng)
        if p.stop_check_ms > 0:
            totals.append(time.perf_counter() - t0)
            extra.append(p.stop_check_ms)
    return totals, extra


def _parts(env, poses: list[PlanarPose]) -> dict[str, list[float]]:
    from policy.agent import env as E

    data = env._data[0]
    c = env.config
    renderer = E.fast_renderer(str(data.root), data.intr)
    reloc = E.scene_relocaliser(str(data.root), c.relocaliser_threads)
    est = E.scene_uncertainty_estimator(str(data.root), data.intr, c.icp)
    obs = env._observer
    rng = np.random.default_rng(0)
    parts: dict[str, list[float]] = {"render": [], "localise": [], "icp": [], "observation": []}
    for pose in poses:
        t0 = time.perf_counter()
        frame = renderer.render(world_from_cam_planar(pose))
        t1 = time.perf_counter()
        hyps = reloc.localise(frame.color, frame.depth, data.intr, rng)
        t2 = time.perf_counter()
        h0 = hyps[0].world_from_cam if hyps else None
        cu = est(frame.color, frame.depth, h0)
        t3 = time.perf_counter()
        pts = E.frame_points(frame.depth, data.intr, c.observation.hit_frame_width)
        obs.observe(h0, pts, cu.rotation_deg, cu.translation_cm)
        t4 = time.perf_counter()
        for k, a, b in (("render", t0, t1), ("localise", t1, t2), ("icp", t2, t3), ("observation", t3, t4)):
            parts[k].append(b - a)
    return parts


def run() -> dict:
    from policy.agent.env import ActiveLocalizationEnv

    scene = pick_scene()
    load_start = os.getloadavg()[0]
    t0 = time.perf_counter()
    live = ActiveLocalizationEnv([scene], mode="live")
    live.reset(seed=0)
    live_load = time.perf_counter() - t0
    live_times, live_poses, live_stop_ms = _run(live, N_LIVE_STEPS, 0)
    parts = _parts(live, live_poses)
    kf_totals, kf_extra = _keyframe_candidates(live)
    cached = ActiveLocalizationEnv([scene], mode="cached")
    cached_times, _, _ = _run(cached, N_CACHED_STEPS, 0)
    paper = ActiveLocalizationEnv([scene], mode="live", map_size=256, n_points=16384)
    paper_times, _, _ = _run(paper, N_LIVE_STEPS // 4, 0)
    med_live, med_cached = float(np.median(live_times)), float(np.median(cached_times))
    ms = lambda v: round(1e3 * float(v), 1)  # noqa: E731
    walk_candidates = [t for t, e in zip(live_times, live_stop_ms) if e > 0]
    others = [t for t, e in zip(live_times, live_stop_ms) if e == 0]
    metrics = {
        "live_ms_per_step_median": {"value": ms(med_live), "unit": "ms"},
        "live_ms_per_step_p90": {"value": ms(np.percentile(live_times, 90)), "unit": "ms"},
        "live_ms_per_step_p99": {"value": ms(np.percentile(live_times, 99)), "unit": "ms"},
        "live_ms_per_non_candidate_step_p90": {"value": ms(np.percentile(others, 90)), "unit": "ms"},
        "live_stop_candidate_steps": {"value": len(walk_candidates), "unit": f"of {len(live_times)} walk steps"},
        "cached_ms_per_step_median": {"value": ms(med_cached), "unit": "ms"},
        "cached_ms_per_step_p90": {"value": ms(np.percentile(cached_times, 90)), "unit": "ms"},
        "speedup_cached_vs_live": {"value": round(med_live / med_cached, 1), "unit": "x"},
        "live_paper_size_ms_per_step_median": {"value": ms(np.median(paper_times)), "unit": "ms"},
        "live_first_reset_s": {"value": round(live_load, 1), "unit": "s"},
    }
    if walk_candidates:
        metrics["live_ms_per_candidate_step_median"] = {"value": ms(np.median(walk_candidates)), "unit": "ms"}
    if kf_totals:
        metrics["keyframe_candidate_perception_ms_median"] = {"value": ms(np.median(kf_totals)), "unit": "ms"}
        metrics["keyframe_candidate_stop_check_ms_median"] = {"value": round(float(np.median(kf_extra)), 1),
                                                              "unit": "ms"}
        metrics["keyframe_candidates"] = {"value": len(kf_totals), "unit": f"of {N_KEYFRAME_POSES} keyframe poses"}
    for k, v in parts.items():
        metrics[f"live_{k}_ms_median"] = {"value": ms(np.median(v)), "unit": "ms"}
    intr = live._data[0].intr
    return {"name": "env_step", "metrics": metrics,
            "settings": {"scene": bench_scene_id(scene), "scene_folder": scene.name,
                         "frame": f"{intr.width}x{intr.height}", "live_steps": N_LIVE_STEPS,
                         "cached_steps": N_CACHED_STEPS, "keyframe_poses": N_KEYFRAME_POSES,
                         "stop_rule": live.config.stop_rule, "map_size": live.config.observation.map_size,
                         "n_points": live.config.observation.n_points, "paper_size": "256 x 256 map, 16384 points",
                         "render_threads": live.config.render_threads, "environments": 1,
                         "load_average_start_end": [round(load_start, 2), round(os.getloadavg()[0], 2)],
                         "target_live_p90_ms": 100}}
