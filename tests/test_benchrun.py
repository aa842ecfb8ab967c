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
