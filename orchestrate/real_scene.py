"""``aclkit real-scene``: a one-scene dataset from a real posed RGB-D sequence (our ACL-real counterpart).

    aclkit real-scene --frames ../shared/data/7scenes-redkitchen --out data/real-redkitchen

writes, as ``make dataset`` does::

    <out>/recipe.yaml        the recipe (pipeline.real_scene.real_recipe: one test scene, every default filled in)
    <out>/real_source.yaml   where the frames are and how they are split (pipeline.real_scene.RealSource)
    <out>/splits.yaml        {train: [], val: [], test: [<name>-test-00]}
    <out>/scenes/<id>/       the scene: world mesh, map, basis stream, model, qa, relocaliser, uncertainty
    <out>/manifest.json      written when the scene is complete

The scene's first four stages are the real sequence's (``pipeline.real_scene.REAL_SCENE_STAGES``: fused world
mesh and map, keyframes, the real frames, the captured colours), the rest the usual stage functions
(``aclkit.stages.SCENE_STAGES``), run by ``orchestrate.build.build_scene``: in the hidden partial folder,
resuming at the first unfinished stage, the scene named only when its manifest is written. ``aclkit eval
--data <out>`` then evaluates it unchanged.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
from pathlib import Path
from typing import Any

from aclkit import fileio, recipe as recipes
from aclkit.fileio import FormatError
from aclkit.provenance import git_revision, utc_now
from aclkit.recipe import Recipe
from aclkit.scene_format import SceneLayout, read_metadata, verify_manifest, write_manifest
from aclkit.stages import SCENE_STAGES, check_stages, current_stages, stages_reading
from orchestrate.build import BUILD_TIMES, SceneResult, build_scene, recipe_clashes, write_dataset_skeleton
from pipeline.real_scene import (REAL_SCENE_STAGES, REAL_SCENE_VERSION, SOURCE_FILE, RealSource, read_sequence,
                                 read_source, real_recipe, write_source)

log = logging.getLogger("aclkit")

# What a complete real scene's manifest says besides the usual stage record.
MANIFEST_RECORD = {"real_scene": {"stages": dict(REAL_SCENE_STAGES), "version": REAL_SCENE_VERSION}}


def default_name(frames: Path | str) -> str:
    """``real-<folder>`` without a ``7scenes-`` prefix: ``real-redkitchen`` for ``7scenes-redkitchen``."""
    return "real-" + Path(frames).resolve().name.removeprefix("7scenes-")


def _write_source(out: Path, source: RealSource) -> None:
    """``real_source.yaml``; a folder holding another source's scene is refused (as another recipe is)."""
    path = out / SOURCE_FILE
    if path.is_file():
        old = dataclasses.asdict(read_source(path))
        clashes = recipe_clashes(old, dataclasses.asdict(source))
        if clashes:
            raise FormatError(path, f"this folder holds a real scene of another source (differs at "
                                    f"{', '.join(clashes)}); choose another --out or delete the folder")
    write_source(path, source)


def _current_stages(scene_dir: Path, stages: tuple[str, ...]) -> list[str]:
    """The stages a complete, intact real scene keeps (as ``orchestrate.build.run_scene_task`` decides for a
    procedural one): those of current versions, less those that read a stage now added; [] for a scene that
    is not complete, or whose first four stages were made by other real-scene code (it is rebuilt)."""
    if not scene_dir.is_dir() or verify_manifest(scene_dir):
        return []
    if fileio.read_json(SceneLayout(scene_dir).manifest).get("real_scene") != MANIFEST_RECORD["real_scene"]:
        return []
    done = current_stages(scene_dir)
    readers = stages_reading([s for s in stages if s not in done])
    return [s for s in done if s not in readers]


def build_real_dataset(source: RealSource, out: Path | str, name: str | None = None, recipe: Recipe | None = None,
                       stages: tuple[str, ...] = tuple(SCENE_STAGES)) -> SceneResult:
    """Build (or resume) the one-scene dataset of the real sequence ``source.frames`` in ``out``.

    ``name``: the recipe's name (default: ``real-<frames folder name>``); ``recipe``: the whole recipe instead
    of ``real_recipe`` (tests shrink the uncertainty stage with it). The frames are checked before anything is
    written (FormatError naming the file and field)."""
    out = Path(out)
    source = RealSource(**{**dataclasses.asdict(source), "frames": str(Path(source.frames).resolve())})
    source.validate(out / SOURCE_FILE)
    stages = tuple(check_stages(stages))
    seq = read_sequence(source.frames, source.focal_px)
    recipe = recipes.validate(recipe or real_recipe(name or default_name(source.frames), seq), out / "recipe.yaml")
    if recipe.splits.test != 1 or recipe.splits.train or recipe.splits.val:
        raise ValueError(f"a real dataset holds one test scene; recipe {recipe.name!r} asks for "
                         f"{dataclasses.asdict(recipe.splits)}")
    out.mkdir(parents=True, exist_ok=True)
    (spec,) = write_dataset_skeleton(recipe, out)
    _write_source(out, source)
    scene_dir = out / "scenes" / spec.scene_id
    log.info("%s: %d frames from %s (%d absent index ranges), %s blocks of %d map -> %s", spec.scene_id,
             len(seq.names), seq.folder, len(seq.absent_ranges()), source.mapping_blocks, source.block_frames,
             scene_dir)
    done = _current_stages(scene_dir, stages)
    if set(stages) <= set(done):
        result = SceneResult(spec.scene_id, spec.split, "skipped")
    else:  # a new scene, an interrupted one (resumed at its first unfinished stage), or new stages added
        result = build_scene(spec, out / "recipe.yaml", scene_dir, stages, done=done, functions=REAL_SCENE_STAGES,
                             manifest_extra=MANIFEST_RECORD)
    if result.status != "failed":
        write_manifest(out, {"recipe": recipe.name, "scenes": [spec.scene_id], "stages": list(stages),
                             "source": SOURCE_FILE},
                       files=[out / "recipe.yaml", out / "splits.yaml", out / SOURCE_FILE,
                              SceneLayout(scene_dir).manifest])
    return result


RECORD_FILE = "scene.json"  # what --summary-out writes: the scene's facts, no frames or pictures (7-Scenes is not ours)


def scene_record(scene_dir: Path | str) -> dict[str, Any]:
    """The facts of a complete real scene, for committing beside its evaluation: the frames used, the world
    mesh, floor and traversable area, the basis stream, QA's verdict, the lattice, U_cd, the test starts and
    every stage's cost (``build.json``). Numbers and names only."""
    layout = SceneLayout(scene_dir)
    meta = read_metadata(layout)
    st = meta.statistics
    plan = fileio.read_json(layout.scan_plan)
    qa = fileio.read_json(layout.qa / "report.json")
    unc = fileio.read_json(layout.uncertainty / "info.json")
    build = fileio.read_json(layout.root / BUILD_TIMES) if (layout.root / BUILD_TIMES).is_file() else {}
    model = fileio.read_json(layout.scene_model / "model.json")
    lat, cd = unc["lattice"], unc["camera_driven"]
    return {
        "format": "aclkit-real-scene-record", "version": 1, "scene": meta.scene_id, "recipe": meta.recipe,
        "frames": {k: st[k] for k in ("frames_folder", "frames_available", "frames_fused", "absent_frame_ranges",
                                      "mapping_frames", "query_frames")},
        "selection": plan["selection"], "gravity_from": st["gravity_from"],
        "world_mesh": {"voxel_m": st["world_fusion"]["voxel_size"], "depth_max_m": st["world_fusion"]["depth_max"],
                       "vertices": st["vertices"], "triangles": st["triangles"],
                       "extent_m": [round(b - a, 3) for a, b in zip(meta.bounds_min, meta.bounds_max)]},
        "floor": {"observed_m2": st["observed_floor_area_m2"], "with_camera_path_m2": st.get("floor_area_m2"),
                  "known_floor_radius_m": st.get("known_floor_radius_m"), "traversable_m2": st["traversable_area_m2"],
                  "map_resolution_m": st["map_resolution_m"]},
        "basis": {"stream": plan["stream"], "keyframes": [k["name"] for k in plan["keyframes"]],
                  "sparse_keyframes": plan["sparse_keyframes"], "spacing": [plan["keyframe_translation_m"],
                                                                           plan["keyframe_rotation_deg"]],
                  "mapping_path_m": plan["trajectory_length_m"]},
        "scene_model": {"frames": len(model["frames"]), "triangles": model["triangles"]},
        "qa": {"passed": qa["passed"], "vouched_by": qa["vouched_by"], "reasons": qa["reasons"]},
        "lattice": {k: lat[k] for k in ("nodes", "headings", "spacing_m", "frames", "estimate_fraction",
                                        "localised_fraction", "icp_confident_precision", "icp_recall")},
        "camera_driven": {k: cd[k] for k in ("u_cd_node_mean", "u_cd_cell_mean", "easy_area_fraction", "histogram")}
                         | {"world_vs_model_r": cd["world_vs_model"]["pearson_r"]},
        "u_wd_mean": unc["world_driven"]["u_wd_mean"], "test_starts": unc["test_starts"],
        "stages_s": {s: {"wall_s": v["wall_s"], "cpu_s": v["cpu_s"]} for s, v in build.get("stages", {}).items()},
        "uncertainty_parts_s": unc["timings_s"], "git": git_revision(), "date": utc_now(),
    }


def cmd_real_scene(args: argparse.Namespace) -> int:
    """Build a one-scene dataset from a real posed RGB-D sequence (7-Scenes layout); exit 1 if the build fails."""
    d = RealSource(frames="")
    source = RealSource(frames=args.frames, block_frames=args.block_frames, mapping_blocks=args.mapping_blocks,
                        world_voxel_m=args.world_voxel, known_floor_radius_m=args.known_floor_radius,
                        focal_px=args.focal if args.focal is not None else d.focal_px)
    out = Path(args.out) if args.out else Path("data") / default_name(args.frames)
    try:
        result = build_real_dataset(source, out, args.name, stages=tuple(args.stages.split(",")))
    except ValueError as e:  # FormatError included: bad frames or settings, named by file and field
        log.error("%s", e)
        return 2
    print(f"{result.scene_id}: {result.status}{': ' + result.detail if result.detail else ''}")
    if result.status != "failed":
        if args.summary_out:
            path = Path(args.summary_out) / RECORD_FILE
            fileio.write_json(path, scene_record(out / "scenes" / result.scene_id))
            print(f"scene record: {path}")
        print(f"evaluate it with: aclkit eval --data {out}")
    return 0 if result.status != "failed" else 1


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``aclkit real-scene --frames F [--out O]`` on the CLI's sub-parsers."""
    d = RealSource(frames="")
    s = subparsers.add_parser("real-scene", description=cmd_real_scene.__doc__,
                              help="a one-scene dataset from a real posed RGB-D sequence (7-Scenes layout), "
                                   "evaluable with `aclkit eval`")
    s.add_argument("--frames", required=True, help="folder of frame-XXXXXX.{color.jpg|png,depth.png,pose.txt}, "
                                                   "camera-intrinsics.txt, optionally gravity-direction.txt")
    s.add_argument("--out", default=None, help="dataset folder (default: data/real-<frames folder name>)")
    s.add_argument("--name", default=None, help="recipe name; the scene is <name>-test-00 (default: real-<folder>)")
    s.add_argument("--block-frames", type=int, default=d.block_frames,
                   help=f"interleaved blocks of this many frame indices (default {d.block_frames})")
    s.add_argument("--mapping-blocks", choices=["even", "odd"], default=d.mapping_blocks,
                   help="the blocks whose frames make the basis stream (default: even); the others only enter "
                        "the world mesh")
    s.add_argument("--world-voxel", type=float, default=d.world_voxel_m,
                   help=f"TSDF voxel of the world mesh, metres (default {d.world_voxel_m})")
    s.add_argument("--known-floor-radius", type=float, default=d.known_floor_radius_m,
                   help=f"floor counted around the camera path, metres (default {d.known_floor_radius_m})")
    s.add_argument("--focal", type=float, default=None, help="focal length (pixels) when there is no "
                                                             "camera-intrinsics.txt")
    s.add_argument("--stages", default=",".join(SCENE_STAGES), help="comma-separated stages (default: all)")
    s.add_argument("--summary-out", default=None, help=f"also write the scene's facts (no frames) to "
                                                       f"DIR/{RECORD_FILE}, e.g. results/<dataset>")
    s.set_defaults(func=cmd_real_scene)
    return s

