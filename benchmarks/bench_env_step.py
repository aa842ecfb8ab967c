"""Environment step time, live against cached, median ms per step (target: live <= 100 ms).

Live step: render the instant RGB-D frame, localise it (FAST_QUERY), coloured-ICP
camera uncertainty, observation (maps, point hits). Cached step: the pose
lattice's stored answers plus a small depth frame for the hits. Both run the
same random-action episodes (same seeds, so the same trajectories until an
episode ends) at the default observation size (64 x 64 map, 1024 points), and
the live step is also split into its parts on the poses the live episodes
visited.

Scene: ``ACL_BENCH_SCENE`` if set, else the first dataset scene that has its
uncertainty stage outputs (acl-synthetic before mini, so 640 x 480 frames when
there is one); the settings record which scene and frame size were used.
"""

from __future__ import annotations

import glob
import os
import time
from pathlib import Path

import numpy as np

from aclkit.conventions import PlanarPose, world_from_cam_planar
from aclkit.recipe import REPO_ROOT

N_LIVE_STEPS = 60
N_CACHED_STEPS = 300
CANDIDATES = ["data/acl-synthetic/scenes/acl-synthetic-test-*", "data/acl-synthetic/scenes/acl-synthetic-train-*",
              "data/mini/scenes/mini-test-*", "data/mini/scenes/mini-train-*"]


def pick_scene() -> Path:
    if os.environ.get("ACL_BENCH_SCENE"):
        return Path(os.environ["ACL_BENCH_SCENE"])
    for pattern in CANDIDATES:
        for s in sorted(glob.glob(str(REPO_ROOT / pattern))):
            p = Path(s)
            if (p / "uncertainty" / "lattice.npz").is_file() and (p / "relocaliser" / "model.npz").is_file():
                return p
    raise RuntimeError("no scene with uncertainty outputs: run `make dataset` (the uncertainty stage) or set "
                       "ACL_BENCH_SCENE")


def _run(env, n_steps: int, seed: int) -> tuple[list[float], list[PlanarPose]]:
    rng = np.random.default_rng(seed)
    times, poses = [], []
    env.reset(seed=seed)
    env.step(0)  # warm-up: the renderer's first frame compiles its kernel
    episode = 0
    while len(times) < n_steps:
        t0 = time.perf_counter()
        _, _, term, trunc, info = env.step(int(rng.integers(3)))
        times.append(time.perf_counter() - t0)
        poses.append(PlanarPose(*info["pose"]))
        if term or trunc:
            episode += 1
            env.reset(seed=seed + episode)
    return times, poses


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
    t0 = time.perf_counter()
    live = ActiveLocalizationEnv([scene], mode="live")
    live.reset(seed=0)
    live_load = time.perf_counter() - t0
    live_times, live_poses = _run(live, N_LIVE_STEPS, 0)
    parts = _parts(live, live_poses)
    cached = ActiveLocalizationEnv([scene], mode="cached")
    cached_times, _ = _run(cached, N_CACHED_STEPS, 0)
    paper = ActiveLocalizationEnv([scene], mode="live", map_size=256, n_points=16384)
    paper_times, _ = _run(paper, N_LIVE_STEPS // 2, 0)
    med_live, med_cached = float(np.median(live_times)), float(np.median(cached_times))
    ms = lambda v: round(1e3 * float(v), 1)  # noqa: E731
    metrics = {
        "live_ms_per_step_median": {"value": ms(med_live), "unit": "ms"},
        "live_ms_per_step_p90": {"value": ms(np.percentile(live_times, 90)), "unit": "ms"},
        "cached_ms_per_step_median": {"value": ms(med_cached), "unit": "ms"},
        "cached_ms_per_step_p90": {"value": ms(np.percentile(cached_times, 90)), "unit": "ms"},
        "speedup_cached_vs_live": {"value": round(med_live / med_cached, 1), "unit": "x"},
        "live_paper_size_ms_per_step_median": {"value": ms(np.median(paper_times)), "unit": "ms"},
        "live_first_reset_s": {"value": round(live_load, 1), "unit": "s"},
    }
    for k, v in parts.items():
        metrics[f"live_{k}_ms_median"] = {"value": ms(np.median(v)), "unit": "ms"}
    intr = live._data[0].intr
    return {"name": "env_step", "metrics": metrics,
            "settings": {"scene": scene.name, "frame": f"{intr.width}x{intr.height}", "live_steps": N_LIVE_STEPS,
                         "cached_steps": N_CACHED_STEPS, "map_size": live.config.observation.map_size,
                         "n_points": live.config.observation.n_points, "paper_size": "256 x 256 map, 16384 points",
                         "render_threads": live.config.render_threads, "target_live_ms": 100}}
