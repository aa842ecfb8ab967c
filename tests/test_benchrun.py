"""The benchmark runner: discovery by file, result files, and rejecting malformed results."""

from __future__ import annotations

import json

from orchestrate import benchrun


def test_runs_benchmarks_by_file_and_writes_results(tmp_path, capsys):
    (tmp_path / "bench_good.py").write_text(
        "def run():\n    return {'name': 'good', 'metrics': {'x_ms': {'value': 1.5, 'unit': 'ms'}}, 'settings': {'n': 2}}\n")
    (tmp_path / "bench_bad.py").write_text("def run():\n    return {'name': 'bad', 'metrics': {'x': 3}}\n")
    assert benchrun.available(tmp_path) == ["bad", "good"]
    assert benchrun.run_benchmarks(["good"], tmp_path, tmp_path / "results") == 0
    result = json.loads((tmp_path / "results" / "good.json").read_text())
    assert result["metrics"]["x_ms"] == {"value": 1.5, "unit": "ms"} and result["settings"] == {"n": 2}
    assert result["machine"]["cpu_count"] >= 1
    assert benchrun.run_benchmarks(["bad"], tmp_path, tmp_path / "results") == 1
    assert not (tmp_path / "results" / "bad.json").exists()
    assert benchrun.run_benchmarks(["nope"], tmp_path, tmp_path / "results") == 2
    assert "needs 'value' and 'unit'" in capsys.readouterr().err


def test_the_repositorys_benchmarks_are_found():
    assert "format_io" in benchrun.available()


def test_bench_scene_takes_the_first_folder_with_every_needed_file(tmp_path, monkeypatch):
    import pytest

    monkeypatch.setattr(benchrun, "REPO_ROOT", tmp_path)
    monkeypatch.delenv("ACL_BENCH_SCENE", raising=False)
    for name, files in (("test-00", ["a.npz"]), ("test-01", ["a.npz", "b/c.txt"]), ("train-00", ["a.npz", "b/c.txt"])):
        for f in files:
            (tmp_path / "scenes" / name / f).parent.mkdir(parents=True, exist_ok=True)
            (tmp_path / "scenes" / name / f).write_text("x")
    (tmp_path / "scenes" / "train-00" / "scene.yaml").write_text("scene_id: acl-synthetic-train-00\n")
    needs = ("a.npz", "b/c.txt")
    assert benchrun.bench_scene(["scenes/test-*", "scenes/train-*"], needs, "scene") == tmp_path / "scenes" / "test-01"
    assert benchrun.bench_scene(["scenes/train-*", "scenes/test-*"], needs, "scene") == tmp_path / "scenes" / "train-00"
    assert benchrun.bench_scene_id(tmp_path / "scenes" / "train-00") == "acl-synthetic-train-00"
    assert benchrun.bench_scene_id(tmp_path / "scenes" / "test-01") == "test-01"  # no scene.yaml: its name
    with pytest.raises(FileNotFoundError, match="b/c.txt.*ACL_BENCH_SCENE"):
        benchrun.bench_scene(["scenes/test-00"], needs, "scene")
    monkeypatch.setenv("ACL_BENCH_SCENE", str(tmp_path / "elsewhere"))
    assert benchrun.bench_scene(["scenes/test-*"], needs, "scene") == tmp_path / "elsewhere"
