"""The dataset driver (resume, failure, missing stages) and the command line."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest
import yaml

from aclkit import stages
from aclkit import fileio
from orchestrate import build, cli
from pipeline import stages as pipeline_stages
from aclkit.scene_format import is_complete, read_build_failure

FAKE_BUILDER = textwrap.dedent('''
    """A stand-in scene builder for driver tests: writes a scene, optionally dies half-way."""
    import argparse, os, sys
    from pathlib import Path
    from aclkit import fileio
    from aclkit.scene_format import SceneLayout, SceneMetadata, write_metadata, write_manifest
    p = argparse.ArgumentParser()
    for a in ("--recipe", "--scene-id", "--split", "--seed", "--out"):
        p.add_argument(a)
    a = p.parse_args()
    layout = SceneLayout(Path(a.out))
    write_metadata(layout, SceneMetadata(a.scene_id, int(a.seed), "t", "fake", split=a.split))
    log = Path(os.environ["FAKE_BUILDER_LOG"])
    log.write_text(log.read_text() + a.scene_id + "\\n" if log.exists() else a.scene_id + "\\n")
    if a.scene_id in os.environ.get("FAKE_BUILDER_DIE", ""):
        sys.exit(9)  # killed before the manifest
    write_manifest(layout.root)
''')


@pytest.fixture
def fake_builder(tmp_path, monkeypatch):
    mod_dir = tmp_path / "mods"
    mod_dir.mkdir()
    (mod_dir / "fake_builder.py").write_text(FAKE_BUILDER)
    monkeypatch.setattr(pipeline_stages, "SCENE_BUILDER", "fake_builder")
    monkeypatch.setenv("PYTHONPATH", f"{mod_dir}")
    monkeypatch.setenv("FAKE_BUILDER_LOG", str(tmp_path / "calls.log"))
    sys.path.insert(0, str(mod_dir))  # for require_stage's find_spec in this process
    yield tmp_path / "calls.log"
    sys.path.remove(str(mod_dir))


def recipe_file(tmp_path, train=2, test=1):
    p = tmp_path / "tiny.yaml"
    p.write_text(yaml.safe_dump({"name": "tiny", "seed": 3, "splits": {"train": train, "test": test}}))
    return p


def test_missing_generator_fails_clearly_after_writing_the_scene_list(tmp_path, monkeypatch, caplog):
    monkeypatch.setattr(pipeline_stages, "SCENE_BUILDER", "pipeline.no_such_stage")
    out = tmp_path / "data"
    code = cli.main(["dataset", "--recipe", "mini", "--out", str(out)])
    assert code == 3
    assert "not implemented yet" in caplog.text
    splits = fileio.read_yaml(out / "splits.yaml")
    assert splits == {"train": ["mini-train-00"], "val": [], "test": ["mini-test-00"]}
    assert not (out / "scenes").exists() and not (out / "manifest.json").exists()


def test_build_resumes_and_never_marks_a_killed_scene_complete(tmp_path, fake_builder, monkeypatch):
    out = tmp_path / "data"
    monkeypatch.setenv("FAKE_BUILDER_DIE", "tiny-train-01")
    results = build.build_dataset(recipe_file(tmp_path), out, stages=("scene",))
    assert [r.status for r in results] == ["complete", "failed", "complete"]
    assert "exit 9" in results[1].detail
    assert not (out / "scenes" / "tiny-train-01").exists()  # the partial folder never gets the final name
    assert not (out / "manifest.json").exists()  # the dataset is not complete
    # A failed first stage leaves nothing of the scene, only the record of why (for the reports).
    failure = read_build_failure(out / "scenes" / "tiny-train-01")
    assert failure.startswith("scene: ") and "exit 9" in failure, failure
    assert [p.name for p in (out / "scenes" / ".tiny-train-01.partial").iterdir()] == ["build_failure.json"]

    monkeypatch.delenv("FAKE_BUILDER_DIE")
    results = build.build_dataset(recipe_file(tmp_path), out, stages=("scene",))
    assert [r.status for r in results] == ["skipped", "complete", "skipped"]
    assert read_build_failure(out / "scenes" / "tiny-train-01") is None
    assert fake_builder.read_text().split() == ["tiny-train-00", "tiny-train-01", "tiny-test-00", "tiny-train-01"]
    assert build.verify_dataset(out) == []

    # Damage one scene: verification says which file, and the next run rebuilds just that scene.
    (out / "scenes" / "tiny-test-00" / "scene.yaml").write_text("scene_id: damaged\n")
    assert any("tiny-test-00" in p and "checksum" in p for p in build.verify_dataset(out))
    results = build.build_dataset(recipe_file(tmp_path), out, stages=("scene",))
    assert [r.status for r in results] == ["skipped", "skipped", "complete"]
    assert is_complete(out / "scenes" / "tiny-test-00") and build.verify_dataset(out) == []


def test_a_folder_of_another_recipe_is_refused(tmp_path, fake_builder):
    out = tmp_path / "data"
    build.build_dataset(recipe_file(tmp_path), out, stages=("scene",))
    with pytest.raises(fileio.FormatError, match="different recipe"):
        build.build_dataset(recipe_file(tmp_path, train=3), out, stages=("scene",))


def test_a_failed_later_stage_resumes_without_redoing_earlier_ones(tmp_path, fake_builder, monkeypatch):
    calls = []

    def flaky_scan(spec, recipe_file, work):
        calls.append(spec.scene_id)
        (work / "scan.txt").write_text("planned")
        return "no luck" if len(calls) == 1 else None

    monkeypatch.setitem(stages.SCENE_STAGES, "scan", flaky_scan)
    out = tmp_path / "data"
    first = build.build_dataset(recipe_file(tmp_path, train=1, test=0), out, stages=("scene", "scan"))
    assert [(r.status, r.detail) for r in first] == [("failed", "scan: no luck")]
    partial = out / "scenes" / ".tiny-train-00.partial"
    assert partial.is_dir() and not (out / "scenes" / "tiny-train-00").exists()
    # The failure is on disk for reports (a long unattended build must not hide it) until a rerun.
    assert read_build_failure(out / "scenes" / "tiny-train-00") == "scan: no luck"
    second = build.build_dataset(recipe_file(tmp_path, train=1, test=0), out, stages=("scene", "scan"))
    assert [r.status for r in second] == ["complete"]
    assert read_build_failure(out / "scenes" / "tiny-train-00") is None
    assert fake_builder.read_text().split() == ["tiny-train-00"]  # the scene stage ran once
    scene = out / "scenes" / "tiny-train-00"
    assert (scene / "scan.txt").is_file() and is_complete(scene)
    assert not any(p.name.startswith(".stage-") for p in scene.iterdir())  # markers do not ship


def test_a_complete_scene_is_upgraded_with_a_new_stage_not_rebuilt(tmp_path, fake_builder, monkeypatch):
    def scan(spec, recipe_file, work):
        (work / "scan.txt").write_text("planned")

    monkeypatch.setitem(stages.SCENE_STAGES, "scan", scan)
    out = tmp_path / "data"
    build.build_dataset(recipe_file(tmp_path, train=1, test=0), out, stages=("scene",))
    scene = out / "scenes" / "tiny-train-00"
    assert fileio.read_json(scene / "manifest.json")["stages"] == ["scene"]
    again = build.build_dataset(recipe_file(tmp_path, train=1, test=0), out, stages=("scene",))
    assert [r.status for r in again] == ["skipped"]
    upgraded = build.build_dataset(recipe_file(tmp_path, train=1, test=0), out, stages=("scene", "scan"))
    assert [r.status for r in upgraded] == ["upgraded"]
    assert fake_builder.read_text().split() == ["tiny-train-00"]  # the scene stage did not run again
    assert is_complete(scene) and (scene / "scan.txt").is_file()
    assert fileio.read_json(scene / "manifest.json")["stages"] == ["scene", "scan"]
    # Asking for fewer stages later keeps what the scene has.
    assert [r.status for r in build.build_dataset(recipe_file(tmp_path, train=1, test=0), out,
                                                 stages=("scene",))] == ["skipped"]


def test_a_stage_built_by_an_older_version_runs_again_with_the_later_ones(tmp_path, fake_builder, monkeypatch):
    runs = []

    def stage(name):
        def fn(spec, recipe_file, work):
            runs.append(name)
            (work / f"{name}.txt").write_text(f"{name} v{stages.STAGE_VERSIONS[name]}")
        return fn

    for name in ("scan", "render"):
        monkeypatch.setitem(stages.SCENE_STAGES, name, stage(name))
    out = tmp_path / "data"
    build.build_dataset(recipe_file(tmp_path, train=1, test=0), out, stages=("scene", "scan", "render"))
    scene = out / "scenes" / "tiny-train-00"
    assert runs == ["scan", "render"]
    built = {s: stages.STAGE_VERSIONS[s] for s in ("scene", "scan", "render")}
    assert fileio.read_json(scene / "manifest.json")["stage_versions"] == built
    monkeypatch.setitem(stages.STAGE_VERSIONS, "scan", built["scan"] + 1)
    # Asked only for the scene stage, the scene still gets its outdated scan (and the render after it) redone.
    again = build.build_dataset(recipe_file(tmp_path, train=1, test=0), out, stages=("scene",))
    assert [r.status for r in again] == ["upgraded"]
    assert runs == ["scan", "render", "scan", "render"]
    assert fake_builder.read_text().split() == ["tiny-train-00"]  # the scene stage did not run again
    assert (scene / "scan.txt").read_text() == f"scan v{built['scan'] + 1}" and is_complete(scene)
    assert fileio.read_json(scene / "manifest.json")["stage_versions"]["scan"] == built["scan"] + 1
    assert [r.status for r in build.build_dataset(recipe_file(tmp_path, train=1, test=0), out,
                                                 stages=("scene",))] == ["skipped"]


def test_new_recipe_settings_do_not_clash_but_changed_ones_do():
    old = {"name": "t", "render": {"samples": 2}, "qa": {"seed": 0}}
    assert build.recipe_clashes(old, {**old, "uncertainty": {"n_cd": 12}, "qa": {"seed": 0, "x": 1}}) == []
    assert build.recipe_clashes(old, {**old, "render": {"samples": 4}}) == ["render.samples"]
    assert build.recipe_clashes(old, {**old, "description": "reworded"}) == []  # changes no scene


def test_stage_lists_are_checked(tmp_path):
    with pytest.raises(ValueError, match="must start with 'scene'"):
        build.build_dataset("mini", tmp_path, stages=("render",))


def test_summary_table_counts_failures():
    table = build.summary_table([build.SceneResult("a", "train", "complete"),
                                 build.SceneResult("b", "test", "failed", "exit 1")])
    assert "1/2 scenes complete" in table and "exit 1" in table


COMMANDS = ["dataset", "recipes", "scenes", "verify", "import-7scenes", "export", "real-scene", "qa", "relocalise", "bench",
            "test"]


def test_every_command_has_help():
    for command in COMMANDS:
        proc = subprocess.run([sys.executable, "-m", "orchestrate.cli", command, "--help"], capture_output=True, text=True)
        assert proc.returncode == 0, proc.stderr
        assert "usage: aclkit " + command in proc.stdout
    top = subprocess.run([sys.executable, "-m", "orchestrate.cli", "--help"], capture_output=True, text=True).stdout
    assert all(c in top for c in COMMANDS)


def test_a_closed_pipe_ends_a_command_quietly():
    # `aclkit scenes --recipe acl-synthetic | head -1` where head has already left: the first write fails.
    proc = subprocess.Popen([sys.executable, "-m", "orchestrate.cli", "scenes", "--recipe", "acl-synthetic"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()
    err = proc.stderr.read().decode()
    proc.stderr.close()
    assert proc.wait(timeout=60) == cli.EXIT_BROKEN_PIPE, err
    assert err == ""


def test_cli_scenes_and_bad_recipe(capsys, tmp_path):
    assert cli.main(["scenes", "--recipe", "mini"]) == 0
    assert "mini-train-00\ttrain\t" in capsys.readouterr().out
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\nscene: {rooms_max: lots}\n")
    assert cli.main(["dataset", "--recipe", str(bad), "--out", str(tmp_path / "o")]) == 2


def test_cli_import_export_verify(seven_scenes, tmp_path, capsys):
    stream = tmp_path / "stream"
    assert cli.main(["import-7scenes", str(seven_scenes), str(stream), "--first", "10", "--count", "2"]) == 0
    assert sorted(p.name for p in stream.glob("*.pose.txt")) == ["frame-000010.pose.txt", "frame-000011.pose.txt"]
    assert cli.main(["export", "ace", str(stream), str(tmp_path / "ace")]) == 0
    assert len(list((tmp_path / "ace" / "train" / "rgb").iterdir())) == 2
    assert cli.main(["verify", str(stream)]) == 1  # no manifest: incomplete
    assert "no manifest" in capsys.readouterr().out


def test_a_validation_split_is_built_listed_and_complete(tmp_path, fake_builder):
    recipe = tmp_path / "tiny-val.yaml"
    recipe.write_text(yaml.safe_dump({"name": "tiny", "seed": 3, "splits": {"train": 1, "val": 1, "test": 1}}))
    out = tmp_path / "data"
    results = build.build_dataset(recipe, out, stages=("scene",), split="val")
    assert [(r.scene_id, r.split, r.status) for r in results] == [("tiny-val-00", "val", "complete")]
    assert fileio.read_yaml(out / "splits.yaml") == {"train": ["tiny-train-00"], "val": ["tiny-val-00"],
                                                     "test": ["tiny-test-00"]}
    build.build_dataset(recipe, out, stages=("scene",))
    assert build.verify_dataset(out) == [] and fileio.read_json(out / "manifest.json")["scenes"] == [
        "tiny-train-00", "tiny-val-00", "tiny-test-00"]


def test_building_one_split(tmp_path, fake_builder):
    out = tmp_path / "data"
    results = build.build_dataset(recipe_file(tmp_path), out, stages=("scene",), split="train")
    assert [r.scene_id for r in results] == ["tiny-train-00", "tiny-train-01"]
    assert not (out / "manifest.json").exists()  # the test split is still missing
    build.build_dataset(recipe_file(tmp_path), out, stages=("scene",), split="test")
    assert build.verify_dataset(out) == []
    # A recipe without val scenes builds none; an unknown split name is refused.
    assert build.build_dataset(recipe_file(tmp_path), out, stages=("scene",), split="val") == []
    with pytest.raises(ValueError, match="split must be one of"):
        build.build_dataset(recipe_file(tmp_path), out, stages=("scene",), split="validation")


def test_a_stage_list_without_what_a_stage_reads_is_refused_before_anything_is_written(tmp_path, caplog):
    # Without "shade" the uncertainty stage's frames would be the unlit albedo: a scene unlike a default build.
    asked = ("scene", "scan", "render", "model", "relocaliser", "uncertainty")
    with pytest.raises(stages.StageListError, match="'uncertainty' reads the outputs of 'shade'"):
        build.build_dataset("mini", tmp_path / "data", stages=asked)
    assert cli.main(["dataset", "--recipe", "mini", "--out", str(tmp_path / "data"),
                     "--stages", ",".join(asked)]) == 2
    assert "reads the outputs of 'shade'" in caplog.text
    assert not (tmp_path / "data").exists()
    assert stages.check_stages(("scene", "render", "scan")) == ["scene", "scan", "render"]
    assert stages.stages_reading(["render"]) == {"shade", "model", "qa", "relocaliser", "uncertainty"}
    assert stages.stages_reading(["uncertainty"]) == set()


def test_a_stage_added_to_a_scene_reruns_the_stages_it_has_that_read_it(tmp_path, fake_builder, monkeypatch):
    runs = []

    def stage(name):
        def fn(spec, recipe_file, work):
            runs.append(name)
            (work / f"{name}.txt").write_text(name)
        return fn

    later = ("scan", "render", "shade", "model", "relocaliser", "uncertainty")
    for name in later:
        monkeypatch.setitem(stages.SCENE_STAGES, name, stage(name))
    # A scene built by a toolkit whose uncertainty stage did not read the shade stage's lit mesh.
    monkeypatch.setitem(stages.STAGE_NEEDS, "uncertainty", ("model", "relocaliser"))
    out, recipe = tmp_path / "data", recipe_file(tmp_path, train=1, test=0)
    build.build_dataset(recipe, out, stages=("scene", "scan", "render", "model", "relocaliser", "uncertainty"))
    scene = out / "scenes" / "tiny-train-00"
    assert fileio.read_json(scene / "manifest.json")["stages"] == ["scene", "scan", "render", "model",
                                                                   "relocaliser", "uncertainty"]
    monkeypatch.setitem(stages.STAGE_NEEDS, "uncertainty", ("shade", "model", "relocaliser"))
    runs.clear()
    again = build.build_dataset(recipe, out, stages=("scene",) + later)
    assert [r.status for r in again] == ["upgraded"]
    assert runs == ["shade", "uncertainty"]  # model and relocaliser do not read the lit mesh: kept
    assert fileio.read_json(scene / "manifest.json")["stages"] == ["scene", *later]
    assert is_complete(scene) and fake_builder.read_text().split() == ["tiny-train-00"]
    runs.clear()
    assert [r.status for r in build.build_dataset(recipe, out, stages=("scene",) + later)] == ["skipped"]
    assert runs == []


def test_an_interrupted_build_resumes_only_from_current_stage_versions(tmp_path, monkeypatch):
    """A partial folder left by older code (a stage version bumped since) must not resume from its outdated
    stages: the first outdated marker and every later one are forgotten, and the markers record versions."""
    from aclkit import stages as st
    from orchestrate.build import _forget_outdated_stages

    work = tmp_path / ".scene.partial"
    work.mkdir()
    order = ["scene", "scan", "render", "shade"]
    for s in order[:3]:
        st.mark_finished(work, s)
    assert [st.marked_version(work, s) for s in order] == [st.STAGE_VERSIONS[s] for s in order[:3]] + [None]
    _forget_outdated_stages(work, "x", order)  # all current: nothing forgotten
    assert all(st.stage_marker(work, s).exists() for s in order[:3])
    monkeypatch.setitem(st.STAGE_VERSIONS, "scan", st.STAGE_VERSIONS["scan"] + 1)
    _forget_outdated_stages(work, "x", order)
    assert st.stage_marker(work, "scene").exists()
    assert not st.stage_marker(work, "scan").exists() and not st.stage_marker(work, "render").exists()
    # A marker written before markers held a version (empty) counts as version 1.
    st.stage_marker(work, "scan").write_text("")
    assert st.marked_version(work, "scan") == 1


def test_each_stage_records_its_wall_and_cpu_time_children_included(tmp_path, fake_builder, monkeypatch):
    import subprocess

    def scan(spec, recipe_file, work):
        # CPU spent in a child process (as Blender's and the worker pools' is) counts once it is waited for.
        subprocess.run([sys.executable, "-c", "import time\nt = time.process_time()\n"
                                              "while time.process_time() - t < 0.4: pass"], check=True)
        (work / "scan.txt").write_text("planned")

    monkeypatch.setitem(stages.SCENE_STAGES, "scan", scan)
    out = tmp_path / "data"
    build.build_dataset(recipe_file(tmp_path, train=1, test=0), out, stages=("scene",))
    scene = out / "scenes" / "tiny-train-00"
    first = fileio.read_json(scene / build.BUILD_TIMES)["stages"]
    assert list(first) == ["scene"] and first["scene"]["version"] == stages.STAGE_VERSIONS["scene"]
    build.build_dataset(recipe_file(tmp_path, train=1, test=0), out, stages=("scene", "scan"))
    times = fileio.read_json(scene / build.BUILD_TIMES)["stages"]
    assert list(times) == ["scene", "scan"]
    assert times["scene"] == first["scene"]  # the upgrade ran only the scan: the scene's record stays
    assert 0.35 <= times["scan"]["cpu_s"] <= times["scan"]["wall_s"] + 0.5
    assert times["scan"]["version"] == stages.STAGE_VERSIONS["scan"]
    from aclkit.scene_format import verify_manifest

    assert verify_manifest(scene) == []
    assert build.BUILD_TIMES in fileio.read_json(scene / "manifest.json")["files"]  # checksummed with the rest
