"""Does the stop rule tell the truth? The paper's Figure 4 and "Analysis of camera uncertainty".

For random samples in the test scenes of one or more datasets, compare the
camera uncertainty U_cu (``policy.camera_uncertainty.icp``) with the true error
of the pose estimate it judges, and measure the stop rule's precision: of the
samples where U_cu says "within 5 cm / 5 deg", the share truly within (the
paper: 94.14%, 2362 of 2509, over 4500 samples; and 83.57% for the coarse
20 / 20 variant), plus its recall.

How a sample is drawn (scene s, index i, all randomness from
``default_rng([seed, crc32(s), i])``):

* the true pose: a uniformly random point of a free cell of the scene's
  traversable map, uniform heading, camera 1 m up and level (the agent's
  poses); the observed RGB-D frame is the fast renderer's view of the scene
  mesh there;
* the estimate, by the sample's kind (even i: "relocaliser", odd i:
  "perturbed"):
  - relocaliser: the relocaliser's top hypothesis for the observed frame
    (``FAST_QUERY``, the environment's setting) - the estimates the stop
    rule really judges; no hypothesis = no estimate (U_cu = ICP_FAILED);
  - perturbed: the true pose moved by a random rotation (uniform axis, angle
    uniform in [0, M] deg) and translation (uniform direction, length uniform
    in [0, M] cm), M = 10 for half of them and 40 for the other half. The
    relocaliser's errors are mostly tiny or huge; these fill in the range
    around both decision boundaries (5 and 20), where the rule is tested.
* U_cu: ``CameraUncertaintyEstimator`` (the scene model rendered at the
  estimate) with ``DEFAULT_ICP``, and the registration's reference and source
  overlaps; every ``--paper-every``-th sample also with ``PAPER_ICP``, to
  compare verdicts on the same inputs.
* the stop rules' extra evidence, for every sample whose U_cu is below
  ``EXTRA_BELOW`` (20, whatever its overlaps): U_cu again with ``REFINE_ICP``
  and the ICP check of every other relocaliser hypothesis of the frame (for
  the perturbed kind, whose estimate is not the relocaliser's, the frame is
  localised for this and all its hypotheses are rivals).

What the rows are scored by, and the honesty protocol (rules tuned on the
train split, reported on the test split): ``policy.camera_uncertainty.analysis_stats``.

Outputs in ``--out``: ``rows/<scene>/chunk-XXXXX.json`` (per-sample rows,
written atomically per chunk; a rerun computes only missing ones),
``stop_rule.json`` (the numbers: precision and recall at 5/5 and 20/20,
overall, per kind and per scene, for the paper's rule, with the
reference-overlap check at each of ``OVERLAP_GATES``, and for the named rules
under ``rules``; what the extra evidence costs; the paper-config
comparison), ``stop_rule_histogram.png`` (true error against U_cu: rotation,
translation, and their maximum, whose "< 5" is the stop rule).

    python -m policy.camera_uncertainty.analysis --data data/acl-synthetic --split train --grid --samples 3000 --out OUT1
    python -m policy.camera_uncertainty.analysis --data data/acl-synthetic --samples 4500 --paper-every 10 --out OUT2
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import multiprocessing
import time
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from aclkit import fileio
from aclkit.conventions import Intrinsics, PlanarPose, pose_error, world_from_cam_planar
from aclkit.fileio import FormatError
from aclkit.recipe import SPLITS
from aclkit.scene_format import SceneLayout, read_intrinsics, read_metadata, read_traversable_map
from policy.camera_uncertainty.analysis_stats import (KINDS, OVERLAP_GATES, THRESHOLDS, named_rules, pct,
                                                      plot_histograms, summarise)

log = logging.getLogger("aclkit.policy.stop_rule_analysis")

SMALL_PERTURBATION = 10.0  # M for half of the perturbed samples (cm and degrees)
LARGE_PERTURBATION = 40.0  # M for the other half
ROW_FIELDS = ("index", "kind", "x", "y", "yaw", "true_deg", "true_cm", "cu_deg", "cu_cm", "converged", "overlap",
              "source_overlap", "ms", "n_hypotheses", "refined_deg", "refined_cm", "refined_converged", "refine_ms",
              "rivals", "rivals_ms", "paper_deg", "paper_cm", "paper_converged", "paper_overlap", "paper_ms")
# A rival: another relocaliser hypothesis of the frame, checked by ICP (policy.camera_uncertainty.stop_rules.RivalEvidence)
RIVAL_FIELDS = ("hypothesis", "deg", "cm", "converged", "overlap", "separation_deg", "separation_cm")
ROW_VERSION = 3  # bump when what a row holds or how it is drawn changes: old caches are then refused
# The extra evidence (refined U_cu, rivals) is measured for every sample whose U_cu is below this (the
# coarsest threshold), whatever the overlaps: every rule evaluated here can then be scored from the rows.
EXTRA_BELOW = 20.0  # = policy.camera_uncertainty.stop_rules.STOP_EVIDENCE_BELOW, >= max(THRESHOLDS) (_settings_key)


@dataclass(frozen=True)
class AnalysisSettings:
    """What every sample depends on; stored with the rows so a rerun never mixes settings."""

    seed: int = 0
    chunk: int = 50  # samples per cached file
    paper_every: int = 0  # also run PAPER_ICP on every n-th sample (0: never)


# ------------------------------------------------------------------ scenes


def test_scenes(datasets: Iterable[Path | str], split: str = "test") -> list[Path]:
    """Complete scenes of ``split`` (``manifest.json`` present) of the datasets, sorted by id.

    The thresholds of the stop rules are chosen on the "train" (or "val") split and reported on "test".

    A scene is also required to hold what the analysis reads: the scene model,
    the adapted relocaliser, the traversable map and the scan plan.
    """
    found = []
    for data in datasets:
        scenes_dir = Path(data) / "scenes"
        if not scenes_dir.is_dir():
            raise FormatError(scenes_dir, "dataset has no scenes/ folder")
        for root in sorted(p for p in scenes_dir.iterdir() if p.is_dir() and not p.name.startswith(".")):
            layout = SceneLayout(root)
            if not layout.manifest.is_file() or read_metadata(layout).split != split:
                continue
            missing = [p for p in (layout.scene_model / "mesh.ply", layout.relocaliser, layout.traversable_map,
                                   layout.scan_plan) if not p.is_file()]
            if missing:
                log.warning("%s: skipped, missing %s", root, ", ".join(str(m.relative_to(root)) for m in missing))
                continue
            found.append(root)
    return sorted(found, key=lambda p: p.name)


def scene_intrinsics(layout: SceneLayout) -> Intrinsics:
    """Intrinsics of the scene's dense basis stream (those of its instant frames)."""
    plan = fileio.read_json(layout.scan_plan)
    if not isinstance(plan, dict) or "stream" not in plan:
        raise FormatError(layout.scan_plan, "missing field 'stream'")
    return read_intrinsics(layout.stream(plan["stream"]) / "intrinsics.yaml")


def allocate(n_samples: int, scenes: list[Path]) -> dict[str, int]:
    """Samples per scene: as even as possible, earlier scenes take the remainder."""
    if not scenes:
        return {}
    base, extra = divmod(n_samples, len(scenes))
    return {s.name: base + (1 if k < extra else 0) for k, s in enumerate(scenes)}


# ------------------------------------------------------------------ drawing samples


def sample_rng(seed: int, scene_id: str, index: int) -> np.random.Generator:
    return np.random.default_rng([seed, zlib.crc32(scene_id.encode()), index])


def sample_kind(index: int) -> str:
    return KINDS[index % 2]


def random_free_pose(free_xy: np.ndarray, resolution: float, rng: np.random.Generator) -> PlanarPose:
    """A uniform point of a uniformly chosen free cell (centres ``free_xy`` (N, 2)), uniform heading."""
    x, y = free_xy[rng.integers(len(free_xy))] + rng.uniform(-0.5, 0.5, 2) * resolution
    return PlanarPose(float(x), float(y), float(rng.uniform(0.0, 2.0 * math.pi)))


def random_rotation(angle_rad: float, rng: np.random.Generator) -> np.ndarray:
    """Rotation by ``angle_rad`` about a uniformly random axis (Rodrigues)."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + math.sin(angle_rad) * k + (1.0 - math.cos(angle_rad)) * (k @ k)


def perturb(world_from_cam: np.ndarray, max_magnitude: float, rng: np.random.Generator) -> np.ndarray:
    """The pose moved by a random rotation of [0, M] deg about its centre and a random [0, M] cm shift."""
    out = np.array(world_from_cam, dtype=np.float64)
    angle = math.radians(rng.uniform(0.0, max_magnitude))
    shift = rng.normal(size=3)
    shift *= rng.uniform(0.0, max_magnitude) / 100.0 / np.linalg.norm(shift)
    out[:3, :3] = random_rotation(angle, rng) @ out[:3, :3]
    out[:3, 3] += shift
    return out


# ------------------------------------------------------------------ one scene's worker state


class SceneSampler:
    """What a worker needs for one scene: renderer, relocaliser, estimators, free cells."""

    def __init__(self, root: Path, paper: bool, threads: int | None):
        from policy.camera_uncertainty.estimator import CameraUncertaintyEstimator
        from policy.camera_uncertainty.icp import DEFAULT_ICP, PAPER_ICP
        from policy.camera_uncertainty.stop_rules import AMBIGUITY_RULE, REFINE_ICP, StopRuleChecker
        from policy.relocaliser.relocaliser import FAST_QUERY, Relocaliser
        from policy.scene.renderer import scene_renderer

        layout = SceneLayout(root)
        self.scene_id = root.name
        self.intr = scene_intrinsics(layout)
        tmap = read_traversable_map(layout.traversable_map)
        cells = np.argwhere(tmap.free)
        if len(cells) == 0:
            raise FormatError(layout.traversable_map, "no free cell to place a camera on")
        self.free_xy, self.resolution = tmap.cell_to_world(cells), tmap.resolution
        self.renderer = scene_renderer(root, self.intr)
        self.reloc = Relocaliser.load(layout.relocaliser).with_query_settings(
            dataclasses.replace(FAST_QUERY, num_threads=threads))
        self.estimator = CameraUncertaintyEstimator(root, self.intr, DEFAULT_ICP)
        # Measures the extra evidence of candidates; which rule judges it is decided in the summary.
        self.checker = StopRuleChecker(AMBIGUITY_RULE, self.estimator,
                                       CameraUncertaintyEstimator(root, self.intr, REFINE_ICP))
        self.paper = CameraUncertaintyEstimator(root, self.intr, PAPER_ICP) if paper else None

    def sample(self, index: int, settings: AnalysisSettings) -> dict[str, Any]:
        rng = sample_rng(settings.seed, self.scene_id, index)
        kind = sample_kind(index)
        planar = random_free_pose(self.free_xy, self.resolution, rng)
        truth = world_from_cam_planar(planar)
        frame = self.renderer.render(truth)
        hyps = None
        if kind == "relocaliser":
            hyps = self.reloc.localise(frame.color, frame.depth, self.intr, rng)
            estimate = hyps[0].world_from_cam if hyps else None
        else:
            size = SMALL_PERTURBATION if (index // 2) % 2 == 0 else LARGE_PERTURBATION
            estimate = perturb(truth, size, rng)
        true_deg, true_cm = pose_error(estimate, truth) if estimate is not None else (math.inf, math.inf)
        t0 = time.perf_counter()
        reg = self.estimator.register(frame.color, frame.depth, estimate)
        ms = 1e3 * (time.perf_counter() - t0)
        cu = reg.uncertainty()  # the paper's rule; the overlap checks are applied in the summary
        row = {"index": index, "kind": kind, "x": planar.x, "y": planar.y, "yaw": planar.yaw,
               "true_deg": true_deg, "true_cm": true_cm, "cu_deg": cu.rotation_deg, "cu_cm": cu.translation_cm,
               "converged": cu.converged, "overlap": reg.reference_overlap, "source_overlap": reg.source_overlap,
               "ms": ms, "n_hypotheses": None if hyps is None else len(hyps),
               "refined_deg": None, "refined_cm": None, "refined_converged": None, "refine_ms": None,
               "rivals": None, "rivals_ms": None,
               "paper_deg": None, "paper_cm": None, "paper_converged": None, "paper_overlap": None, "paper_ms": None}
        if cu.confident(EXTRA_BELOW, EXTRA_BELOW):
            # A stop candidate for some rule: the refined U_cu and the checks of the other hypotheses. The
            # perturbed kind's estimate is not the relocaliser's: every hypothesis of the frame is a rival.
            if hyps is None:
                hyps = self.reloc.localise(frame.color, frame.depth, self.intr, rng)
                row["n_hypotheses"] = len(hyps)
                alternatives = [h.world_from_cam for h in hyps]
                first = 0
            else:
                alternatives = [h.world_from_cam for h in hyps[1:]]
                first = 1
            t0 = time.perf_counter()
            refined, _ = self.checker.extra(frame.color, frame.depth, estimate, reg, [], rivals=False)
            t1 = time.perf_counter()
            _, rivals = self.checker.extra(frame.color, frame.depth, estimate, reg, alternatives, refine=False)
            t2 = time.perf_counter()
            row.update(refined_deg=refined.rotation_deg, refined_cm=refined.translation_cm,
                       refined_converged=refined.converged, refine_ms=1e3 * (t1 - t0), rivals_ms=1e3 * (t2 - t1),
                       rivals=[{"hypothesis": first + j, "deg": r.uncertainty.rotation_deg,
                                "cm": r.uncertainty.translation_cm, "converged": r.uncertainty.converged,
                                "overlap": r.reference_overlap, "separation_deg": r.separation_deg,
                                "separation_cm": r.separation_cm} for j, r in enumerate(rivals)])
        if self.paper is not None and settings.paper_every and index % settings.paper_every == 0:
            t0 = time.perf_counter()
            preg = self.paper.register(frame.color, frame.depth, estimate)
            p = preg.uncertainty()
            row.update(paper_deg=p.rotation_deg, paper_cm=p.translation_cm, paper_converged=p.converged,
                       paper_overlap=preg.reference_overlap, paper_ms=1e3 * (time.perf_counter() - t0))
        return row


_WORKER: dict[str, Any] = {}


def _run_chunk(task: tuple[str, int, list[int], AnalysisSettings, str, int | None]) -> tuple[str, int, int]:
    """Compute the missing rows of one chunk and rewrite its file; returns (scene, chunk, rows computed)."""
    try:
        return _compute_chunk(*task)
    except Exception as e:  # as a plain RuntimeError: FormatError does not survive the pool's pickling
        raise RuntimeError(f"{task[0]} chunk {task[1]}: {type(e).__name__}: {e}") from None


def _compute_chunk(root: str, chunk: int, indices: list[int], settings: AnalysisSettings, out: str,
                   threads: int | None) -> tuple[str, int, int]:
    root_path = Path(root)
    scene = _WORKER.get("scene")
    if scene is None or scene.scene_id != root_path.name:
        _WORKER.clear()  # one scene's renderers at a time per worker
        scene = _WORKER["scene"] = SceneSampler(root_path, settings.paper_every > 0, threads)
    path = chunk_path(Path(out), root_path.name, chunk)
    rows = {r["index"]: r for r in read_chunk(path, settings)}
    todo = [i for i in indices if i not in rows]
    for i in todo:
        rows[i] = scene.sample(i, settings)
    write_chunk(path, settings, [rows[i] for i in sorted(rows)])
    return root_path.name, chunk, len(todo)


# ------------------------------------------------------------------ the cache


def chunk_path(out: Path, scene_id: str, chunk: int) -> Path:
    return out / "rows" / scene_id / f"chunk-{chunk:05d}.json"


def read_chunk(path: Path, settings: AnalysisSettings) -> list[dict[str, Any]]:
    """Rows of a chunk file; [] when absent. Rows made with other settings are an error, not reused."""
    if not path.is_file():
        return []
    data = fileio.read_json(path)
    if not isinstance(data, dict) or not isinstance(data.get("rows"), list):
        raise FormatError(path, "expected {'settings': ..., 'rows': [...]}")
    expected = _json_safe(_settings_key(settings))
    found = data.get("settings")
    if found != expected:
        differ = sorted(k for k in set(expected) | set(found or {}) if (found or {}).get(k) != expected.get(k))
        raise FormatError(path, f"field 'settings': rows were made with other settings ({', '.join(differ)} "
                                "differ); use another --out")
    for r in data["rows"]:
        if not isinstance(r, dict) or set(r) != set(ROW_FIELDS):
            raise FormatError(path, f"a row does not have exactly the fields {list(ROW_FIELDS)}")
        if r["rivals"] is not None and not all(isinstance(v, dict) and set(v) == set(RIVAL_FIELDS)
                                               for v in r["rivals"]):
            raise FormatError(path, f"a rival does not have exactly the fields {list(RIVAL_FIELDS)}")
    return data["rows"]


def write_chunk(path: Path, settings: AnalysisSettings, rows: list[dict[str, Any]]) -> None:
    fileio.write_json(path, {"settings": _settings_key(settings), "rows": _json_safe(rows)})


def _settings_key(settings: AnalysisSettings) -> dict[str, Any]:
    from policy.camera_uncertainty.icp import DEFAULT_ICP, PAPER_ICP
    from policy.camera_uncertainty.stop_rules import REFINE_ICP, STOP_EVIDENCE_BELOW

    if EXTRA_BELOW != STOP_EVIDENCE_BELOW or EXTRA_BELOW < max(THRESHOLDS):
        raise RuntimeError("EXTRA_BELOW must equal policy.camera_uncertainty.stop_rules.STOP_EVIDENCE_BELOW and cover THRESHOLDS")
    # chunk size only groups rows; it does not change them
    return {"row_version": ROW_VERSION, "seed": settings.seed, "paper_every": settings.paper_every,
            "icp": dataclasses.asdict(DEFAULT_ICP), "refine_icp": dataclasses.asdict(REFINE_ICP),
            "extra_below": EXTRA_BELOW,
            "paper_icp": dataclasses.asdict(PAPER_ICP) if settings.paper_every else None,
            "perturbation_cm_deg": [SMALL_PERTURBATION, LARGE_PERTURBATION]}


def _json_safe(value: Any) -> Any:
    """Infinity as the string "inf" (JSON has no infinity); tuples as lists."""
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, float) and math.isinf(value):
        return "inf"
    return value


# ------------------------------------------------------------------ the command


def run_analysis(datasets: list[Path], n_samples: int, out: Path, settings: AnalysisSettings = AnalysisSettings(),
                 workers: int = 1, scenes: list[Path] | None = None, split: str = "test",
                 grid: bool = False, tuning: Path | None = None) -> dict[str, Any]:
    """Draw (or reuse) the samples, write ``stop_rule.json`` and the figure; returns the summary."""
    from tqdm import tqdm

    scenes = scenes if scenes is not None else test_scenes(datasets, split)
    if not scenes:
        raise FileNotFoundError(f"no complete {split} scene with a scene model and relocaliser in "
                                f"{list(map(str, datasets))}")
    if n_samples < 1 or settings.chunk < 1 or settings.paper_every < 0:
        raise ValueError("need --samples >= 1, --chunk >= 1 and --paper-every >= 0")
    allocation = allocate(n_samples, scenes)
    tasks, done = [], 0
    threads = 1 if workers > 1 else None  # parallel workers: one numba thread each
    for root in scenes:
        n = allocation[root.name]
        for chunk in range(math.ceil(n / settings.chunk)):
            indices = list(range(chunk * settings.chunk, min(n, (chunk + 1) * settings.chunk)))
            have = {r["index"] for r in read_chunk(chunk_path(out, root.name, chunk), settings)}
            missing = [i for i in indices if i not in have]
            done += len(indices) - len(missing)
            if missing:
                tasks.append((str(root), chunk, indices, settings, str(out), threads))
    log.info("%d scenes, %d samples: %d cached, %d to compute", len(scenes), n_samples, done, n_samples - done)
    with tqdm(total=n_samples, initial=done, desc="stop-rule samples", unit="sample") as bar:
        if workers > 1 and len(tasks) > 1:
            # spawn: Mitsuba's JIT and numba's threads do not survive fork
            with multiprocessing.get_context("spawn").Pool(workers) as pool:
                for _, _, computed in pool.imap_unordered(_run_chunk, tasks):
                    bar.update(computed)
        else:
            for task in tasks:
                bar.update(_run_chunk(task)[2])
    rows_by_scene: dict[str, list[dict[str, Any]]] = {}
    for root in scenes:
        n = allocation[root.name]
        rows = [r for c in range(math.ceil(n / settings.chunk))
                for r in read_chunk(chunk_path(out, root.name, c), settings) if r["index"] < n]
        rows_by_scene[root.name] = rows
    summary = summarise(rows_by_scene, grid)
    from policy.camera_uncertainty.icp import CHECKED_ICP, DEFAULT_ICP, PAPER_ICP
    from policy.camera_uncertainty.stop_rules import REFINE_ICP

    summary["settings"] = {"samples": n_samples, "split": split, "scenes": [str(s) for s in scenes],
                           "allocation": allocation, "seed": settings.seed, "paper_every": settings.paper_every,
                           "icp": dataclasses.asdict(DEFAULT_ICP), "paper_icp": dataclasses.asdict(PAPER_ICP),
                           "refine_icp": dataclasses.asdict(REFINE_ICP), "extra_below": EXTRA_BELOW,
                           "rules": {k: _json_safe(dataclasses.asdict(v)) for k, v in named_rules().items()},
                           "checked_icp_min_reference_overlap": CHECKED_ICP.min_reference_overlap,
                           "overlap_gates": list(OVERLAP_GATES),
                           "kinds": list(KINDS), "perturbation_max_cm_deg": [SMALL_PERTURBATION, LARGE_PERTURBATION],
                           "paper": {"5/5": {"precision": 0.9414, "claimed_and_truly_within": 2362,
                                             "claimed_within": 2509, "samples": 4500},
                                     "20/20": {"precision": 0.8357, "claimed_and_truly_within": 3220,
                                               "claimed_within": 3853}}}
    if tuning is not None:
        # The train-split run the rules' settings were chosen on, kept beside the test numbers (its per-scene
        # blocks left out).
        summary["train_tuning"] = {k: v for k, v in fileio.read_json(tuning).items() if k != "by_scene"}
    fileio.write_json(out / "stop_rule.json", _json_safe(summary))
    plot_histograms([r for rows in rows_by_scene.values() for r in rows], out / "stop_rule_histogram.png")
    return summary


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m policy.camera_uncertainty.analysis", description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, action="append", required=True,
                        help="dataset folder (with scenes/); repeat for several. Its complete test scenes are used")
    parser.add_argument("--samples", type=int, default=4500, help="samples in total, spread evenly over the scenes")
    parser.add_argument("--out", type=Path, required=True, help="output folder (rows are cached here)")
    parser.add_argument("--seed", type=int, default=AnalysisSettings.seed)
    parser.add_argument("--chunk", type=int, default=AnalysisSettings.chunk, help="samples per cached rows file")
    parser.add_argument("--paper-every", type=int, default=AnalysisSettings.paper_every,
                        help="also compute U_cu with the paper's configuration on every n-th sample (0: never)")
    parser.add_argument("--workers", type=int, default=1, help="worker processes")
    parser.add_argument("--split", default="test", choices=list(SPLITS),
                        help="scenes of this split (choose thresholds on 'train' or 'val', report on 'test')")
    parser.add_argument("--grid", action="store_true", help="also score the tuning grid of rules (rule_grid)")
    parser.add_argument("--tuning", type=Path, default=None,
                        help="stop_rule.json of the train-split run, copied into this one's as train_tuning")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    settings = AnalysisSettings(seed=args.seed, chunk=args.chunk, paper_every=args.paper_every)
    summary = run_analysis(args.data, args.samples, args.out, settings, args.workers, split=args.split,
                           grid=args.grid, tuning=args.tuning)
    for name, block in [("all", summary["overall"])] + list(summary["by_kind"].items()):
        for t in THRESHOLDS:
            s = block.get(f"{t:g}/{t:g}")
            if s:
                print(f"{name:12s} {t:g}/{t:g}: precision {pct(s['precision'])} "
                      f"({s['claimed_and_truly_within']}/{s['claimed_within']}), recall {pct(s['recall'])} "
                      f"({s['claimed_and_truly_within']}/{s['truly_within']}), {s['samples']} samples")
    for rule in named_rules():
        for name, block in [("all", summary["overall"])] + list(summary["by_kind"].items()):
            for t in THRESHOLDS:
                s = block.get("rules", {}).get(rule, {}).get(f"{t:g}/{t:g}")
                if s:
                    print(f"{rule:25s} {name:12s} {t:g}/{t:g}: precision {pct(s['precision'])} "
                          f"({s['claimed_and_truly_within']}/{s['claimed_within']}), recall {pct(s['recall'])}")
    choice = summary.get("grid_choice")
    if choice:
        names = ("min_reference_overlap", "min_source_overlap", "refine", "check_rivals", "rival_factor")
        print(f"grid choice ({choice['criterion']}): " + ", ".join(f"{k}={choice['chosen'][k]}" for k in names))
    extra = summary["extra_evidence"]
    print(f"extra evidence (ambiguity rule at 5/5): {extra['candidates']} candidates of {extra['samples']} samples, "
          f"median {extra.get('extra_ms_median', math.nan):.1f} ms each")
    comp = summary.get("paper_config_comparison")
    if comp:
        print(f"paper config on {comp['samples']} samples: verdict agreement 5/5 "
              f"{pct(comp['5/5']['verdict_agreement'])}, 20/20 {pct(comp['20/20']['verdict_agreement'])}; "
              f"ms median ours {comp['ms_median']['ours']:.1f}, paper {comp['ms_median']['paper_config']:.1f}")
    print(f"wrote {args.out / 'stop_rule.json'} and {args.out / 'stop_rule_histogram.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
