"""Realism check: our Cycles basis frames against real 7-Scenes frames, in numbers and pictures.

Three acl-synthetic scenes, drawn at random under a fixed seed from the
recipe's 40, are built as ``make dataset`` builds them (``pipeline.build_scene``
in a subprocess), their scans planned (``pipeline.basis_scan``), and four
keyframes spread evenly along each scan rendered by Cycles at the recipe's
setting (``pipeline.render_basis``). Real frames: 48 frames spread evenly
over the 7-Scenes redkitchen sequence in ``/work/shared/data/`` (the
withheld blocks 250-299, 550-599 and 850-899 are excluded by index, even
though the folder lacks them). Both sets go through ``eval.realism``:
depth-edge density, hole-boundary density, SIFT keypoints, gravity-relative
normal histograms, valid depth, colour statistics. A third set is our frames
with the recipe's optional sensor model applied to their depth
(``pipeline.sensor_model.noisy_depth``: Kinect-like noise, quantisation and
holes): it tells which differences the sensor explains and which the scenes do.

The two cameras differ, and that is part of what is measured: ours renders
640x480 at f = 480 px (67 deg across) with noise-free depth, the Kinect 640x480
at f = 585 px (57 deg) with its holes and quantisation.

Pictures: ``docs/realism/`` (committed) holds our frames' contact sheet and
the histogram plot; ``reports/realism/`` (not committed) holds the gallery page
``index.html`` with our frames beside the real ones. The real frames stay out
of the repository because 7-Scenes may not be redistributed beyond the shared
folder (its README).
"""

from __future__ import annotations

import dataclasses
import html
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from aclkit import fileio
from aclkit.exchange import list_7scenes_frames, read_7scenes_frame, read_7scenes_intrinsics
from aclkit.recipe import REPO_ROOT, SensorParams, load_recipe, scene_specs, to_dict
from aclkit.scene_format import SceneLayout, read_stream
from eval import realism
from eval.realism import SCALARS, FrameStatistics, camera_up, frame_statistics, summarise
from policy.relocaliser.forest import REDKITCHEN

RECIPE = "acl-synthetic"
SEED = 30  # issue 30: which scenes are drawn
SCENES, FRAMES_PER_SCENE = 3, 4
REAL = REDKITCHEN  # the shared real frames, ../shared beside the repository
REAL_FRAMES, REAL_SHOWN = 48, 12
WITHHELD = ((250, 299), (550, 599), (850, 899))  # reserved for independent evaluation: never read
DOCS_DIR = REPO_ROOT / "docs" / "realism"
REPORT_DIR = REPO_ROOT / "reports" / "realism"
THUMB = (96, 128)  # rows, columns of one colour or depth thumbnail
DEPTH_RANGE_M = 5.0  # thumbnails map 0..5 m onto the colour map; invalid depth is black


def real_names() -> list[str]:
    names = [n for n in list_7scenes_frames(REAL)
             if not any(lo <= int(n.split("-")[1]) <= hi for lo, hi in WITHHELD)]
    return [names[i] for i in np.linspace(0, len(names) - 1, REAL_FRAMES).round().astype(int)]


def render_ours(work: Path) -> tuple[list[dict], dict]:
    """Build, plan and render the drawn scenes; returns frames (scene, name, color, depth, pose, intr) and timings."""
    from pipeline.basis_scan import plan_basis_scan

    recipe = load_recipe(RECIPE)
    specs = scene_specs(recipe)
    rng = np.random.default_rng(SEED)
    chosen = [specs[i] for i in sorted(rng.choice(len(specs), SCENES, replace=False))]
    recipe_file = work / "recipe.yaml"
    fileio.write_yaml(recipe_file, to_dict(recipe))
    frames, timing = [], {"build_s": [], "scan_s": [], "render_s": []}
    for spec in chosen:
        scene = work / spec.scene_id
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "pipeline.build_scene", "--recipe", str(recipe_file),
                        "--scene-id", spec.scene_id, "--split", spec.split, "--seed", str(spec.seed),
                        "--out", str(scene)], check=True, capture_output=True, cwd=REPO_ROOT)
        t1 = time.perf_counter()
        plan = plan_basis_scan(scene, recipe, spec.seed)
        keys = plan["keyframes"]
        plan["keyframes"] = [keys[i] for i in np.linspace(0, len(keys) - 1, FRAMES_PER_SCENE).round().astype(int)]
        plan["sparse_stream"] = None
        fileio.write_json(SceneLayout(scene).scan_plan, plan)
        t2 = time.perf_counter()
        proc = subprocess.run([sys.executable, "-m", "pipeline.render_basis", "--scene", str(scene),
                               "--recipe", str(recipe_file)], capture_output=True, text=True, cwd=REPO_ROOT)
        t3 = time.perf_counter()
        intr, stream = read_stream(SceneLayout(scene).stream(plan["stream"]))
        if proc.returncode != 0 and len(stream) < FRAMES_PER_SCENE:
            raise RuntimeError(f"{spec.scene_id}: render failed: {proc.stderr[-2000:]}")
        timing["build_s"].append(t1 - t0)
        timing["scan_s"].append(t2 - t1)
        timing["render_s"].append(t3 - t2)
        frames += [dict(scene=spec.scene_id, name=f.name, color=f.color, depth=f.depth, pose=f.world_from_cam,
                        intr=intr, up_world=np.array([0.0, 0.0, 1.0])) for f in stream]  # our world is z up
    return frames, timing


def read_real() -> list[dict]:
    gravity = np.loadtxt(REAL / "gravity-direction.txt")  # points down in the sequence's world frame
    frames = []
    for name in real_names():
        f, _ = read_7scenes_frame(REAL, name)
        intr = read_7scenes_intrinsics(REAL, f.depth.shape[1], f.depth.shape[0])
        frames.append(dict(scene="7scenes-redkitchen", name=name, color=f.color, depth=f.depth,
                           pose=f.world_from_cam, intr=intr, up_world=-gravity))
    return frames


def with_sensor(frames: list[dict]) -> list[dict]:
    """Our frames with the sensor model's depth (its defaults, one seeded draw per frame)."""
    from pipeline.sensor_model import noisy_depth

    return [dict(f, depth=noisy_depth(f["depth"], f["intr"], SensorParams(), np.random.default_rng([SEED, i])))
            for i, f in enumerate(frames)]


def measure(frames: list[dict]) -> list[FrameStatistics]:
    return [frame_statistics(f["color"], f["depth"], f["intr"], camera_up(f["pose"], f["up_world"]))
            for f in frames]


# ------------------------------------------------------------------ pictures

def _thumb(image: np.ndarray) -> np.ndarray:
    h, w = image.shape[:2]
    rows = (np.arange(THUMB[0]) * h / THUMB[0]).astype(int)
    cols = (np.arange(THUMB[1]) * w / THUMB[1]).astype(int)
    return image[rows][:, cols]


def _tile(frame: dict) -> np.ndarray:
    """Colour beside depth (turbo over 0..DEPTH_RANGE_M, black where invalid), thumbnail size."""
    from matplotlib import colormaps

    depth = _thumb(frame["depth"])
    coloured = (colormaps["turbo"](np.clip(depth / DEPTH_RANGE_M, 0, 1))[..., :3] * 255).astype(np.uint8)
    coloured[depth <= 0] = 0
    return np.concatenate([_thumb(frame["color"]), coloured], axis=1)


def contact_sheet(frames: list[dict], columns: int) -> np.ndarray:
    tiles = [_tile(f) for f in frames]
    gap = np.full((tiles[0].shape[0], 4, 3), 255, np.uint8)
    rows = []
    for i in range(0, len(tiles), columns):
        row = tiles[i:i + columns]
        row += [np.full_like(tiles[0], 255)] * (columns - len(row))
        rows.append(np.concatenate([x for t in row for x in (t, gap)][:-1], axis=1))
        rows.append(np.full((4, rows[-1].shape[1], 3), 255, np.uint8))
    return np.concatenate(rows[:-1], axis=0)


def plot_statistics(path: Path, sets: dict[str, tuple[list[FrameStatistics], dict]]) -> None:
    """The pooled normal histograms and per-frame box plots of ``sets`` (label -> (statistics, summary))."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(16, 3.6), gridspec_kw={"width_ratios": [2.2, 1, 1, 1]})
    colours = ["tab:orange", "tab:green", "tab:blue"]
    for (label, (_, summary)), colour in zip(sets.items(), colours):
        edges = np.array(summary["up_angle_histogram"]["bin_edges_deg"])
        # Per degree, so that the half-width end bins (centred on 0 and 180 deg) are not drawn as dips.
        density = np.array(summary["up_angle_histogram"]["share"]) * 100 / np.diff(edges)
        axes[0].stairs(density, edges, label=label, color=colour, lw=1.6)
    axes[0].set(xlabel="angle between surface normal and up (deg)", ylabel="% of normals per degree", xticks=range(0, 181, 30),
                title="normal directions")
    axes[0].legend()
    for ax, name, title in ((axes[1], "depth_edge_density", "depth-edge density"),
                            (axes[2], "sift_keypoints", "SIFT keypoints / frame"),
                            (axes[3], "off_axis_normal_share", "normals off 0/90/180 deg")):
        ax.boxplot([[getattr(s, name) for s in stats] for stats, _ in sets.values()],
                   tick_labels=[label.split(" (")[0] for label in sets])
        ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def gallery_html(summaries: dict[str, dict], scenes: list[str]) -> str:
    head = "".join(f"<th>{html.escape(label)} mean</th><th>median</th>" for label in summaries)
    rows = "".join(f"<tr><td>{n}</td>" + "".join(f"<td>{s[n]['mean']:.4g}</td><td>{s[n]['median']:.4g}</td>"
                                                 for s in summaries.values()) + "</tr>" for n in SCALARS)
    return f"""<!doctype html><html><head><meta charset="utf-8"><title>Realism check</title>
<style>body{{font-family:sans-serif;max-width:1400px;margin:2em auto}}td,th{{padding:2px 10px;text-align:right}}
img{{max-width:100%}}</style></head><body>
<h1>Realism check: our Cycles frames beside 7-Scenes</h1>
<p>Written by <code>aclkit bench realism</code>; numbers in <code>benchmarks/results/realism.json</code>,
definitions in <code>eval/realism.py</code>. Each tile: colour, then depth (turbo, 0-{DEPTH_RANGE_M:g} m, black = invalid).</p>
<h2>Ours: {html.escape(", ".join(scenes))} (one row a scene)</h2><img src="ours.png">
<h2>7-Scenes redkitchen (real, Kinect v1; {REAL_SHOWN} of the {REAL_FRAMES} frames measured)</h2><img src="real.png">
<h2>Statistics</h2><img src="statistics.png">
<p><i>ours+sensor</i>: our frames with the recipe's optional sensor model on their depth
(<code>pipeline/sensor_model.py</code>: noise, disparity quantisation, holes at edges and grazing angles).</p>
<table><tr><th>statistic</th>{head}</tr>
{rows}</table></body></html>
"""


def write_pictures(ours_frames: list[dict], real_frames: list[dict],
                   sets: dict[str, tuple[list[FrameStatistics], dict]]) -> dict:
    from PIL import Image

    DOCS_DIR.mkdir(parents=True, exist_ok=True)
    REPORT_DIR.mkdir(parents=True, exist_ok=True)
    sheet = contact_sheet(ours_frames, FRAMES_PER_SCENE)
    shown = real_frames[:: max(1, len(real_frames) // REAL_SHOWN)][:REAL_SHOWN]
    for folder in (DOCS_DIR, REPORT_DIR):
        Image.fromarray(sheet).save(folder / "ours.png", optimize=True)
        plot_statistics(folder / "statistics.png", sets)
    Image.fromarray(contact_sheet(shown, FRAMES_PER_SCENE)).save(REPORT_DIR / "real.png", optimize=True)
    scenes = list(dict.fromkeys(f["scene"] for f in ours_frames))
    fileio.write_text(REPORT_DIR / "index.html", gallery_html({k: v[1] for k, v in sets.items()}, scenes))
    return {"docs": [str(p.relative_to(REPO_ROOT)) for p in sorted(DOCS_DIR.glob("*.png"))],
            "gallery": str((REPORT_DIR / "index.html").relative_to(REPO_ROOT)),
            "real_frames_shown": [f["name"] for f in shown]}


def run() -> dict:
    with tempfile.TemporaryDirectory(prefix="bench-realism-") as tmp:
        ours_frames, timing = render_ours(Path(tmp))
    real_frames = read_real()
    t0 = time.perf_counter()
    ours = measure(ours_frames)
    real = measure(real_frames)
    seconds_per_frame = (time.perf_counter() - t0) / (len(ours) + len(real))
    sensor = measure(with_sensor(ours_frames))
    s_ours, s_sensor, s_real = summarise(ours), summarise(sensor), summarise(real)
    pictures = write_pictures(ours_frames, real_frames, {"ours (Cycles)": (ours, s_ours),
                                                         "ours+sensor (noise, holes)": (sensor, s_sensor),
                                                         "7-Scenes (Kinect)": (real, s_real)})
    metrics = {}
    for name in SCALARS:
        unit = "keypoints" if name == "sift_keypoints" else "normals" if name == "normals_measured" else \
            "grey levels" if name.startswith(("luminance", "gradient")) else "fraction"
        for tag, summary in (("ours", s_ours), ("ours_sensor", s_sensor), ("7scenes", s_real)):
            for stat in ("mean", "median"):
                metrics[f"{tag}_{name}_{stat}"] = {"value": round(summary[name][stat], 4), "unit": unit}
    metrics["analysis_seconds_per_frame"] = {"value": round(seconds_per_frame, 3), "unit": "s"}
    metrics["render_seconds_per_scene_mean"] = {"value": round(float(np.mean(timing["render_s"])), 1), "unit": "s"}
    return {
        "name": "realism",
        "metrics": metrics,
        "sets": {"ours": s_ours, "ours_sensor": s_sensor, "7scenes": s_real},
        "frames": {"ours": [dict(scene=f["scene"], frame=f["name"], **_scalars(s)) for f, s in zip(ours_frames, ours)],
                   "ours_sensor": [dict(scene=f["scene"], frame=f["name"], **_scalars(s))
                                   for f, s in zip(ours_frames, sensor)],
                   "7scenes": [dict(frame=f["name"], **_scalars(s)) for f, s in zip(real_frames, real)]},
        "pictures": pictures,
        "settings": {"recipe": RECIPE, "seed": SEED, "scenes": list(dict.fromkeys(f["scene"] for f in ours_frames)),
                     "frames_per_scene": FRAMES_PER_SCENE, "real": str(REAL), "real_frames": REAL_FRAMES,
                     "sensor_model": dataclasses.asdict(SensorParams()),
                     "real_withheld_excluded": [list(w) for w in WITHHELD],
                     "ours_camera": {"width": ours_frames[0]["intr"].width, "height": ours_frames[0]["intr"].height,
                                     "fx": ours_frames[0]["intr"].fx},
                     "real_camera": {"width": real_frames[0]["intr"].width, "height": real_frames[0]["intr"].height,
                                     "fx": real_frames[0]["intr"].fx},
                     "definitions": {"edge_relative_jump": realism.EDGE_RELATIVE_JUMP,
                                     "normal_window_px": realism.NORMAL_WINDOW,
                                     "normal_stride_px": realism.NORMAL_STRIDE,
                                     "angle_bin_deg": realism.ANGLE_BIN_DEG,
                                     "axis_angles_deg": list(realism.AXIS_ANGLES_DEG),
                                     "axis_tolerance_deg": realism.AXIS_TOLERANCE_DEG,
                                     "sift_max_features": realism.SIFT_MAX_FEATURES},
                     "timing_s": {k: [round(v, 1) for v in vs] for k, vs in timing.items()}},
    }


def _scalars(s: FrameStatistics) -> dict:
    return {n: (round(float(getattr(s, n)), 5) if np.isfinite(getattr(s, n)) else None) for n in SCALARS}


if __name__ == "__main__":
    import json

    print(json.dumps(run()["metrics"], indent=2))
