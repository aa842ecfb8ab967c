"""A scene built twice gives the same files, byte for byte, and a resumed build leaves no temporaries.

The real stages after Blender (the scene model, the relocaliser) run through
``orchestrate.build.build_scene`` on the synthetic room's stream; the Blender
stages (procedural scene, scan plan, Cycles render) are stand-ins that copy
their outputs from that room (they need bpy and take minutes).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from aclkit import fileio, stages
from aclkit.recipe import SceneSpec
from aclkit.scene_format import SceneLayout, partial_folder, verify_manifest
from orchestrate import build
from policy.relocaliser.tool import stage_relocaliser
from policy.scene.model import stage_model
from policy.scene_uncertainty.world_driven import candidate_points

EVERY = 6  # the stand-in render keeps every 6th frame of the room's stream: 24 of 144 (fast)
STAGES = ("scene", "scan", "render", "model", "relocaliser")
TIMED = {"relocaliser/info.json": ("seconds",),  # files recording how long a stage took: compared without it
         "build.json": ("stages",)}


def blender_stand_ins(source: Path) -> dict:
    """The scene, scan and render stages: copy what each writes from the synthetic room ``source``."""
    src = SceneLayout(source)
    plan = fileio.read_json(src.scan_plan)
    keep = [k for i, k in enumerate(plan["keyframes"]) if i % EVERY == 0]

    def scene(spec, recipe_file, work):
        work.mkdir(parents=True)
        for part in ("scene.yaml", "mesh", "maps"):
            (shutil.copytree if (source / part).is_dir() else shutil.copy2)(source / part, work / part)

    def scan(spec, recipe_file, work):
        fileio.write_json(SceneLayout(work).scan_plan, {**plan, "keyframes": keep})

    def render(spec, recipe_file, work):
        stream = SceneLayout(work).stream(plan["stream"])
        stream.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src.stream(plan["stream"]) / "intrinsics.yaml", stream)
        for k in keep:
            for f in src.stream(plan["stream"]).glob(f"{k['name']}.*"):
                shutil.copy2(f, stream)

    return {"scene": scene, "scan": scan, "render": render}


def digests(root: Path) -> dict[str, str]:
    """sha256 of every file under ``root`` (hidden ones included); TIMED files without their timings."""
    out = {}
    for p in sorted(root.rglob("*")):
        if not p.is_file():
            continue
        rel = p.relative_to(root).as_posix()
        if rel in TIMED:
            out[rel] = json.dumps({k: v for k, v in fileio.read_json(p).items() if k not in TIMED[rel]})
        elif rel == "manifest.json":
            m = fileio.read_json(p)
            m["files"] = {k: v for k, v in m["files"].items() if k not in TIMED}
            out[rel] = json.dumps(m)
        else:
            out[rel] = fileio.sha256_file(p)
    return out


@pytest.fixture
def spec(synthetic_room_source):
    return SceneSpec(synthetic_room_source.name, "test", 0, seed=11)


def test_a_scene_built_twice_has_the_same_bytes_and_a_resumed_build_removes_temporaries(
        tmp_path, monkeypatch, synthetic_room_source, spec):
    import open3d as o3d

    for name, fn in blender_stand_ins(synthetic_room_source).items():
        monkeypatch.setitem(stages.SCENE_STAGES, name, fn)
    recipe_file = tmp_path / "unused-recipe.yaml"  # the stages run here read none

    # Build A: in one go, Open3D on one thread.
    threads = o3d.utility.get_max_threads()
    scene_a = tmp_path / "a" / "scenes" / spec.scene_id
    o3d.utility.set_max_threads(1)
    try:
        result = build.build_scene(spec, recipe_file, scene_a, STAGES)
        assert result.status == "complete", result.detail
    finally:
        o3d.utility.set_max_threads(threads)

    # Build B, on every thread: killed in the model stage, after a render killed past its last frame.
    # The temporaries are made by the writers that leave them (never renamed into place: killed).
    killed = []
    render = stages.SCENE_STAGES["render"]

    def render_then_killed(spec, recipe_file, work):
        render(spec, recipe_file, work)
        stream = SceneLayout(work).stream(fileio.read_json(SceneLayout(work).scan_plan)["stream"])
        work_dir = fileio.temporary_folder(stream, "render")
        (work_dir / "colour.png").write_bytes(b"\x89PNG half")

    def model_killed(spec, recipe_file, work):
        killed.append(fileio.atomic_path(SceneLayout(work).scene_model / "mesh.ply"))
        killed[-1].__enter__().write_bytes(b"ply\nhalf")
        return "killed"

    def relocaliser_leaving_a_temporary(spec, recipe_file, work):
        problem = stage_relocaliser(spec, recipe_file, work)
        killed.append(fileio.atomic_path(SceneLayout(work).relocaliser.with_name("notes.json")))
        killed[-1].__enter__().write_text("{")  # a writer killed after the stage's own outputs were whole
        return problem

    monkeypatch.setitem(stages.SCENE_STAGES, "render", render_then_killed)
    monkeypatch.setitem(stages.SCENE_STAGES, "model", model_killed)
    scene_b = tmp_path / "b" / "scenes" / spec.scene_id
    assert build.build_scene(spec, recipe_file, scene_b, STAGES).status == "failed"
    left = fileio.find_temporaries(partial_folder(scene_b))
    assert sorted(p.relative_to(partial_folder(scene_b)).parts[0] for p in left) == ["basis", "model"]
    assert not scene_b.exists()

    monkeypatch.setitem(stages.SCENE_STAGES, "model", stage_model)
    monkeypatch.setitem(stages.SCENE_STAGES, "relocaliser", relocaliser_leaving_a_temporary)
    assert build.build_scene(spec, recipe_file, scene_b, STAGES).status == "complete"
    assert all(not p.exists() for p in left)
    for scene in (scene_a, scene_b):
        assert verify_manifest(scene) == [] and fileio.find_temporaries(scene) == []
        assert not [p for p in scene.rglob(".*")]  # no temporaries, no stage markers: nothing hidden ships

    a, b = digests(scene_a), digests(scene_b)
    assert sorted(a) == sorted(b)
    assert {k for k in a if a[k] != b[k]} == set()
    assert {"model/mesh.ply", "model/points.ply", "relocaliser/model.npz"} <= set(a)
    # The world-driven map draws its candidate points by index: the same seed, the same sample.
    pools = [candidate_points(SceneLayout(s).scene_model / "points.ply", 4096, np.random.default_rng(5))
             for s in (scene_a, scene_b)]
    np.testing.assert_array_equal(*pools)
