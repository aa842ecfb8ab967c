"""The ``qa`` dataset stage and the ``aclkit qa`` command: QA of a basis stream with its tracking stream.

``aclkit.qa.run_qa`` checks a posed stream; where the stream belongs to a
scene with a mesh, this module gives it the tracking stream of check (e):
instants along the scan path (``aclkit.qa_tracking.interpolate_path``)
through the keyframes of the scene's scan plan (``basis/scan.json``; the
given poses where the plan does not list the stream's frames), rendered by
the fast renderer (``policy.scene.renderer.scene_renderer``: the lit mesh
where the scene has one). It lives here, above the core, because the core
imports no renderer (``tests/test_layout.py``).

The sparse stream's keyframes are every other one of the plan's: its path
runs through all of the plan's keyframes, so both streams are checked
against the same path.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

from aclkit import fileio
from aclkit.conventions import Intrinsics
from aclkit.fileio import FormatError
from aclkit.qa import default_out_dir, run_qa
from aclkit.qa_report import render_summary
from aclkit.qa_tracking import TrackingStream, interpolate_path
from aclkit.recipe import QAParams, load_recipe
from aclkit.scene_format import SceneLayout, frame_paths, list_frames

log = logging.getLogger("aclkit.qa")


def _plan_path(layout: SceneLayout, names: list[str]) -> tuple[list[np.ndarray], list[int]] | None:
    """The plan's keyframe poses in path order and the index of each of ``names`` among them; None without."""
    if not layout.scan_plan.is_file():
        return None
    plan = fileio.read_json(layout.scan_plan)
    keyframes = plan.get("keyframes") if isinstance(plan, dict) else None
    if not isinstance(keyframes, list):
        return None
    try:
        order = [str(k["name"]) for k in keyframes]
        poses = [np.asarray(k["world_from_cam"], dtype=np.float64) for k in keyframes]
    except (KeyError, TypeError, ValueError) as e:
        raise FormatError(layout.scan_plan, f"keyframes need a name and a 4x4 world_from_cam: {e}") from e
    if any(p.shape != (4, 4) for p in poses):
        raise FormatError(layout.scan_plan, "keyframes[].world_from_cam must be 4x4")
    index = {n: i for i, n in enumerate(order)}
    if not all(n in index for n in names):
        return None  # a stream the plan does not describe (imported, edited): its own poses make the path
    return poses, [index[n] for n in names]


def tracking_for_stream(stream_dir: Path | str, params: QAParams) -> TrackingStream | None:
    """The tracking stream of ``<scene>/basis/<stream>``; None outside a scene or for a scene without a mesh."""
    from policy.scene.renderer import scene_mesh_for_rendering, scene_renderer

    stream_dir = Path(stream_dir)
    if stream_dir.parent.name != "basis":
        return None
    scene_dir = stream_dir.parent.parent
    mesh = scene_mesh_for_rendering(scene_dir)
    if not mesh.is_file():
        return None
    names = list_frames(stream_dir)
    planned = _plan_path(SceneLayout(scene_dir), names)
    if planned is not None:
        poses, index = planned
        source = "scan plan"
    else:
        poses = [fileio.read_pose(frame_paths(stream_dir, n)["pose"]) for n in names]
        index, source = list(range(len(names))), "given poses"
    instants, at = interpolate_path(poses, params.tracking_step_m, params.tracking_step_deg)
    h = hashlib.sha256()
    h.update(json.dumps({"source": source, "mesh": mesh.name, "renderer": "mitsuba",
                         "step": [params.tracking_step_m, params.tracking_step_deg]}).encode())
    h.update(np.ascontiguousarray(np.stack(poses)).tobytes())
    h.update(fileio.sha256_file(mesh).encode())

    def make_renderer(intr: Intrinsics):
        renderer = scene_renderer(scene_dir, intr)
        return lambda world_from_cam: renderer.render(world_from_cam).color

    return TrackingStream(instants=tuple(instants), keyframe_instants=tuple(at[i] for i in index), source=source,
                          checksum=h.hexdigest(), make_renderer=make_renderer)


def qa_stream(stream_dir: Path | str, out_dir: Path | str, params: QAParams, overwrite: bool = False,
              work_dir: Path | str | None = None):
    """``run_qa`` with the stream's tracking stream where it has one (and ``params.tracking`` is on)."""
    tracking = tracking_for_stream(stream_dir, params) if params.tracking else None
    if params.tracking and tracking is None:
        log.info("QA %s: no scene mesh beside the stream, so no tracking stream", stream_dir)
    return run_qa(stream_dir, out_dir, params, overwrite=overwrite, work_dir=work_dir, tracking=tracking)


def stage_qa(spec: Any, recipe_file: Path, work: Path) -> str | None:
    """Validate the dense basis stream's poses (depth consistency, pycolmap with the tracking stream); a failed
    QA fails the scene."""
    layout = SceneLayout(work)
    plan = fileio.read_json(layout.scan_plan)
    report = qa_stream(layout.stream(plan["stream"]), layout.qa, load_recipe(recipe_file).qa)
    return None if report.passed else "QA failed: " + "; ".join(report.reasons)


# ----------------------------------------------------------------- command line


def cmd_qa(args: argparse.Namespace) -> int:
    """Run dataset QA on a stream folder; exit status 0 if it passes, 1 if it fails, 2 for bad input."""
    params = load_recipe(args.recipe).qa if args.recipe is not None else QAParams()
    if args.no_tracking:
        params.tracking = False
    out = Path(args.out) if args.out else default_out_dir(args.stream)
    try:  # COLMAP's own log lines go to <out>/colmap.log, not the terminal
        report = qa_stream(args.stream, out, params, overwrite=args.overwrite,
                           work_dir=Path(args.work) if args.work else None)
    except FormatError:
        raise  # the CLI's main reports it
    except ValueError as e:
        log.error("%s", e)
        return 2
    print(render_summary(report), end="")
    return 0 if report.passed else 1


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``aclkit qa <stream> [--out DIR] [--overwrite]`` on the CLI's sub-parsers."""
    s = subparsers.add_parser("qa", help="QA of a posed stream: depth consistency, pycolmap with a tracking stream",
                              description=cmd_qa.__doc__)
    s.add_argument("stream", help="stream folder (intrinsics.yaml + frame-XXXXXX.{color.png,pose.txt})")
    s.add_argument("--out", default=None, help="report folder (default: <scene>/qa for <scene>/basis/<stream>, else <stream>/qa)")
    s.add_argument("--work", default=None, help="keep the databases and SfM models here for reuse (default: a temporary folder)")
    s.add_argument("--recipe", default=None, help="take the QA thresholds from this recipe (default: built-in)")
    s.add_argument("--no-tracking", action="store_true",
                   help="no tracking stream even where the stream has a scene mesh (keyframe-only pycolmap checks)")
    s.add_argument("--overwrite", action="store_true", help="recompute even if a report exists")
    s.set_defaults(func=cmd_qa)
    return s
