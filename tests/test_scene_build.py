"""End-to-end scene building through Blender (subprocesses), on a tiny one-room recipe."""

from __future__ import annotations

import json
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
import yaml
from PIL import Image

from orchestrate.build import build_dataset, verify_dataset
from aclkit.fileio import read_mesh_ply, sha256_file
from aclkit.recipe import load_recipe, scene_specs
from aclkit.scene_format import SceneLayout, read_metadata, read_traversable_map, verify_manifest
from pipeline.traversable import clearance_by_rays

REPO = Path(__file__).resolve().parents[1]

TINY = {
    "name": "tiny",
    "description": "one small room for tests",
    "seed": 5,
    "splits": {"train": 1, "test": 0},
    "scene": {"rooms_min": 1, "rooms_max": 1, "area_min_m2": 18.0, "area_max_m2": 22.0, "area_mean_train_m2": 20.0,
              "area_mean_test_m2": 20.0, "texture_spacing_m": 0.04, "repetition": 1.0, "clutter": 0.5},
    "map": {"resolution_m": 0.05, "min_traversable_m2": 3.0},
    "render": {"width": 160, "height": 120, "focal_px": 120.0, "samples": 2},
}

BLEND_REPORT = r"""
import json, sys
import bpy
bpy.ops.wm.open_mainfile(filepath=sys.argv[1])
out = {"triangles": 0, "area_lights": 0, "kinds": {}, "color_sum": [0.0, 0.0, 0.0], "attributes": set()}
for ob in bpy.data.objects:
    if ob.type == "MESH":
        me = ob.data
        out["triangles"] += len(me.polygons)
        out["attributes"] |= {a.name for a in me.color_attributes}
        vals = [0.0] * (4 * len(me.vertices))
        me.color_attributes["Col"].data.foreach_get("color_srgb", vals)
        for c in range(3):
            out["color_sum"][c] += sum(vals[c::4])
        if "aclkit_kind" in ob:
            out["kinds"][ob["aclkit_kind"]] = out["kinds"].get(ob["aclkit_kind"], 0) + 1
    elif ob.type == "LIGHT" and ob.data.type == "AREA":
        out["area_lights"] += 1
out["attributes"] = sorted(out["attributes"])
out["engine"] = bpy.context.scene.render.engine
print("REPORT " + json.dumps(out))
"""


def _build_cli(recipe: Path, scene_id: str, seed: int, out: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pipeline.build_scene", "--recipe", str(recipe), "--scene-id", scene_id,
                           "--split", "train", "--seed", str(seed), "--out", str(out)],
                          capture_output=True, text=True, cwd=REPO, timeout=300)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """The tiny dataset built through orchestrate.build, plus CLI rebuilds with the same and another seed."""
    root = tmp_path_factory.mktemp("tiny")
    recipe_file = root / "tiny.yaml"
    recipe_file.write_text(yaml.safe_dump(TINY))
    results = build_dataset(recipe_file, root / "data", stages=("scene",))  # the later stages are other issues
    (spec,) = scene_specs(load_recipe(recipe_file))
    again = _build_cli(recipe_file, spec.scene_id, spec.seed, root / "again")
    other = _build_cli(recipe_file, spec.scene_id, spec.seed + 1, root / "other")
    return {"root": root, "recipe": recipe_file, "results": results, "spec": spec,
            "layout": SceneLayout(root / "data" / "scenes" / spec.scene_id), "again": again, "other": other}


@pytest.mark.blender
def test_dataset_complete_with_every_output(tiny):
    assert [r.status for r in tiny["results"]] == ["complete"], tiny["results"]
    assert verify_dataset(tiny["root"] / "data") == []
    lay = tiny["layout"]
    for p in (lay.blend, lay.mesh, lay.mitsuba_scene, lay.traversable_map, lay.traversable_map.with_suffix(".png"),
              lay.preview, lay.metadata, lay.manifest):
        assert p.is_file(), p
    with Image.open(lay.preview) as im:
        assert im.size[0] > 200 and im.size[1] > 100


@pytest.mark.blender
def test_metadata_records_seed_attempts_and_statistics(tiny):
    meta = read_metadata(tiny["layout"])
    spec = tiny["spec"]
    assert meta.split == "train" and meta.recipe == "tiny" and meta.rooms == 1
    attempts = meta.statistics["attempts"]
    assert attempts[0]["seed"] == spec.seed and attempts[-1]["rejected"] is None
    assert meta.seed == attempts[-1]["seed"] and meta.statistics["requested_seed"] == spec.seed
    assert all(a["rejected"] for a in attempts[:-1])
    assert TINY["scene"]["area_min_m2"] * 0.97 <= meta.area_m2 <= TINY["scene"]["area_max_m2"] * 1.03
    _, faces, _ = read_mesh_ply(tiny["layout"].mesh)
    assert meta.statistics["triangles"] == len(faces)
    assert 0.0 <= meta.statistics["textureless_wall_fraction"] <= 1.0
    assert sum(meta.object_counts.values()) > 0


@pytest.mark.blender
def test_scene_yaml_records_every_room_s_footprint_for_the_scan(tiny):
    """scene.yaml holds each room's floor (rectangles, outline, function); the scan stage reads it there."""
    from aclkit.recipe import ScanParams
    from pipeline.basis_scan import scene_rooms

    lay = tiny["layout"]
    meta = read_metadata(lay)
    assert len(meta.room_footprints) == meta.rooms == 1
    (fp,) = meta.room_footprints
    assert fp.function == meta.statistics["room_programs"][0] and fp.function in fp.name
    x, y = np.asarray(fp.polygon, float).T
    area = 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
    assert area == pytest.approx(sum((r[2] - r[0]) * (r[3] - r[1]) for r in fp.rectangles), rel=1e-6)
    assert area == pytest.approx(fp.area_m2, abs=1e-3) and area <= meta.area_m2 + 1e-3
    tmap = read_traversable_map(lay.traversable_map)
    free_xy = tmap.cell_to_world(np.argwhere(tmap.free))
    inside = np.zeros(len(free_xy), bool)
    for x0, y0, x1, y1 in fp.rectangles:
        inside |= (free_xy[:, 0] >= x0) & (free_xy[:, 0] <= x1) & (free_xy[:, 1] >= y0) & (free_xy[:, 1] <= y1)
    assert inside.all()  # the free space lies on the recorded floor
    rooms = scene_rooms(lay, tmap, ScanParams())
    assert rooms.source == "scene.yaml" and rooms.names == [fp.name]


@pytest.mark.blender
def test_same_seed_gives_identical_mesh_bytes(tiny):
    assert tiny["again"].returncode == 0, tiny["again"].stderr[-2000:]
    assert verify_manifest(tiny["root"] / "again") == []
    again = SceneLayout(tiny["root"] / "again")
    assert sha256_file(again.mesh) == sha256_file(tiny["layout"].mesh)
    assert sha256_file(again.traversable_map.with_suffix(".png")) == sha256_file(tiny["layout"].traversable_map.with_suffix(".png"))
    other = SceneLayout(tiny["root"] / "other")
    assert tiny["other"].returncode == 0, tiny["other"].stderr[-2000:]
    assert sha256_file(other.mesh) != sha256_file(tiny["layout"].mesh)


@pytest.mark.blender
def test_blend_holds_the_exported_mesh_lights_and_objects(tiny):
    lay = tiny["layout"]
    proc = subprocess.run([sys.executable, "-c", BLEND_REPORT, str(lay.blend)], capture_output=True, text=True, timeout=120)
    line = next(ln for ln in proc.stdout.splitlines() if ln.startswith("REPORT "))
    report = json.loads(line[len("REPORT "):])
    _, faces, colors = read_mesh_ply(lay.mesh)
    meta = read_metadata(lay)
    assert report["triangles"] == len(faces)
    assert report["area_lights"] == meta.statistics["lights"] > 0
    assert report["attributes"] == ["Col"] and report["engine"] == "CYCLES"
    assert Counter(report["kinds"]) == Counter(meta.object_counts)
    # Blender's byte colour attribute holds the PLY's sRGB colours.
    assert np.allclose(report["color_sum"], colors.astype(np.float64).sum(0) / 255.0, rtol=1e-5)


@pytest.mark.blender
def test_exported_mesh_opens_in_open3d_and_renders_in_mitsuba(tiny):
    from aclkit.runtime import import_mitsuba

    lay = tiny["layout"]
    mesh = o3d.io.read_triangle_mesh(str(lay.mesh))
    meta = read_metadata(lay)
    assert len(mesh.triangles) == meta.statistics["triangles"] and mesh.has_vertex_colors()
    mi = import_mitsuba("llvm_ad_rgb")
    scene = mi.load_file(str(lay.mitsuba_scene))
    lo, hi = np.array(meta.bounds_min), np.array(meta.bounds_max)
    centre = (lo + hi) / 2
    sensor = mi.load_dict({"type": "perspective", "fov": 70,
                           "to_world": mi.ScalarTransform4f().look_at(origin=[centre[0], centre[1], 1.0],
                                                                      target=[hi[0], centre[1], 1.0], up=[0, 0, 1]),
                           "film": {"type": "hdrfilm", "width": 32, "height": 24}})
    img = np.array(mi.render(scene, sensor=sensor, spp=8))
    assert np.isfinite(img).all() and img.mean() > 0.02  # lit by the ceiling emitters


@pytest.mark.blender
def test_traversable_map_consistent_with_exported_mesh(tiny):
    lay = tiny["layout"]
    tmap = read_traversable_map(lay.traversable_map)
    v, f, _ = read_mesh_ply(lay.mesh)
    recipe = load_recipe(tiny["recipe"])
    assert tmap.resolution == recipe.map.resolution_m
    heights = np.linspace(recipe.map.step_height_m + 0.01, recipe.map.body_height_m - 0.01, 6)
    dist = clearance_by_rays(tmap, v, f, heights, np.random.Generator(np.random.PCG64(0)))
    assert len(dist) > 100 and dist.min() >= recipe.map.agent_radius_m
    assert float(tmap.free.sum()) * tmap.resolution ** 2 >= recipe.map.min_traversable_m2


def test_build_fails_without_manifest_when_every_attempt_is_rejected(tmp_path):
    strict = dict(TINY, map={"resolution_m": 0.05, "min_traversable_m2": 1000.0}, scene=dict(TINY["scene"], max_attempts=2))
    recipe = tmp_path / "strict.yaml"
    recipe.write_text(yaml.safe_dump(strict))
    proc = _build_cli(recipe, "strict-train-00", 1, tmp_path / "scene")
    assert proc.returncode == 1
    assert "no acceptable scene in 2 attempts" in proc.stderr
    assert not (tmp_path / "scene" / "manifest.json").exists()
