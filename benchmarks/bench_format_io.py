"""Dataset format I/O: write and read one 640x480 RGB-D frame, against raw .npy.

The baseline (np.save / np.load of the same arrays, uncompressed) is the
floor any file format pays; the ratio says what PNG + EXR + atomic renames
cost on top of it.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from aclkit.conventions import Intrinsics, PlanarPose, world_from_cam_planar
from aclkit.scene_format import Frame, frame_name, read_frame, write_frame, write_intrinsics

N_FRAMES = 20


def _synthetic_frame(rng: np.random.Generator, intr: Intrinsics, i: int) -> Frame:
    # Smooth depth and textured colour so the compressors see realistic data.
    yy, xx = np.mgrid[0:intr.height, 0:intr.width]
    depth = (1.5 + 0.5 * np.sin(xx / 60.0 + i) * np.cos(yy / 45.0)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.02] = 0.0
    color = np.clip(128 + 60 * np.sin(xx[..., None] / (7.0 + np.arange(3))) + rng.normal(0, 8, (*depth.shape, 3)), 0, 255)
    pose = world_from_cam_planar(PlanarPose(0.1 * i, 0.0, 0.2 * i))
    return Frame(frame_name(i), color.astype(np.uint8), depth, pose)


def run() -> dict:
    rng = np.random.default_rng(0)
    intr = Intrinsics()
    frames = [_synthetic_frame(rng, intr, i) for i in range(N_FRAMES)]
    with tempfile.TemporaryDirectory() as tmp:
        ours, raw = Path(tmp) / "ours", Path(tmp) / "raw"
        raw.mkdir()
        write_intrinsics(ours / "intrinsics.yaml", intr)

        t0 = time.perf_counter()
        for f in frames:
            write_frame(ours, f)
        t_write = (time.perf_counter() - t0) / N_FRAMES
        t0 = time.perf_counter()
        for f in frames:
            read_frame(ours, f.name, intr)
        t_read = (time.perf_counter() - t0) / N_FRAMES

        t0 = time.perf_counter()
        for f in frames:
            np.save(raw / f"{f.name}.color.npy", f.color)
            np.save(raw / f"{f.name}.depth.npy", f.depth)
            np.save(raw / f"{f.name}.pose.npy", f.world_from_cam)
        t_write_raw = (time.perf_counter() - t0) / N_FRAMES
        t0 = time.perf_counter()
        for f in frames:
            for part in ("color", "depth", "pose"):
                np.load(raw / f"{f.name}.{part}.npy")
        t_read_raw = (time.perf_counter() - t0) / N_FRAMES

        bytes_ours = sum(p.stat().st_size for p in ours.glob("frame-*")) / N_FRAMES
        bytes_raw = sum(p.stat().st_size for p in raw.iterdir()) / N_FRAMES
    return {
        "name": "format_io",
        "metrics": {
            "write_ms_per_frame": {"value": round(1e3 * t_write, 2), "unit": "ms"},
            "read_ms_per_frame": {"value": round(1e3 * t_read, 2), "unit": "ms"},
            "write_ratio_vs_npy": {"value": round(t_write / t_write_raw, 2), "unit": "x"},
            "read_ratio_vs_npy": {"value": round(t_read / t_read_raw, 2), "unit": "x"},
            "bytes_per_frame": {"value": int(bytes_ours), "unit": "B"},
            "size_ratio_vs_npy": {"value": round(bytes_ours / bytes_raw, 3), "unit": "x"},
        },
        "settings": {"frames": N_FRAMES, "width": intr.width, "height": intr.height,
                     "files": "color.png + depth.exr (ZIP, float32) + depth.png (uint16 mm) + pose.txt"},
    }
