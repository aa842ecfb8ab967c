"""Fast renderer: ms per 640x480 RGB-D frame after the first, Mitsuba 3 against Open3D.

Scene: the analytic box room tessellated at 2 cm (about 300k triangles, the
size of an exported scene mesh), 30 poses on the agent's 1 m plane. Target:
<= 30 ms per frame for Mitsuba after the first (JIT-compiling) frame.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from aclkit.conventions import Intrinsics, PlanarPose, world_from_cam_planar
from aclkit.fileio import write_mesh_ply
from aclkit.synthetic import box_room
from policy.scene.renderer import MitsubaRenderer, Open3DRenderer

N_POSES = 30


def _time(renderer, poses) -> tuple[float, list[float]]:
    t0 = time.perf_counter()
    renderer.render(poses[0])
    first = time.perf_counter() - t0
    times = []
    for pose in poses[1:]:
        t0 = time.perf_counter()
        renderer.render(pose)
        times.append(time.perf_counter() - t0)
    return first, times


def run() -> dict:
    rng = np.random.default_rng(0)
    intr = Intrinsics()
    verts, tris, cols = box_room((6.0, 5.0, 2.7), spacing=0.02)
    poses = [world_from_cam_planar(PlanarPose(rng.uniform(0.5, 5.5), rng.uniform(0.5, 4.5), rng.uniform(0, 6.28)))
             for _ in range(N_POSES)]
    with tempfile.TemporaryDirectory() as tmp:
        mesh = Path(tmp) / "room.ply"
        write_mesh_ply(mesh, verts, tris, cols)
        t0 = time.perf_counter()
        mitsuba = MitsubaRenderer(mesh, intr)
        load_mi = time.perf_counter() - t0
        first_mi, times_mi = _time(mitsuba, poses)
        open3d = Open3DRenderer(mesh, intr)
        first_o3d, times_o3d = _time(open3d, poses)
    med_mi, med_o3d = float(np.median(times_mi)), float(np.median(times_o3d))
    return {
        "name": "renderer",
        "metrics": {
            "mitsuba_ms_per_frame_median": {"value": round(1e3 * med_mi, 1), "unit": "ms"},
            "mitsuba_ms_per_frame_p90": {"value": round(1e3 * float(np.percentile(times_mi, 90)), 1), "unit": "ms"},
            "mitsuba_first_frame_ms": {"value": round(1e3 * first_mi, 1), "unit": "ms"},
            "mitsuba_scene_load_ms": {"value": round(1e3 * load_mi, 1), "unit": "ms"},
            "open3d_ms_per_frame_median": {"value": round(1e3 * med_o3d, 1), "unit": "ms"},
            "speedup_mitsuba_vs_open3d": {"value": round(med_o3d / med_mi, 2), "unit": "x"},
        },
        "settings": {"width": intr.width, "height": intr.height, "triangles": int(len(tris)), "poses": N_POSES,
                     "supersample": 1, "variant": mitsuba.mi.variant()},
    }
