"""The Blender add-on (blender_addon/): registration, saved properties, reports, and outputs equal to the command line.

Blender runs in subprocesses (tests/addon_session.py); the add-on's stages run
in worker processes of their own. The reference is the command-line pipeline
itself: ``aclkit dataset`` (what ``make dataset`` runs) on a one-scene recipe.
Files the command line itself does not write byte-identically twice (the
.blend, the fused model's vertex order, timings) are compared by content.
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
import yaml

from aclkit import fileio
from orchestrate.build import verify_dataset
from aclkit.recipe import load_recipe, scene_specs
from aclkit.scene_format import SceneLayout, list_frames, read_metadata, read_traversable_map

REPO = Path(__file__).resolve().parents[1]
SESSION = REPO / "tests" / "addon_session.py"

# One small room, 96x72 frames and a low coverage target keep every stage quick.
RECIPE = {
    "name": "addontiny",
    "description": "one small room for the add-on tests",
    "seed": 5,
    "splits": {"train": 1, "test": 0},
    "scene": {"rooms_min": 1, "rooms_max": 1, "area_min_m2": 18.0, "area_max_m2": 22.0, "area_mean_train_m2": 20.0,
              "area_mean_test_m2": 20.0, "texture_spacing_m": 0.04, "repetition": 1.0, "clutter": 0.5},
    "map": {"resolution_m": 0.05, "min_traversable_m2": 3.0},
    "scan": {"coverage_target": 0.3},
    "render": {"width": 96, "height": 72, "focal_px": 72.0, "samples": 2},
}
# The stages compared with the command line: the Blender ones (scene, render), one in pure Python (scan) and two
# that load the heavy bundled libraries (model: Open3D, relocaliser: numba). The other stages of make dataset
# take minutes on this machine; the zip test imports every stage's module on the bundled wheels.
STAGES = "scene,scan,render,model,relocaliser"
SCENE_ID = "addontiny-train-00"
# Outputs whose bytes vary between two runs of the command line itself.
BY_CONTENT = {"scene.blend", "model/mesh.ply", "model/points.ply", "relocaliser/info.json", "manifest.json"}
# Records of how a run went, not of the scene: make dataset writes the stages' timings (orchestrate.build.BUILD_TIMES),
# the add-on's jobs do not time their stages.
RUN_RECORDS = {"build.json"}


def _module(name: str):
    """A bpy-free module of the add-on, loaded by path (importing the package would import bpy here)."""
    key = f"addon_{name}"
    if key not in sys.modules:
        spec = importlib.util.spec_from_file_location(key, REPO / "blender_addon" / f"{name}.py")
        mod = importlib.util.module_from_spec(spec)
        sys.modules[key] = mod  # dataclasses look their module up while the class is made
        spec.loader.exec_module(mod)
    return sys.modules[key]


def session(scenario: str, args: dict, tmp: Path, python: list[str] | None = None, env: dict | None = None,
            timeout: float = 900) -> dict:
    """Run one scenario of addon_session.py in a fresh Blender (bpy) process; its JSON report."""
    args_file = tmp / f"{scenario}-{time.monotonic_ns()}.json"
    args_file.write_text(json.dumps(args))
    cmd = (python or [sys.executable]) + [str(SESSION), scenario, str(args_file)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=tmp,
                          env={**os.environ, **(env or {})})
    line = next((ln for ln in reversed(proc.stdout.splitlines()) if ln.startswith("ADDON_REPORT ")), None)
    assert line is not None, f"no report (exit {proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    report = json.loads(line[len("ADDON_REPORT "):])
    assert report["ok"], report.get("traceback", report)
    report["_stdout"] = proc.stdout
    return report


# ------------------------------------------------------------------ reference and comparison


@pytest.fixture(scope="module")
def tmp(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("addon")


@pytest.fixture(scope="module")
def recipe_file(tmp) -> Path:
    path = tmp / "addontiny.yaml"
    path.write_text(yaml.safe_dump(RECIPE))
    return path


@pytest.fixture(scope="module")
def reference(tmp, recipe_file) -> Path:
    """``aclkit dataset`` (what ``make dataset`` runs) on the recipe: the command-line pipeline's dataset folder."""
    out = tmp / "reference"
    proc = subprocess.run([sys.executable, "-c", "import sys; from orchestrate.cli import main; sys.exit(main())",
                           "dataset", "--recipe", str(recipe_file), "--out", str(out), "--stages", STAGES],
                          capture_output=True, text=True, timeout=900, cwd=REPO)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert verify_dataset(out) == []
    return out


def blend_digests(paths: list[Path], tmp: Path) -> list[dict]:
    report = session("blend_digest", {"blends": [str(p) for p in paths]}, tmp)
    return [report[str(p)] for p in paths]


def _model_rows(path: Path) -> np.ndarray:
    import open3d as o3d

    if path.name == "points.ply":
        pc = o3d.io.read_point_cloud(str(path))
        rows = np.c_[np.asarray(pc.points), np.asarray(pc.colors)]
    else:
        mesh = o3d.io.read_triangle_mesh(str(path))
        v = np.asarray(mesh.vertices)
        tri = np.sort(v[np.asarray(mesh.triangles)].reshape(-1, 9), axis=0)  # triangles as coordinate rows
        rows = np.r_[np.c_[v, np.asarray(mesh.vertex_colors)], tri[:, :6]] if len(tri) else v
    return rows[np.lexsort(rows.T[::-1])]


def _without_timings(data):
    if isinstance(data, dict):
        return {k: _without_timings(v) for k, v in data.items() if k != "seconds"}
    return data


def compare_scene_folders(a: Path, b: Path, tmp: Path) -> list[str]:
    """Differences between two scene folders beyond what two command-line runs differ by."""
    files_a = {p.relative_to(a).as_posix() for p in a.rglob("*") if p.is_file()} - RUN_RECORDS
    files_b = {p.relative_to(b).as_posix() for p in b.rglob("*") if p.is_file()} - RUN_RECORDS
    problems = [f"only in {a}: {sorted(files_a - files_b)}"] if files_a - files_b else []
    problems += [f"only in {b}: {sorted(files_b - files_a)}"] if files_b - files_a else []
    differing = sorted(f for f in files_a & files_b if fileio.sha256_file(a / f) != fileio.sha256_file(b / f))
    problems += [f"{f}: bytes differ" for f in differing if f not in BY_CONTENT]
    if "scene.blend" in differing:
        da, db = blend_digests([a / "scene.blend", b / "scene.blend"], tmp)
        if da != db:
            problems.append("scene.blend: different content")
    for f in ("model/mesh.ply", "model/points.ply"):
        if f in differing and not np.array_equal(_model_rows(a / f), _model_rows(b / f)):
            problems.append(f"{f}: different vertices or triangles")
    if "relocaliser/info.json" in differing and \
            _without_timings(fileio.read_json(a / "relocaliser/info.json")) != \
            _without_timings(fileio.read_json(b / "relocaliser/info.json")):
        problems.append("relocaliser/info.json: different beyond the timing")
    ma, mb = fileio.read_json(a / "manifest.json"), fileio.read_json(b / "manifest.json")
    if {k: v for k, v in ma.items() if k != "files"} != {k: v for k, v in mb.items() if k != "files"}:
        problems.append("manifest.json: different stages or fields")
    listed_a, listed_b = set(ma["files"]) - RUN_RECORDS, set(mb["files"]) - RUN_RECORDS
    if listed_a != listed_b or any(ma["files"][f] != mb["files"][f] for f in listed_a
                                   if f not in BY_CONTENT and f in listed_b):
        problems.append("manifest.json: different file list or checksums")
    return problems


@pytest.fixture(scope="module")
def addon_run(tmp, recipe_file, reference) -> dict:
    """The panel's five actions in order, from a source checkout, on the same recipe."""
    out, reports = tmp / "addon-out", tmp / "addon-report"
    report = session("pipeline", {"mode": "source", "recipe": str(recipe_file), "out": str(out),
                                  "report_dir": str(reports), "export_stages": STAGES}, tmp)
    return {"report": report, "out": out, "reports": reports}


# ------------------------------------------------------------------ registration, properties, reports


@pytest.mark.blender
def test_register_and_unregister_cleanly_twice(tmp):
    report = session("register", {}, tmp)
    assert not any(report["before"]["types"].values())
    assert len(report["cycles"]) == 2
    for cycle in report["cycles"]:
        on, off = cycle["on"], cycle["off"]
        assert all(on["types"].values()), on["types"]
        assert on["scene_prop"] and on["wm_prop"] and on["poll"] and on["recipe"] == "mini"
        assert not any(off["types"].values()) and not off["scene_prop"] and not off["wm_prop"], off
        assert cycle["sys_path_same"]
    assert "Traceback" not in report["_stdout"]


@pytest.mark.blender
def test_panel_draws_every_control_in_each_state(tmp):
    draws = session("draw_panel", {}, tmp)["draws"]
    idle = draws["idle"]
    props = {e[1] for e in idle if e[0] == "prop"}
    assert {"recipe", "seed", "split", "index", "rooms_min", "rooms_max", "area_min_m2", "area_max_m2",
            "area_mean_train_m2", "textureless_wall_fraction", "repetition", "clutter", "output_dir",
            "export_stages"} <= props
    ops = [e[1] for e in idle if e[0] == "operator"]
    assert ops == ["aclkit.load_recipe", "aclkit.generate_scene", "aclkit.show_traversable_map", "aclkit.plan_scan",
                   "aclkit.render_basis", "aclkit.export_scene"]
    assert ["label", "mini-train-00 (seed %d)" % scene_specs(load_recipe("mini"))[0].seed] in idle  # JSON: lists
    assert any(e[0] == "label" and "coverage 61.0 %" in e[1] for e in draws["results"])
    running = draws["running"]
    assert ["progress", 0.5, "working"] in running and ["operator", "aclkit.cancel", None] in running


@pytest.mark.blender
def test_knob_defaults_are_the_mini_recipe(tmp):
    knobs = _module("knobs")
    report = session("defaults", {}, tmp)
    assert report["values"] == pytest.approx(knobs.knob_values(load_recipe("mini")), rel=1e-6)
    # Blender's single-precision floats resolve to the recipe itself, not to a neighbour of it.
    assert report["resolved_equals_mini"], report["resolved_diff"]


PERSISTED = {"seed": 77, "split": "test", "index": 1, "rooms_min": 2, "rooms_max": 3, "area_min_m2": 31.5,
             "area_max_m2": 64.25, "area_mean_train_m2": 40.1, "area_mean_test_m2": 44.7,
             "textureless_wall_fraction": 0.35, "repetition": 0.15, "clutter": 0.85, "name": "panel-test",
             "output_dir": "/tmp/aclkit-addon-persist", "scene_id": "panel-test-test-01", "scan_keyframes": 12,
             "scan_coverage": 0.625}


@pytest.mark.blender
def test_properties_persist_in_a_saved_blend(tmp):
    blend = tmp / "persist.blend"
    session("persist_save", {"mode": "source", "blend": str(blend), "values": PERSISTED}, tmp)
    report = session("persist_open", {"mode": "source", "blend": str(blend), "values": PERSISTED}, tmp)
    assert report["recipe"] == "acl-synthetic"
    for key, value in PERSISTED.items():
        got = report["values"][key]
        assert got == (pytest.approx(value, rel=1e-6) if isinstance(value, float) else value), key
    # The saved knobs resolve to the decimals that were typed, despite Blender's single-precision floats.
    assert report["resolved"] == {"name": "panel-test", "seed": 77, "repetition": 0.15, "clutter": 0.85,
                                  "area_mean_test_m2": 44.7, "textureless_wall_fraction": 0.35}


@pytest.mark.blender
def test_invalid_knobs_and_unwritable_folders_are_reports(tmp):
    blocker = tmp / "a-file"
    blocker.write_text("not a folder")
    out = tmp / "errors-out"
    r = session("errors", {"mode": "source", "out": str(out), "unwritable": str(blocker / "sub"),
                           "foreign": str(tmp / "foreign-dataset")}, tmp)
    expected = {"rooms": "Rooms min (scene.rooms_min)", "area_mean": "Mean area (train) (scene.area_mean_train_m2)",
                "index": "Scene: the recipe has 1 train scene(s)", "name": "Name:", "recipe": "Recipe:",
                "unwritable": "is not writable", "map_first": "Generate scene first",
                "load_bad_recipe": "recipe file not found", "stages": "Stages: must start with 'scene'",
                "foreign": "holds a dataset of a different recipe"}
    for case, text in expected.items():
        assert r[case]["result"] == ["CANCELLED"], (case, r[case])
        assert r[case]["error"] and text in r[case]["error"], (case, r[case]["error"])
        assert "Traceback" not in r[case]["error"]
    assert "Traceback" not in r["_stdout"]
    assert r["out_listing"] == [], "invalid knobs must not start writing anything"
    assert not [n for n in r["foreign_listing"] if n.endswith(".partial")], "refused before any stage ran"


# ------------------------------------------------------------------ each action against the command line


@pytest.mark.blender
def test_generate_builds_the_cli_scene_in_the_open_file(addon_run, reference):
    r = addon_run["report"]["generate"]
    assert r["result"] == ["FINISHED"] and r["scene_id"] == SCENE_ID, r
    ref = SceneLayout(reference / "scenes" / SCENE_ID)
    # The work folder Generate wrote holds the command line's scene-stage files, byte for byte.
    for rel in ("mesh/scene.ply", "mesh/scene.xml", "maps/traversable.yaml", "maps/traversable.png", "preview.png",
                "scene.yaml"):
        assert r["files"][rel] == fileio.sha256_file(ref.root / rel), rel
    work = Path(r["scene_dir"])
    assert work.name == f".{SCENE_ID}.partial" and (work.parent.parent / "recipe.yaml").read_bytes() == \
        (reference / "recipe.yaml").read_bytes()
    # What is in the open file is that scene: every triangle, colour, light and object.
    _, faces, colors = fileio.read_mesh_ply(ref.mesh)
    meta = read_metadata(ref)
    in_file = r["in_file"]
    assert in_file["triangles"] == len(faces)
    assert in_file["area_lights"] == meta.statistics["lights"] > 0
    assert in_file["kinds"] == meta.object_counts
    assert np.allclose(in_file["color_sum"], colors.astype(np.float64).sum(0) / 255.0, rtol=1e-5)
    assert f"aclkit {SCENE_ID}" in in_file["collections"]
    assert addon_run["report"]["generate_again"]["in_file"] == in_file  # replaced, not added twice


@pytest.mark.blender
def test_traversable_map_overlay_is_the_map(addon_run, reference):
    r = addon_run["report"]
    assert r["map"]["result"] == ["FINISHED"] and r["map"]["visible"] and not r["map_toggle"]["visible"]
    ref = SceneLayout(reference / "scenes" / SCENE_ID)
    tmap = read_traversable_map(ref.traversable_map)
    v = np.load(addon_run["reports"] / "map_vertices.npy").astype(np.float64).reshape(-1, 4, 3)
    assert len(v) == r["map"]["polygons"]
    assert np.allclose(v[..., 2], read_metadata(ref).statistics["map_floor_z"] + 0.02, atol=1e-6)
    mask = np.zeros_like(tmap.free)
    h = tmap.free.shape[0]
    for quad in v:
        c0, c1 = np.rint((quad[:, 0].min() - tmap.origin[0]) / tmap.resolution), \
            np.rint((quad[:, 0].max() - tmap.origin[0]) / tmap.resolution)
        row = h - 1 - int(np.rint((quad[:, 1].min() - tmap.origin[1]) / tmap.resolution))
        assert not mask[row, int(c0):int(c1)].any(), "quads overlap"
        mask[row, int(c0):int(c1)] = True
    assert np.array_equal(mask, tmap.free)


@pytest.mark.blender
def test_plan_scan_shows_the_cli_scan_and_its_coverage(addon_run, reference):
    r = addon_run["report"]["plan"]
    assert r["result"] == ["FINISHED"], r
    ref = SceneLayout(reference / "scenes" / SCENE_ID)
    plan = fileio.read_json(ref.scan_plan)
    poses = np.load(addon_run["reports"] / "camera_poses.npy")
    want = np.array([k["world_from_cam"] for k in plan["keyframes"]])
    assert r["camera_names"] == [k["name"] for k in plan["keyframes"]]
    assert np.allclose(poses, want, atol=1e-5)
    assert np.allclose(np.load(addon_run["reports"] / "curve_points.npy"), want[:, :3, 3], atol=1e-5)
    assert r["lens"] == pytest.approx(RECIPE["render"]["focal_px"] * 36.0 / RECIPE["render"]["width"])
    assert r["resolution"] == [RECIPE["render"]["width"], RECIPE["render"]["height"]]
    assert r["keyframes"] == len(plan["keyframes"]) and r["coverage"] == pytest.approx(plan["coverage"], rel=1e-6)
    assert f"coverage {100 * plan['coverage']:.1f} %" in r["status"]


@pytest.mark.blender
def test_render_writes_the_cli_basis_stream(addon_run, reference):
    r = addon_run["report"]["render"]
    assert r["result"] == ["FINISHED"], r
    plan = fileio.read_json(SceneLayout(reference / "scenes" / SCENE_ID).scan_plan)
    assert r["frames"] == len(plan["keyframes"])
    for name in (plan["stream"], plan["sparse_stream"]):
        ref_stream = reference / "scenes" / SCENE_ID / "basis" / name
        got = Path(addon_run["report"]["export"]["exported"]) / "basis" / name
        for f in sorted(ref_stream.iterdir()):
            assert (got / f.name).read_bytes() == f.read_bytes(), f.name


@pytest.mark.blender
def test_export_writes_what_make_dataset_writes(addon_run, reference, tmp):
    r = addon_run["report"]
    assert r["export"]["result"] == ["FINISHED"], r["export"]
    out = addon_run["out"]
    exported = Path(r["export"]["exported"])
    assert exported == out / "scenes" / SCENE_ID and r["export"]["scene_dir"] == str(exported)
    assert compare_scene_folders(exported, reference / "scenes" / SCENE_ID, tmp) == []
    for name in ("recipe.yaml", "splits.yaml"):
        assert (out / name).read_bytes() == (reference / name).read_bytes(), name
    assert verify_dataset(out) == []  # the dataset manifest too: every scene of the recipe is complete
    dm, rm = fileio.read_json(out / "manifest.json"), fileio.read_json(reference / "manifest.json")
    assert {k: v for k, v in dm.items() if k != "files"} == {k: v for k, v in rm.items() if k != "files"}
    assert not list((out / ".aclkit-work").rglob(f".{SCENE_ID}.partial"))  # moved, not copied
    assert r["export_again"]["result"] == ["FINISHED"]


# ------------------------------------------------------------------ cancelling


def _render_workspace(reference: Path, tmp: Path, out: Path):
    """A work folder whose scene stage is done (the reference's files), as a resumed make dataset has it.

    Its recipe renders 192x144 frames, long enough to cancel between two of them.
    """
    import shutil

    jobs, knobs = _module("jobs"), _module("knobs")
    larger = dict(RECIPE, render=dict(RECIPE["render"], width=192, height=144, focal_px=144.0))
    recipe_file = tmp / "addontiny-192.yaml"
    recipe_file.write_text(yaml.safe_dump(larger))
    recipe = load_recipe(recipe_file)
    ws = jobs.Workspace(out, recipe, scene_specs(recipe)[0], knobs.digest(recipe))
    ws.prepare()
    shutil.copytree(reference / "scenes" / SCENE_ID, ws.work, ignore=shutil.ignore_patterns(
        "basis", "model", "qa", "relocaliser", "manifest.json"))
    jobs.marker(ws.work, "scene").touch()
    return jobs, ws


def _command(job_file: Path) -> list[str]:
    boot = (f"import runpy, sys; runpy.run_path({str(REPO / 'blender_addon' / 'worker.py')!r})['main']"
            "(sys.argv[-1])")
    return [sys.executable, "-c", boot, str(job_file)]


@pytest.mark.blender
def test_cancelled_render_leaves_no_half_written_scene_and_resumes(reference, tmp):
    jobs, ws = _render_workspace(reference, tmp, tmp / "cancel-render")
    job = jobs.StageJob(ws, jobs.stages_through("render"), _command, list(sys.path), [str(REPO)]).start()
    assert job.todo == ["scan", "render"]
    deadline = time.monotonic() + 600
    while job.poll().state == "running" and not (job.index == 1 and job.stage_fraction > 0):  # a frame is written
        assert time.monotonic() < deadline
        time.sleep(0.02)
    assert job.progress.state == "running" and "frame" in job.progress.text
    job.cancel()
    assert job.progress.state == "cancelled"
    assert not ws.exported.exists() and not (ws.out / "scenes").exists(), "no scene folder under its final name"
    dense = ws.work / "basis" / "seq-50cm-60deg"
    names = list_frames(dense)
    plan = fileio.read_json(SceneLayout(ws.work).scan_plan)
    assert 1 <= len(names) < len(plan["keyframes"])
    kept = {f.name: f.read_bytes() for f in dense.iterdir() if f.name.split(".")[0] in names}
    for n in names:  # a frame exists when its pose does, and then it is whole
        assert all((dense / f"{n}.{k}").is_file() for k in ("color.png", "depth.exr", "depth.png", "pose.txt"))
    assert not [p for p in ws.work.rglob(".*") if not p.name.startswith(".stage-")], "temporaries left behind"
    assert jobs.marker(ws.work, "scan").exists() and not jobs.marker(ws.work, "render").exists()
    # Rendering again resumes: the frames already written stay, the others are added.
    job = jobs.StageJob(ws, jobs.stages_through("render"), _command, list(sys.path), [str(REPO)]).start()
    assert job.wait().state == "done", job.progress.problem
    assert list_frames(dense) == [k["name"] for k in plan["keyframes"]]
    assert all((dense / name).read_bytes() == data for name, data in kept.items())
    assert jobs.marker(ws.work, "render").exists()


@pytest.mark.blender
def test_cancelled_generate_removes_the_unfinished_scene(recipe_file, tmp):
    jobs, knobs = _module("jobs"), _module("knobs")
    recipe = load_recipe(recipe_file)
    ws = jobs.Workspace(tmp / "cancel-generate", recipe, scene_specs(recipe)[0], knobs.digest(recipe))
    job = jobs.StageJob(ws, jobs.stages_through("scene"), _command, list(sys.path), [str(REPO)]).start()
    deadline = time.monotonic() + 120
    while job.poll().state == "running" and not ws.work.exists():  # the builder has started writing
        assert time.monotonic() < deadline
        time.sleep(0.05)
    job.cancel()
    assert job.progress.state == "cancelled"
    assert not ws.work.exists() and not ws.exported.exists()


# ------------------------------------------------------------------ make addon: the installable zip


@pytest.fixture(scope="module")
def addon_zip(tmp) -> Path:
    """``make addon``'s build, into a scratch folder (wheels come from the build cache, else the registry)."""
    out = tmp / "aclkit-addon.zip"
    proc = subprocess.run([sys.executable, str(REPO / "blender_addon" / "build_addon.py"), "--out", str(out),
                           "--stage-dir", str(tmp / "addon-stage")], capture_output=True, text=True, timeout=1200,
                          cwd=REPO)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    return out


def _blender_like_python(tmp: Path) -> tuple[list[str], Path]:
    """This interpreter without its site-packages (``-S``), given only what Blender's Python has.

    That is bpy, numpy and what the bpy wheel requires (Blender ships those
    with its Python), linked into a folder put on PYTHONPATH: everything else
    a stage imports must come from the extension's wheels.
    """
    import importlib.metadata as md
    import re

    site = tmp / "blender-site"
    site.mkdir(exist_ok=True)
    names = {"bpy", "numpy"} | {re.split(r"[ ;<>=!~\[]", r, maxsplit=1)[0] for r in md.requires("bpy") or []}
    for name in names:
        dist = md.distribution(name)
        for top in {f.parts[0] for f in dist.files or [] if f.parts[0] not in ("..", "bin")}:
            src = Path(dist.locate_file(top))
            if src.exists() and not (site / top).exists():
                (site / top).symlink_to(src)
    return [sys.executable, "-S"], site


@pytest.mark.blender
def test_addon_zip_installs_offline_and_runs_every_stage_on_its_own_wheels(addon_zip, reference, recipe_file, tmp):
    with zipfile.ZipFile(addon_zip) as z:
        names = set(z.namelist())
        manifest = z.read("blender_manifest.toml").decode()
    import tomllib

    m = tomllib.loads(manifest)
    assert m["id"] == "aclkit" and m["platforms"] and m["wheels"]
    assert all(w.removeprefix("./") in names for w in m["wheels"]), "every listed wheel is in the zip"
    assert not any("numpy-" in w for w in m["wheels"]), "Blender's own numpy is not replaced"
    for f in ("__init__.py", "worker.py", "vendor/orchestrate/build.py", "vendor/pipeline/build_scene.py",
              "vendor/policy/scene/renderer.py", "vendor/datasets/recipes/mini.yaml"):
        assert f in names, f
    python, site = _blender_like_python(tmp)
    user = tmp / "blender-user"
    out, reports = tmp / "installed-out", tmp / "installed-report"
    report = session("pipeline", {"mode": "installed", "zip": str(addon_zip), "recipe": str(recipe_file),
                                  "out": str(out), "report_dir": str(reports), "steps": ["generate", "export"],
                                  "export_stages": STAGES, "import_stage_modules": True,
                                  "report_modules": ["aclkit", "open3d", "mitsuba", "numba"]},
                     tmp, python=python,
                     env={"BLENDER_USER_RESOURCES": str(user), "PYTHONNOUSERSITE": "1", "PYTHONPATH": str(site)})
    assert report["addon"] == "bl_ext.user_default.aclkit"
    assert report["export"]["result"] == ["FINISHED"], report["export"]
    wheel_site = user / "extensions" / ".local" / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}"
    assert (wheel_site / "site-packages" / "open3d").is_dir(), "Blender unpacked the bundled wheels"
    assert report["modules"]["open3d"].startswith(str(wheel_site)), report["modules"]
    assert report["modules"]["aclkit"].startswith(str(user)), report["modules"]
    assert compare_scene_folders(out / "scenes" / SCENE_ID, reference / "scenes" / SCENE_ID, tmp) == []
    # Every make-dataset stage, not only those run above, imports on the bundled wheels alone.
    assert report["stage_modules"] and all(v == "ok" for v in report["stage_modules"].values()), \
        report["stage_modules"]
