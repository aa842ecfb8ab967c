"""``relocalise``: adapt to the posed frames of MAP, localise every frame of QUERY, write poses to OUT.

Folders may be in our stream format (``intrinsics.yaml`` + ``frame-XXXXXX``
files) or the 7-Scenes layout (``frame-XXXXXX.{color.png|jpg,depth.png,
pose.txt}``, optional ``camera-intrinsics.txt``); the layout is detected.
MAP frames need poses; QUERY frames need colour and depth, and poses only if
accuracy is wanted.

OUT receives, per query frame, ``<frame>.pose.txt`` (4x4 ``world_from_cam``,
all NaN where there is no estimate), and ``summary.json``: settings, timings,
per-frame results and, when QUERY has poses, accuracy at 5 cm / 5 deg (a
frame with no estimate counts as a failure) and median errors.
"""

from __future__ import annotations

import argparse
import logging
import math
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from aclkit import fileio
from aclkit.conventions import NO_ESTIMATE, Intrinsics, pose_error
from aclkit.exchange import read_posed_folder, read_7scenes_intrinsics
from aclkit.fileio import FormatError
from aclkit.scene_format import frame_paths, read_intrinsics
from policy.relocaliser.forest import DEFAULT_FOREST, Forest
from policy.relocaliser.relocaliser import Relocaliser, RelocaliserConfig

log = logging.getLogger("aclkit.policy.relocalise")

_DEPTH_PNG = re.compile(r"^(frame-\d{6})\.depth\.png$")
_DEPTH_EXR = re.compile(r"^(frame-\d{6})\.depth\.exr$")


@dataclass
class QueryFrame:
    """A frame to localise: colour (H, W, 3) uint8, depth (H, W) float32 m (0 invalid), optional pose."""

    name: str
    color: np.ndarray
    depth: np.ndarray
    world_from_cam: np.ndarray | None


def read_query_folder(folder: Path | str, focal: float | None = None) -> tuple[Intrinsics, list[QueryFrame]]:
    """Frames of a query folder (our format or 7-Scenes), poses read when present."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FormatError(folder, "query folder not found")
    frames: list[QueryFrame] = []
    if (folder / "intrinsics.yaml").is_file():
        intr = read_intrinsics(folder / "intrinsics.yaml")
        names = sorted(m.group(1) for p in folder.iterdir() if (m := _DEPTH_EXR.match(p.name)))
        for name in names:
            p = frame_paths(folder, name)
            color = fileio.read_color(p["color"], (intr.height, intr.width))
            depth = fileio.read_depth_exr(p["depth_exr"], (intr.height, intr.width))
            pose = fileio.read_pose(p["pose"], allow_nan=True) if p["pose"].is_file() else None
            frames.append(QueryFrame(name, color, depth, pose))
    else:
        names = sorted(m.group(1) for p in folder.iterdir() if (m := _DEPTH_PNG.match(p.name)))
        intr = None
        for name in names:
            color_path = next((folder / f"{name}.color.{e}" for e in ("png", "jpg")
                               if (folder / f"{name}.color.{e}").is_file()), None)
            if color_path is None:
                raise FormatError(folder / f"{name}.color.png", "colour image not found (.png or .jpg)")
            color = fileio.read_color(color_path)
            depth = fileio.mm_to_depth(fileio.read_depth_png(folder / f"{name}.depth.png", color.shape[:2]))
            pose_path = folder / f"{name}.pose.txt"
            pose = fileio.read_pose(pose_path, allow_nan=True) if pose_path.is_file() else None
            if intr is None:
                intr = read_7scenes_intrinsics(folder, color.shape[1], color.shape[0], focal)
            elif color.shape[:2] != (intr.height, intr.width):
                raise FormatError(color_path, f"size {color.shape[1]}x{color.shape[0]} differs from the first frame's")
            frames.append(QueryFrame(name, color, depth, pose))
        if intr is None:
            raise FormatError(folder, "no frames (frame-XXXXXX.depth.png or .depth.exr) found")
    if not frames:
        raise FormatError(folder, "no frames to localise")
    return intr, frames


def relocalise(map_dir: Path | str, query_dir: Path | str, out_dir: Path | str, focal: float | None = None,
               forest_path: Path | str | None = None, seed: int = 0, config: RelocaliserConfig | None = None,
               save_model: Path | str | None = None) -> dict[str, Any]:
    """Adapt to MAP, localise QUERY, write one pose per query frame and ``summary.json`` into OUT.

    Returns the summary. All randomness comes from ``numpy.random.default_rng(seed)``.
    """
    out_dir = Path(out_dir)
    forest_path = Path(forest_path) if forest_path is not None else DEFAULT_FOREST
    rng = np.random.default_rng(seed)
    forest = Forest.load(forest_path)
    map_intr, map_frames = read_posed_folder(map_dir, focal)
    query_intr, query_frames = read_query_folder(query_dir, focal)
    log.info("adapting to %d frames of %s", len(map_frames), map_dir)
    reloc = Relocaliser(forest, config)
    t0 = time.perf_counter()
    used = reloc.adapt(map_frames, map_intr, rng)
    adapt_s = time.perf_counter() - t0
    if used == 0:
        raise ValueError(f"{map_dir}: no map frame has a finite pose and valid depth")
    if save_model is not None:
        reloc.save(save_model)
    results = []
    times = []
    for qf in query_frames:
        t = time.perf_counter()
        hyps = reloc.localise(qf.color, qf.depth, query_intr, rng)
        times.append(time.perf_counter() - t)
        pose = hyps[0].world_from_cam if hyps else NO_ESTIMATE
        fileio.write_pose(out_dir / f"{qf.name}.pose.txt", pose, allow_nan=True)
        row: dict[str, Any] = {"frame": qf.name, "estimate": bool(hyps), "time_ms": 1000 * times[-1],
                               "hypotheses": [{"energy": h.energy, "inliers": h.inliers} for h in hyps]}
        if qf.world_from_cam is not None and np.all(np.isfinite(qf.world_from_cam)):
            rot, trans = pose_error(pose, qf.world_from_cam)
            row.update(error_deg=rot if math.isfinite(rot) else None, error_cm=trans if math.isfinite(trans) else None)
        results.append(row)
    summary: dict[str, Any] = {
        "map": str(map_dir), "query": str(query_dir), "forest": str(forest_path), "seed": seed,
        "config": reloc.config.to_dict(), "adaptation": reloc.stats() | {"seconds": adapt_s},
        "frames": len(results), "estimates": sum(r["estimate"] for r in results),
        "query_ms_median": float(1000 * np.median(times)), "results": results}
    graded = [r for r in results if "error_deg" in r]
    if graded:
        rot = np.array([r["error_deg"] if r["error_deg"] is not None else np.inf for r in graded])
        trans = np.array([r["error_cm"] if r["error_cm"] is not None else np.inf for r in graded])
        summary["accuracy"] = {
            "graded_frames": len(graded), "within_5cm_5deg": float(np.mean((rot < 5) & (trans < 5))),
            "median_error_deg": float(np.median(rot)), "median_error_cm": float(np.median(trans))}
    fileio.write_json(out_dir / "summary.json", summary)
    return summary


def stage_relocaliser(spec: Any, recipe_file: Path, work: Path) -> str | None:
    """Dataset stage: adapt the shipped forest to the scene's dense basis stream and save the model.

    The adaptation seed derives from the scene's seed, so a rebuild gives the
    same model. Writes ``relocaliser/model.npz`` and ``relocaliser/info.json``.
    """
    from aclkit.scene_format import SceneLayout, read_stream

    layout = SceneLayout(work)
    plan = fileio.read_json(layout.scan_plan)
    intr, frames = read_stream(layout.stream(plan["stream"]))
    reloc = Relocaliser(Forest.load(DEFAULT_FOREST))
    t0 = time.perf_counter()
    used = reloc.adapt(frames, intr, np.random.default_rng([spec.seed, 5]))
    if used == 0:
        return f"{layout.stream(plan['stream'])}: no frame has a finite pose and valid depth"
    reloc.save(layout.relocaliser)
    fileio.write_json(layout.relocaliser.with_name("info.json"),
                      {"forest": DEFAULT_FOREST.name, "stream": plan["stream"], "seconds": time.perf_counter() - t0,
                       **reloc.stats()})
    return None


def cmd_relocalise(args: argparse.Namespace) -> int:
    """Adapt the forest to MAP, localise every QUERY frame, write poses and a summary to OUT."""
    try:
        summary = relocalise(args.map, args.query, args.out, focal=args.focal, forest_path=args.forest,
                             seed=args.seed, save_model=args.save_model)
    except ValueError as e:  # FormatError included: bad folders or unusable frames, not a crash
        log.error("%s", e)
        return 2
    acc = summary.get("accuracy")
    line = (f"{summary['estimates']}/{summary['frames']} frames localised, median {summary['query_ms_median']:.0f} "
            f"ms per frame")
    if acc:
        line += (f"; {100 * acc['within_5cm_5deg']:.1f}% within 5 cm / 5 deg, median "
                 f"{acc['median_error_cm']:.1f} cm / {acc['median_error_deg']:.2f} deg")
    print(line)
    print(f"poses and summary.json in {args.out}")
    return 0


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register the ``relocalise`` sub-command on an argparse sub-parsers object."""
    s = subparsers.add_parser("relocalise", help="adapt the forest to MAP and localise every frame of QUERY",
                              description=cmd_relocalise.__doc__)
    s.add_argument("--map", required=True, help="posed RGB-D folder to adapt to (our format or 7-Scenes)")
    s.add_argument("--query", required=True, help="RGB-D folder to localise (poses optional, for accuracy)")
    s.add_argument("--out", required=True, help="output folder: <frame>.pose.txt per query frame + summary.json")
    s.add_argument("--focal", type=float, default=None,
                   help="focal length in pixels when a 7-Scenes folder has no camera-intrinsics.txt")
    s.add_argument("--forest", default=None, help=f"forest artifact (default: {DEFAULT_FOREST.name})")
    s.add_argument("--seed", type=int, default=0, help="seed of every random draw (default 0)")
    s.add_argument("--save-model", default=None, help="also write the adapted model (.npz) here")
    s.set_defaults(func=cmd_relocalise)
    return s


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry point: ``python -m policy.relocaliser.tool relocalise --map ...``."""
    parser = argparse.ArgumentParser(prog="relocalise")
    add_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    return args.func(args)


if __name__ == "__main__":
    raise SystemExit(main())
