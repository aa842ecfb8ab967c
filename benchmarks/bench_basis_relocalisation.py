"""Does the fast basis-stream render setting cost relocalisation accuracy? 2 spp against a 64-spp reference.

Issue #4 asks for a render setting that loses nothing that matters; for this
toolkit that is relocalisation accuracy. ``bench_basis_render`` shows the
chosen setting (2 spp, adaptive sampling, OpenImageDenoise with albedo/normal
guides, FAST prefilter) keeps only ~73% of the SIFT matches a 64-spp render
repeats, so this benchmark measures the accuracy directly.

Scene: ``data/mini/scenes/mini-train-00`` (its ``scene.blend`` and basis scan
poses; worked on in a copy, ``data/`` is never written). Frames are rendered
at 640x480 (focal 480 px, the scene's field of view), the size the issue's
3 s per frame target is about, by ``pipeline.render_basis`` itself (one scan
plan per stream, the recipe's render section changed only in the setting):

* the scene's 16 basis keyframe poses, at each setting -> one relocaliser per
  setting, adapted by the same code and seeds as the dataset's relocaliser stage
  (``policy.relocaliser.tool.stage_relocaliser``: shipped forest, default config);
* N_QUERIES query poses, uniform over the traversable map's free cells (jittered
  within the cell, as ``policy.agent.env`` draws starts), uniform heading, the agent's
  level camera at 1 m -> rendered at each setting.

Every relocaliser localises every query set: the 2x2 {R_chosen, R_64} x
{Q_chosen, Q_64} of the fraction within 5 cm / 5 deg (``aclkit.conventions.
pose_error`` against the true pose) and the median errors. Noise: the
relocaliser is adapted and queried with several seeds (adaptation samples
pixels and RANSAC draws hypotheses), and a paired bootstrap over query poses
(resampling poses, averaging the seeds) gives a 95% interval for each accuracy
difference from the 64-spp cell. The chosen setting loses nothing when that
interval contains 0 and is narrow; a difference whose interval excludes 0 is
reported as such.

A further candidate (``CANDIDATES``: 4 spp) is rendered and scored when the
chosen setting comes out measurably worse, or when asked (``--candidates``);
the recipe default is not changed here, only reported on.

The scene's own basis stream and relocaliser are 320x240 (the ``mini``
recipe), so R_chosen is not the shipped model but the same stage code and
seed run on the 640x480 render of the same poses.

Renders are the slow part (~53 s per 64-spp frame on 2 idle cores) and are
kept in ``build/bench_basis_relocalisation/`` (``ACLKIT_BENCH_WORK`` overrides):
frames already written are reused, so an interrupted run resumes. Render them
ahead with ``python benchmarks/bench_basis_relocalisation.py --render-only``.
Seconds per frame are those of this work folder's renders (same machine, same
session; the ratio matters more than the absolute value on a shared machine).
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from aclkit import fileio
from aclkit.conventions import PlanarPose, pose_error, world_from_cam_planar
from aclkit.recipe import REPO_ROOT, load_recipe, to_dict
from aclkit.scene_format import SceneLayout, list_frames, read_frame, read_intrinsics, read_traversable_map

SCENE = REPO_ROOT / "data" / "mini" / "scenes" / "mini-train-00"
RECIPE = "mini"  # the scene's recipe; only the render size and setting are changed
WIDTH, HEIGHT, FOCAL = 640, 480, 480.0
# Poses are drawn in sequence, so a shorter run (--queries) scores the first poses of this draw.
N_QUERIES = 32
QUERY_SEED = 4  # issue #4
# Adaptation seeds: the dataset stage's [scene seed, 5] and nine more. A query's success flips between
# seeds (3 seeds: each cell's accuracy ranged over ~8 points), and localising is cheap (~5 s per 32 queries).
ADAPT_STREAMS = tuple(5 + 100 * k for k in range(10))
QUERY_RNG_SEED = 0  # relocalise_tool's default seed for RANSAC at query time (offset by the adapt stream)
SUCCESS_CM, SUCCESS_DEG = 5.0, 5.0
BOOTSTRAP = 10000

# Render settings: overrides of the recipe's render section. "chosen" is the recipe as it is.
SETTINGS = {
    "chosen": {},
    "ref64": {"samples": 64, "denoise_prefilter": "ACCURATE"},  # as bench_basis_render's reference
}
CANDIDATES = {
    "4spp": {"samples": 4},  # the next step up, same FAST prefilter
}
REFERENCE = "ref64"


def work_dir() -> Path:
    return Path(os.environ.get("ACLKIT_BENCH_WORK", REPO_ROOT / "build" / "bench_basis_relocalisation"))


def query_poses(tmap, n: int, seed: int) -> list[np.ndarray]:
    """``n`` level camera poses at 1 m: a uniform free cell, jittered within it, uniform heading.

    The same draw as ``policy.agent.env``'s random starts (there from the env's rng).
    """
    rng = np.random.default_rng(seed)
    rows, cols = np.nonzero(tmap.free)
    free_xy = tmap.cell_to_world(np.stack([rows, cols], 1))
    poses = []
    while len(poses) < n:
        xy = free_xy[int(rng.integers(len(free_xy)))] + (rng.random(2) - 0.5) * tmap.resolution
        yaw = float(rng.uniform(0.0, 2.0 * math.pi))
        if tmap.is_free(xy[None])[0]:
            poses.append(world_from_cam_planar(PlanarPose(float(xy[0]), float(xy[1]), yaw)))
    return poses


def _intrinsics(width: int, height: int, focal: float) -> dict:
    return {"width": width, "height": height, "fx": focal, "fy": focal, "cx": width / 2.0, "cy": height / 2.0}


def render_setting(tag: str, overrides: dict, streams: dict[str, list[np.ndarray]], work: Path,
                   size: tuple[int, int, float]) -> dict[str, dict]:
    """Render each stream (name -> poses) of one setting with ``pipeline.render_basis``; resumes.

    A scene folder per setting holds ``scene.blend`` and one stream per pose
    list; the scan plan is rewritten before each stream's render. Returns per
    stream the seconds per frame of the frames rendered by this work folder
    (``timing.json``: every call that rendered, with its frame count and median).
    """
    width, height, focal = size
    scene = work / tag
    layout = SceneLayout(scene)
    if not layout.blend.is_file():
        scene.mkdir(parents=True, exist_ok=True)
        shutil.copy2(SceneLayout(SCENE).blend, layout.blend)
    recipe = to_dict(load_recipe(RECIPE))
    recipe["render"].update(width=width, height=height, focal_px=focal, **overrides)
    recipe_path = scene / "recipe.yaml"
    fileio.write_yaml(recipe_path, recipe)
    # Frames are reused on a rerun, so they must have been rendered for this very request: the same
    # render settings, and per stream the same poses (a longer or shorter draw shares its first poses).
    request = {"render": recipe["render"], "poses": {k: [p.tolist() for p in v] for k, v in streams.items()}}
    request_path = scene / "request.json"
    if request_path.is_file():
        old = fileio.read_json(request_path)
        same = old["render"] == request["render"] and old["poses"].keys() == request["poses"].keys() and all(
            old["poses"][k][:len(v)] == v[:len(old["poses"][k])] for k, v in request["poses"].items())
        if not same:
            raise RuntimeError(f"{scene} holds renders of other settings or poses: delete it to render afresh")
        request["poses"] = {k: max(v, old["poses"][k], key=len) for k, v in request["poses"].items()}
    fileio.write_json(request_path, request)
    timing_path = scene / "timing.json"
    timing = fileio.read_json(timing_path) if timing_path.is_file() else {}
    for stream, poses in streams.items():
        plan = {"stream": stream, "sparse_stream": None, "seed": 0,
                "intrinsics": _intrinsics(width, height, focal),
                "keyframes": [{"name": f"frame-{i:06d}", "world_from_cam": p.tolist()} for i, p in enumerate(poses)]}
        layout.scan_plan.parent.mkdir(parents=True, exist_ok=True)
        fileio.write_json(layout.scan_plan, plan)
        if layout.stream(stream).is_dir() and len(list_frames(layout.stream(stream))) >= len(poses):
            continue  # all written (render_basis would skip them too, but only after loading the .blend)
        start = time.perf_counter()
        proc = subprocess.run([sys.executable, "-m", "pipeline.render_basis", "--scene", str(scene),
                               "--recipe", str(recipe_path)], capture_output=True, text=True, cwd=REPO_ROOT)
        written = len(list_frames(layout.stream(stream)))
        if written < len(poses):
            raise RuntimeError(f"{tag}/{stream}: {written}/{len(poses)} frames after render_basis "
                               f"(rc {proc.returncode}): {proc.stderr[-2000:]}")
        line = [ln for ln in proc.stdout.splitlines() if ln.startswith("rendered ")][-1]
        rendered = int(line.split()[1])
        if rendered and "s per frame" in line:
            median = float(line.split(", ")[-1].split(" s per frame")[0])
            timing.setdefault(stream, []).append({"frames": rendered, "median_s": median,
                                                  "wall_s": round(time.perf_counter() - start, 1),
                                                  "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())})
            fileio.write_json(timing_path, timing)
        print(f"  {tag}/{stream}: {line}", flush=True)
    return timing


def render_all(tags: list[str], work: Path, n_queries: int, size: tuple[int, int, float],
               n_keys: int | None = None) -> dict[str, dict]:
    """Keyframes then queries of every setting in ``tags`` (order kept: the reference's keys before its queries)."""
    plan = fileio.read_json(SceneLayout(SCENE).scan_plan)
    keys = [np.asarray(k["world_from_cam"], np.float64) for k in plan["keyframes"]][:n_keys]
    queries = query_poses(read_traversable_map(SceneLayout(SCENE).traversable_map), n_queries, QUERY_SEED)
    overrides = SETTINGS | CANDIDATES
    return {tag: render_setting(tag, overrides[tag], {"keys": keys, "queries": queries}, work, size)
            for tag in tags}


def seconds_per_frame(timing: dict) -> float | None:
    """Frame-weighted mean of the per-call medians of all streams (None: nothing rendered here)."""
    calls = [c for stream in timing.values() for c in stream]
    n = sum(c["frames"] for c in calls)
    return sum(c["frames"] * c["median_s"] for c in calls) / n if n else None


def cell_pairs(tags: list[str]) -> list[tuple[str, str]]:
    """(relocaliser, query) settings to score: the reference's cell, and per other setting its own cell
    and both mixed cells with the reference (a basis stream and a query can differ in setting)."""
    pairs = [(REFERENCE, REFERENCE)]
    for t in tags:
        if t != REFERENCE:
            pairs += [(t, t), (t, REFERENCE), (REFERENCE, t)]
    return pairs


def read_frames(stream: Path, n: int | None) -> tuple:
    """The stream's first ``n`` frames (all: None); a work folder may hold more than this run asks for."""
    intr = read_intrinsics(stream / "intrinsics.yaml")
    names = list_frames(stream)[:n]
    if n is not None and len(names) < n:
        raise RuntimeError(f"{stream}: {len(names)} frames, {n} needed")
    return intr, [read_frame(stream, name, intr) for name in names]


def localise_all(work: Path, pairs: list[tuple[str, str]], scene_seed: int, n_queries: int,
                 n_keys: int | None) -> dict:
    """errors[(r, q)] = one (rot deg, trans cm) pair of arrays over queries per adaptation seed."""
    from policy.relocaliser.forest import DEFAULT_FOREST, Forest
    from policy.relocaliser.relocaliser import Relocaliser

    forest = Forest.load(DEFAULT_FOREST)
    queries = {q: read_frames(SceneLayout(work / q).stream("queries"), n_queries) for q in {q for _, q in pairs}}
    errors: dict = {pair: [] for pair in pairs}
    for r in dict.fromkeys(r for r, _ in pairs):
        intr, keys = read_frames(SceneLayout(work / r).stream("keys"), n_keys)
        for stream_id in ADAPT_STREAMS:
            reloc = Relocaliser(forest)
            # The dataset stage's seeding (stage_relocaliser): default_rng([scene seed, 5]).
            if reloc.adapt(keys, intr, np.random.default_rng([scene_seed, stream_id])) == 0:
                raise RuntimeError(f"{r}: no usable keyframe")
            for q in [q for rr, q in pairs if rr == r]:
                q_intr, frames = queries[q]
                rng = np.random.default_rng([QUERY_RNG_SEED, stream_id])
                rot, trans = [], []
                for f in frames:
                    hyps = reloc.localise(f.color, f.depth, q_intr, rng)
                    est = hyps[0].world_from_cam if hyps else np.full((4, 4), np.nan)  # no estimate: inf error
                    e = pose_error(est, f.world_from_cam)
                    rot.append(e[0])
                    trans.append(e[1])
                errors[(r, q)].append((np.array(rot), np.array(trans)))
                print(f"  R_{r} x Q_{q} adapt seed {stream_id}: {_success(errors[(r, q)][-1]).mean():.3f} "
                      f"within {SUCCESS_CM:g} cm / {SUCCESS_DEG:g} deg", flush=True)
    return errors


def _finite(x: float) -> float | None:
    """JSON has no infinity: a median error that is a failure (no estimate) is written as null."""
    return round(x, 2) if math.isfinite(x) else None


def _success(e) -> np.ndarray:
    rot, trans = e
    return ((rot < SUCCESS_DEG) & (trans < SUCCESS_CM)).astype(np.float64)


def paired_bootstrap(a: np.ndarray, b: np.ndarray, n: int, seed: int = 0) -> tuple[float, float]:
    """95% interval of mean(a - b) resampling query poses (a, b: per-query success, seed-averaged)."""
    rng = np.random.default_rng(seed)
    d = a - b
    idx = rng.integers(0, len(d), (n, len(d)))
    means = d[idx].mean(axis=1)
    return float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def evaluate(tags: list[str], work: Path, n_queries: int, size: tuple[int, int, float], n_keys: int | None,
             errors: dict) -> dict:
    """Render (resuming) and score ``tags``; ``errors`` caches the localisation of cells already scored."""
    timing = render_all(tags, work, n_queries, size, n_keys)
    scene_seed = int(fileio.read_yaml(SCENE / "scene.yaml")["seed"])
    pairs = cell_pairs(tags)
    errors.update(localise_all(work, [p for p in pairs if p not in errors], scene_seed, n_queries, n_keys))
    ref = (REFERENCE, REFERENCE)

    metrics: dict = {}
    cells: dict = {}
    # Per query pose: success averaged over the adaptation seeds (the bootstrap resamples poses).
    success = {pair: np.mean([_success(e) for e in errors[pair]], axis=0) for pair in pairs}
    for (r, q) in pairs:
        runs = errors[(r, q)]
        acc = [float(_success(e).mean()) for e in runs]
        med_cm = float(np.median(np.concatenate([e[1] for e in runs])))
        med_deg = float(np.median(np.concatenate([e[0] for e in runs])))
        key = f"R_{r}_Q_{q}"
        cells[key] = {"queries": len(runs[0][0]), "adapt_seeds": len(runs),
                      "accuracy_per_seed": [round(a, 4) for a in acc],
                      "localised_per_seed": [int(_success(e).sum()) for e in runs],
                      "median_error_cm": _finite(med_cm), "median_error_deg": _finite(med_deg),
                      "per_query_success_mean_over_seeds": [round(float(v), 2) for v in success[(r, q)]]}
        metrics[f"accuracy_{key}"] = {"value": round(100 * float(np.mean(acc)), 1), "unit": "%"}
        metrics[f"median_error_cm_{key}"] = {"value": _finite(med_cm), "unit": "cm"}
        metrics[f"median_error_deg_{key}"] = {"value": _finite(med_deg), "unit": "deg"}
    comparisons = {}
    for pair in pairs[1:]:
        diff = float(success[pair].mean() - success[ref].mean())
        lo, hi = paired_bootstrap(success[pair], success[ref], BOOTSTRAP)
        # Queries where the two cells disagree (seed-averaged): a zero-width interval from 32 ties
        # says little on its own, so the count is reported with it.
        discordant = int(np.sum(success[pair] != success[ref]))
        comparisons[f"R_{pair[0]}_Q_{pair[1]}_minus_R_{ref[0]}_Q_{ref[1]}"] = {
            "tags": list(pair), "difference_points": round(100 * diff, 1),
            "ci95_points": [round(100 * lo, 1), round(100 * hi, 1)], "excludes_zero": bool(lo > 0 or hi < 0),
            "discordant_queries": discordant}
    for name, c in comparisons.items():
        metrics[f"accuracy_diff_{name}"] = {"value": c["difference_points"], "unit": "points"}
    # Run-to-run noise of one cell: the range of its accuracy over the adaptation seeds.
    spread = [max(c["accuracy_per_seed"]) - min(c["accuracy_per_seed"]) for c in cells.values()]
    metrics["adapt_seed_accuracy_range_mean"] = {"value": round(100 * float(np.mean(spread)), 1), "unit": "points"}
    for tag in tags:
        s = seconds_per_frame(timing[tag])
        if s is not None:
            metrics[f"seconds_per_frame_{tag}"] = {"value": round(s, 2), "unit": "s"}
            if tag != REFERENCE and seconds_per_frame(timing[REFERENCE]):
                metrics[f"speedup_{tag}_vs_{REFERENCE}"] = {
                    "value": round(seconds_per_frame(timing[REFERENCE]) / s, 2), "unit": "x"}

    def verdict(tag: str) -> str:
        # The setting is used for basis streams (R) and could be for queries (Q): every cell it is in counts.
        own = {n: c for n, c in comparisons.items() if tag in c["tags"]}
        worse = [n for n, c in own.items() if c["excludes_zero"] and c["difference_points"] < 0]
        worst_lo = min(c["ci95_points"][0] for c in own.values())
        if worse:
            return f"measurably worse than the 64-spp reference: {worse}"
        return (f"no measurable difference from the 64-spp reference: every 95% interval of the accuracy "
                f"difference contains 0; the largest loss the intervals allow is {max(0.0, -worst_lo):.1f} points "
                f"({len(success[ref])} query poses)")

    return {
        "name": "basis_relocalisation",
        "metrics": metrics,
        "conclusion": {tag: verdict(tag) for tag in tags if tag != REFERENCE},
        "comparisons": comparisons,
        "cells": cells,
        "timing": {t: timing[t] for t in tags},
        "settings": {
            "scene": SCENE.name, "recipe": RECIPE, "width": size[0], "height": size[1], "focal_px": size[2],
            "render": {t: fileio.read_json(work / t / "request.json")["render"] for t in tags},
            "keyframes": len(list_frames(SceneLayout(work / REFERENCE).stream("keys"))[:n_keys]), "queries": n_queries,
            "query_poses": "uniform free traversable cell, jittered in the cell, uniform yaw, level camera at 1 m",
            "query_seed": QUERY_SEED, "adapt_seeds": [[scene_seed, s] for s in ADAPT_STREAMS],
            "query_rng_seeds": [[QUERY_RNG_SEED, s] for s in ADAPT_STREAMS],
            "success": f"< {SUCCESS_CM} cm and < {SUCCESS_DEG} deg (no estimate: failure)",
            "noise": "paired bootstrap over query poses (per-query success averaged over the adaptation seeds), "
                     f"{BOOTSTRAP} resamples, 95% percentile interval",
            "forest": "the shipped forest, default RelocaliserConfig",
        },
    }


def run(n_queries: int = N_QUERIES, size: tuple[int, int, float] = (WIDTH, HEIGHT, FOCAL),
        candidates: list[str] | None = None, n_keys: int | None = None) -> dict:
    """The 2x2 of the chosen setting and the reference; the candidates too when asked for, or when the
    chosen setting comes out measurably worse (the recipe default is left as it is either way)."""
    work, errors = work_dir(), {}
    tags = list(SETTINGS) + list(candidates or [])
    result = evaluate(tags, work, n_queries, size, n_keys, errors)
    if candidates is None and result["conclusion"]["chosen"].startswith("measurably worse"):
        print("  the chosen setting is measurably worse: scoring the candidates", sorted(CANDIDATES), flush=True)
        result = evaluate(tags + list(CANDIDATES), work, n_queries, size, n_keys, errors)
    return result


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--render-only", action="store_true", help="render (resuming) and stop")
    p.add_argument("--candidates", nargs="*", default=None, choices=sorted(CANDIDATES),
                   help="also score these (default: only when the chosen setting is measurably worse)")
    p.add_argument("--queries", type=int, default=N_QUERIES)
    p.add_argument("--keys", type=int, default=None, help="first N keyframes only (testing)")
    p.add_argument("--size", type=float, nargs=3, default=None, metavar=("W", "H", "F"), help="testing")
    p.add_argument("--out", default=None, help="write the result JSON here (default: print)")
    a = p.parse_args(argv)
    size = (int(a.size[0]), int(a.size[1]), a.size[2]) if a.size else (WIDTH, HEIGHT, FOCAL)
    tags = list(SETTINGS) + (a.candidates or [])
    if a.render_only:
        render_all(tags, work_dir(), a.queries, size, a.keys)
        return 0
    result = run(a.queries, size, a.candidates, a.keys)
    if a.out:
        fileio.write_json(Path(a.out), result)
    else:
        import json

        print(json.dumps({k: result[k] for k in ("metrics", "conclusion", "comparisons")}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
