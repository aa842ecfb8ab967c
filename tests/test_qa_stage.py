"""The ``qa`` stage as the build runs it: COLMAP's log stays off the terminal, and a report judges one stream.

The scene is the smallest one QA passes: eight real 7-Scenes redkitchen frames
(``tests/test_qa.py`` imports the same frames) as a scene's basis stream. A
full tiny ``make dataset`` needs Blender for its scene stage, so the build is
run from its QA stage: the progress bar and ``run_scene_task`` of
``orchestrate.build``, in a subprocess, on a partial folder whose earlier
stages are marked finished.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from aclkit import fileio, qa
from aclkit.exchange import import_7scenes
from aclkit.recipe import SceneSpec
from aclkit.scene_format import SceneLayout, frame_paths, list_frames, partial_folder
from aclkit.stages import stage_marker
from pipeline.qa_stage import stage_qa

REPO = Path(__file__).resolve().parents[1]
FRAMES = [f"frame-{i:06d}" for i in range(40, 241, 8)][:8]
SPEC = SceneSpec("qa-test-00", "test", 0, 0)
STREAM = "seq-test"
# glog's prefix: severity, date (MMDD or YYYYMMDD), time, thread id, file:line]
GLOG_LINE = re.compile(r"^[IWEF]\d{4}(\d{4})? \d\d:\d\d:\d\d\.\d+ +\d+ \S+:\d+\]", re.MULTILINE)

BUILD_QA = """
import sys
from pathlib import Path
from aclkit.executor import ExecutorConfig, run_tasks
from aclkit.recipe import SceneSpec
from orchestrate.build import SceneTask, run_scene_task

if __name__ == "__main__":
    recipe, scene_dir = Path(sys.argv[1]), Path(sys.argv[2])
    task = SceneTask(SceneSpec("qa-test-00", "test", 0, 0), recipe, scene_dir, ("render", "qa"))
    result, = run_tasks(run_scene_task, [task], ExecutorConfig(), desc="scenes", unit="scene")
    print(result.status, result.detail)
"""


@pytest.fixture(scope="module")
def built(tmp_path_factory, seven_scenes) -> dict:
    """A scene built through its QA stage by the build's own code in a subprocess; its stderr and timing."""
    root = tmp_path_factory.mktemp("qa-stage")
    recipe = root / "recipe.yaml"
    recipe.write_text(yaml.safe_dump({"name": "qa-stage"}))
    scene_dir = root / "scenes" / SPEC.scene_id
    work = SceneLayout(partial_folder(scene_dir))
    import_7scenes(seven_scenes, work.stream(STREAM), FRAMES)
    fileio.write_json(work.scan_plan, {"stream": STREAM})
    stage_marker(work.root, "render").touch()  # the stages before QA are done
    proc = subprocess.run([sys.executable, "-c", BUILD_QA, str(recipe), str(scene_dir)], cwd=REPO,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return {"recipe": recipe, "scene": scene_dir, "stdout": proc.stdout, "stderr": proc.stderr}


def test_colmap_logs_to_the_report_folder_not_the_terminal(built):
    assert built["stdout"].split() == ["complete"], built["stdout"]
    err = built["stderr"]
    lines = [line for line in re.split(r"[\r\n]+", err) if line.strip()]  # a bar redraw counts as a line
    assert not GLOG_LINE.search(err), err[:2000]
    assert len(lines) <= 6, lines  # the progress bar, the stage line, the QA verdict
    assert any("stage qa" in line for line in lines) and any("QA " in line and "passed" in line for line in lines)
    layout = SceneLayout(built["scene"])
    report = qa.read_report(layout.qa / qa.REPORT)
    assert report.passed and report.colmap_log == "colmap.log"
    log = (layout.qa / report.colmap_log).read_text()
    assert len(GLOG_LINE.findall(log)) > 50 and "feature_extraction" in log and "Feature extraction" in log
    assert "colmap.log" in (layout.qa / qa.SUMMARY).read_text()


def test_an_edited_pose_is_judged_again_by_the_stage(built, tmp_path):
    scene = tmp_path / SPEC.scene_id  # a copy: the other test reads the built scene
    shutil.copytree(built["scene"], scene)
    layout = SceneLayout(scene)
    stream = layout.stream(STREAM)
    old = qa.read_report(layout.qa / qa.REPORT)
    assert old.passed
    moved = FRAMES[4]  # between others
    pose_file = frame_paths(stream, moved)["pose"]
    right = pose_file.read_bytes()
    pose = fileio.read_pose(pose_file)
    pose[:3, 3] += np.array([0.6, -0.4, 0.0])  # 72 cm
    fileio.write_pose(pose_file, pose)
    problem = stage_qa(SPEC, built["recipe"], scene)  # the stage passes no overwrite
    assert problem is not None and problem.startswith("QA failed: ") and moved in problem, problem
    # The report records what it judged: the old one the stream as built, the new one the edited stream.
    assert old.stream_checksum != qa.stream_checksum(stream, list_frames(stream))
    report = qa.read_report(layout.qa / qa.REPORT)
    assert report.stream_checksum == qa.stream_checksum(stream, list_frames(stream)) != old.stream_checksum
    assert report.depth.bad_frames == [moved]
    # The pose put right: the failed report is not kept either.
    pose_file.write_bytes(right)
    assert stage_qa(SPEC, built["recipe"], scene) is None
    assert qa.read_report(layout.qa / qa.REPORT) == old
