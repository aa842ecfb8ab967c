"""Cycles basis-stream rendering: seconds per 640x480 frame, and what the fast setting loses.

One `mini` scene is built, its scan planned, and the first keyframes rendered
three times in Blender: at the recipe's setting (2 spp, adaptive sampling,
OpenImageDenoise with albedo/normal guides and the FAST prefilter) and twice
at a 64-spp reference (ACCURATE prefilter) with different sampling seeds. SIFT features (pycolmap) of each frame are matched against
the reference; the two references against each other give the noise floor.
The chosen setting loses nothing that matters when its repeatable matches
and PSNR sit at that floor. Target: <= 3 s per frame.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from aclkit import fileio
from aclkit.recipe import load_recipe, scene_specs, to_dict
from aclkit.scene_format import SceneLayout, read_stream

N_FRAMES = 4
WIDTH, HEIGHT, FOCAL = 640, 480, 480.0


def _sift(gray: np.ndarray):
    import pycolmap

    options = pycolmap.FeatureExtractionOptions()
    options.sift.max_num_features = 4000
    keypoints, descriptors = pycolmap.Sift(options, pycolmap.Device.cpu).extract(np.ascontiguousarray(gray))
    return keypoints[:, :2], descriptors.astype(np.float32)


def repeatable_matches(a: np.ndarray, b: np.ndarray, pixel_tol: float = 2.0) -> int:
    """Mutual-nearest-neighbour SIFT matches (ratio 0.8) whose keypoints coincide within ``pixel_tol``.

    The two images show the same pose, so a correct match sits at the same pixel.
    """
    ka, da = _sift(a)
    kb, db = _sift(b)
    if len(ka) < 2 or len(kb) < 2:
        return 0
    sim = da @ db.T
    best = np.argsort(-sim, axis=1)[:, :2]
    ab = best[:, 0]
    ba = np.argmax(sim, axis=0)
    # Descriptors are L2-normalised: distance^2 = 2 - 2 sim.
    d1 = np.sqrt(np.maximum(2 - 2 * sim[np.arange(len(da)), best[:, 0]], 0))
    d2 = np.sqrt(np.maximum(2 - 2 * sim[np.arange(len(da)), best[:, 1]], 0))
    ok = (ba[ab] == np.arange(len(da))) & (d1 < 0.8 * d2)
    ok &= np.linalg.norm(ka - kb[ab], axis=1) < pixel_tol
    return int(ok.sum())


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float(10 * np.log10(255.0 ** 2 / max(mse, 1e-12)))


def _render(scene: Path, recipe_dict: dict, work: Path, tag: str) -> tuple[list, list[float]]:
    target = work / tag
    shutil.copytree(scene, target, ignore=shutil.ignore_patterns("seq-*"))
    recipe_path = work / f"{tag}.yaml"
    fileio.write_yaml(recipe_path, recipe_dict)
    proc = subprocess.run([sys.executable, "-m", "pipeline.render_basis", "--scene", str(target),
                           "--recipe", str(recipe_path)], capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(proc.stderr[-2000:])
    plan = fileio.read_json(SceneLayout(target).scan_plan)
    _, frames = read_stream(SceneLayout(target).stream(plan["stream"]))
    line = [l for l in proc.stdout.splitlines() if "s per frame" in l][-1]
    seconds = float(line.split(", ")[-1].split(" s per frame")[0])
    return frames, [seconds]


def run() -> dict:
    recipe = load_recipe("mini")
    recipe.render.width, recipe.render.height, recipe.render.focal_px = WIDTH, HEIGHT, FOCAL
    spec = scene_specs(recipe)[0]
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        scene = work / "scene"
        base = to_dict(recipe)
        fileio.write_yaml(work / "recipe.yaml", base)
        subprocess.run([sys.executable, "-m", "pipeline.build_scene", "--recipe", str(work / "recipe.yaml"),
                        "--scene-id", spec.scene_id, "--split", spec.split, "--seed", str(spec.seed),
                        "--out", str(scene)], check=True, capture_output=True)
        from pipeline.basis_scan import plan_basis_scan

        plan = plan_basis_scan(scene, recipe, spec.seed)
        plan["keyframes"] = plan["keyframes"][:N_FRAMES]
        plan["sparse_stream"] = None
        fileio.write_json(SceneLayout(scene).scan_plan, plan)

        fast, t_fast = _render(scene, base, work, "fast")
        ref_settings = dict(base, render=dict(base["render"], samples=64, denoise_prefilter="ACCURATE"))
        ref_a, t_ref = _render(scene, ref_settings, work, "ref-a")
        ref_b, _ = _render(scene, dict(ref_settings, render=dict(ref_settings["render"], seed=1)), work, "ref-b")

    gray = lambda f: (f.color.astype(np.float64) @ [0.299, 0.587, 0.114]).astype(np.uint8)  # noqa: E731
    m_fast = [repeatable_matches(gray(r), gray(f)) for r, f in zip(ref_a, fast)]
    m_floor = [repeatable_matches(gray(r), gray(f)) for r, f in zip(ref_a, ref_b)]
    p_fast = [psnr(r.color, f.color) for r, f in zip(ref_a, fast)]
    p_floor = [psnr(r.color, f.color) for r, f in zip(ref_a, ref_b)]
    depth_err = [float(np.median(np.abs(r.depth - f.depth)[(r.depth > 0) & (f.depth > 0)])) for r, f in zip(ref_a, fast)]
    r = recipe.render
    return {
        "name": "basis_render",
        "metrics": {
            "seconds_per_frame_chosen": {"value": round(t_fast[0], 2), "unit": "s"},
            "seconds_per_frame_64spp": {"value": round(t_ref[0], 2), "unit": "s"},
            "speedup_vs_64spp": {"value": round(t_ref[0] / t_fast[0], 2), "unit": "x"},
            "repeatable_sift_matches_chosen_vs_ref": {"value": round(float(np.mean(m_fast)), 1), "unit": "matches"},
            "repeatable_sift_matches_ref_vs_ref": {"value": round(float(np.mean(m_floor)), 1), "unit": "matches"},
            "match_ratio_chosen_over_floor": {"value": round(float(np.mean(m_fast) / max(np.mean(m_floor), 1e-9)), 3),
                                              "unit": "x"},
            "psnr_chosen_vs_ref_db": {"value": round(float(np.mean(p_fast)), 2), "unit": "dB"},
            "psnr_ref_vs_ref_db": {"value": round(float(np.mean(p_floor)), 2), "unit": "dB"},
            "depth_median_abs_diff_m": {"value": round(float(np.median(depth_err)), 6), "unit": "m"},
        },
        "settings": {"width": r.width, "height": r.height, "samples": r.samples, "reference_samples": 64,
                     "denoise_prefilter": r.denoise_prefilter, "reference_prefilter": "ACCURATE",
                     "adaptive_threshold": r.adaptive_threshold, "denoise": r.denoise, "frames": N_FRAMES,
                     "scene": spec.scene_id},
    }
