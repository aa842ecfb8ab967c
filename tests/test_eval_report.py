"""The evaluation report renders in a real headless browser and is self-contained."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from eval import protocol as P
from eval.report import write_report
from policy.fixtures.oracle_scene import build_oracle_dataset


def _chromium() -> str:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    raise FileNotFoundError("headless Chromium is needed for this test: run `make install` (Debian package "
                            "'chromium', in the Makefile's APT_PACKAGES)")


def _browser(*args: str) -> subprocess.CompletedProcess:
    cmd = [_chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars", "--no-first-run",
           "--virtual-time-budget=10000", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120)


@pytest.fixture(scope="module")
def report(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("report")
    data = build_oracle_dataset(root / "data", scenes=1, test_starts=4)
    out = root / "out"
    config = P.EvalConfig(workers=1, max_steps=25)
    units = P.plan_units({"dense": P.dataset_test_scenes(data)}, ["no-movement", "scene-descent", "random"],
                         config, out / "results")
    P.run_units(units, config, out / "results", progress=False)
    write_report(out, frames=True)
    return out


def test_report_is_self_contained(report):
    text = (report / "report.html").read_text()
    refs = re.findall(r'(?:src|href)\s*=\s*["\']([^"\']+)', text)
    assert refs and all(r.startswith("data:image/png;base64,") for r in refs), [r[:40] for r in refs]
    md = (report / "report.md").read_text()
    for pic in re.findall(r"\]\((figures/[^)]+)\)", md):
        assert (report / pic).is_file(), pic


def test_report_renders_in_headless_chromium(report, tmp_path):
    page = (report / "report.html").resolve().as_uri()
    dom = _browser("--dump-dom", page)
    assert dom.returncode == 0, dom.stderr[-2000:]
    body = re.search(r"<body[^>]*>", dom.stdout)
    assert body, dom.stdout[:500]
    images = re.search(r'data-images="(\d+)/(\d+)"', body.group(0))
    assert images, body.group(0)  # the page's load handler ran
    ok, total = int(images.group(1)), int(images.group(2))
    assert total >= 3 and ok == total  # curve, trajectories, frames: every picture decoded
    assert int(re.search(r'data-tables="(\d+)"', body.group(0)).group(1)) >= 4
    assert "Fine-scale accuracy" in dom.stdout and "Scene-descent" in dom.stdout

    shot = tmp_path / "shot.png"
    r = _browser(f"--screenshot={shot}", "--window-size=1200,1600", page)
    assert r.returncode == 0 and shot.is_file(), r.stderr[-2000:]
    import matplotlib.image as mpimg

    pixels = mpimg.imread(shot)
    assert pixels.shape[0] >= 1000 and pixels.shape[1] >= 1000
    # Text, tables and pictures: far from a blank page.
    assert np.std(pixels[..., :3]) > 0.05 and (pixels[..., :3] < 0.5).mean() > 0.005


def test_the_learned_policy_is_ranked_only_against_baselines_in_the_report():
    from eval.report_findings import gap_lines

    def row(method, acc):
        return {"method": method, "stream": "dense", "accuracy": acc, "coarse_accuracy": acc, "episodes": 100,
                "outcomes": {"stopped_wrong": 0, "success": int(acc)}}

    alone = gap_lines({"overall": [row("learned:x.zip", 68.0)]})
    assert any("no baseline in this report" in line for line in alone)
    assert not any("is best" in line for line in alone)
    ranked = gap_lines({"overall": [row("learned:x.zip", 68.0), row("random", 62.0)]})
    assert any("is best (68.00% vs the best baseline's 62.00%: +6.00 points" in line for line in ranked)
    behind = gap_lines({"overall": [row("learned-sampled:x.zip", 50.0), row("random", 62.0)]})
    assert any("NOT best" in line and "-12.00 points" in line for line in behind)


def test_false_stops_are_split_by_how_wrong_the_estimate_is():
    from eval.episodes import Episode, StepRecord
    from eval.report_metrics import false_stop_kinds

    def episode(end, cm, deg):
        ok = cm < 5 and deg < 5
        step = StepRecord(step=0, pose=(0.0, 0.0, 0.0), estimate=(0.0, 0.0, 0.0), error_deg=deg, error_cm=cm,
                          success=ok, coarse_success=ok, cu_deg=1.0, cu_cm=1.0, confident=end == "stop-rule")
        return Episode("random", "s", 0, 0, [step], end)

    eps = [episode("stop-rule", 2, 1),  # a true stop: not counted
           episode("stop-rule", 12, 1), episode("stop-rule", 3, 8),  # near misses
           episode("stop-rule", 30, 2),  # between
           episode("stop-rule", 400, 1), episode("stop-rule", 1, 180),  # another room; a symmetric view
           episode("step-limit", 400, 1)]  # not a stop
    assert false_stop_kinds(eps) == {"near": 2, "between": 1, "far": 2}


def test_wall_pushing_counts_blocked_actions_and_wall_loops():
    from eval.episodes import Episode, StepRecord
    from eval.report_metrics import WALL_LOOP_STEPS, wall_pushing

    def episode(blocked: list[bool], end: str):
        steps = [StepRecord(step=i, pose=(0.0, 0.0, 0.0), estimate=None, error_deg=float("inf"),
                            error_cm=float("inf"), success=False, coarse_success=False, cu_deg=100.0, cu_cm=100.0,
                            confident=False, action=None if i == 0 else 0, collided=i > 0 and blocked[i - 1])
                 for i in range(len(blocked) + 1)]
        return Episode("learned:x", "s", 0, 0, steps, end)

    pushing = episode([False] * 80 + [True] * 20, "step-limit")  # ends pushing into a wall
    early = episode([True] * 30 + [False] * 70, "step-limit")  # its bumps are not at the end
    edge = episode([False] * (100 - WALL_LOOP_STEPS) + [True] * WALL_LOOP_STEPS, "step-limit")
    short = episode([True] * 15, "stop-rule")  # blocked, but stopped: not a loop
    w = wall_pushing([pushing, early, edge, short])
    assert w == {"actions": 315, "blocked": 20 + 30 + WALL_LOOP_STEPS + 15, "capped": 3, "wall_loops": 2}
    assert wall_pushing([]) == {"actions": 0, "blocked": 0, "capped": 0, "wall_loops": 0}


def test_paired_difference_resamples_the_common_starts_together():
    from eval.episodes import Episode, StepRecord, paired_difference
    from eval.report_findings import gap_lines

    def episode(method, scene, start, ok):
        step = StepRecord(step=0, pose=(0.0, 0.0, 0.0), estimate=(0.0, 0.0, 0.0), error_deg=0.0,
                          error_cm=0.0 if ok else 50.0, success=ok, coarse_success=ok, cu_deg=1.0, cu_cm=1.0,
                          confident=True)
        return Episode(method, scene, start, 0, [step], "stop-rule")

    rng = np.random.default_rng(3)
    hard = rng.random(400) < 0.5  # starts both methods fail on
    a = [episode("a", "s", i, bool(not hard[i])) for i in range(400)]
    b = [episode("b", "s", i, bool(not hard[i] and i % 10 != 0)) for i in range(400)] + [episode("b", "t", 0, True)]
    d = paired_difference(a, b)
    assert d["starts"] == 400  # b's extra start has no partner in a
    expected = 100.0 * sum(1 for i in range(400) if not hard[i] and i % 10 == 0) / 400
    assert d["difference"] == pytest.approx(expected)
    lo, hi = d["ci95"]
    # Paired, the shared hardness cancels: the interval is narrow and excludes 0 for a ~5-point gain.
    assert 0 < lo < expected < hi and hi - lo < 6
    assert paired_difference(a, b) == d  # seeded
    assert paired_difference(a, [episode("b", "u", 0, True)]) is None
    line = next(x for x in gap_lines({"overall": [
        {"method": "learned:x.zip", "stream": "dense", "accuracy": 55.0, "coarse_accuracy": 55.0, "episodes": 400,
         "outcomes": {"stopped_wrong": 0, "success": 220}},
        {"method": "random", "stream": "dense", "accuracy": 50.0, "coarse_accuracy": 50.0, "episodes": 400,
         "outcomes": {"stopped_wrong": 0, "success": 200}}],
        "learned_vs_best_baseline": {"learned": "learned:x.zip", "baseline": "random", **d}}) if "is best" in x)
    assert f"paired bootstrap over 400 starts, 95% interval [{lo:+.1f}, {hi:+.1f}]" in line


def test_cost_adds_up_over_the_episodes_and_the_runs_that_made_them(tmp_path):
    from aclkit import fileio
    from eval.cli import run_history
    from eval.report_findings import cost_lines

    def row(method, cpu, wall, n=100):
        return {"stream": "dense", "method": method, "episodes": n, "cpu_s_per_episode": cpu, "wall_s_per_episode": wall}

    metrics = {"overall": [row("random", 0.6, 1.2), row("markov", 3.0, 6.0), row("learned:x.zip", 1.2, 2.4)],
               "per_scene": [{"stream": "dense", "scene": s} for s in ("a", "b")]}
    run_file = tmp_path / "run.json"
    first = {"units_run": 2, "wall_s": 1800.0, "workers": 2, "episodes_run": 200, "scenes": ["a"]}
    fileio.write_json(run_file, {**first, "history": run_history(run_file, first)})
    reused = {"units_run": 0, "wall_s": 0.1, "workers": 1, "episodes_run": 0, "scenes": ["a"]}
    assert len(run_history(run_file, reused)) == 1  # a run that only rewrote the report costs nothing
    second = {"units_run": 3, "wall_s": 1800.0, "workers": 2, "episodes_run": 100, "scenes": ["a", "b"],
              "units_skipped": 2}
    history = run_history(run_file, second)
    assert [h["episodes_run"] for h in history] == [200, 100]
    lines = cost_lines(metrics, {**second, "history": history})
    heuristic = next(x for x in lines if "heuristic" in x)
    # (0.6 + 3.0) CPU-s x 100 episodes = 360 s = 0.10 CPU-hours, over 2 scenes = 3.0 CPU-minutes each.
    assert "2 methods, 200 episodes) took 0.10 CPU-hours" in heuristic and "3.0 CPU-minutes per scene over 2" in heuristic
    assert any("learned policies (1 method, 100 episodes) took 0.03 CPU-hours" in x for x in lines)
    assert any("from 2 runs, together 1.00 hours of wall time (300 episodes" in x for x in lines)
    run_file.write_text("{not json")
    assert len(run_history(run_file, second)) == 1  # a damaged record starts again, it does not stop the report


def test_the_per_scene_table_says_where_the_start_distance_was_relaxed():
    from aclkit.uncertainty_format import StartDistance
    from eval.report_tables import scene_table

    metrics = {"per_scene": [{"stream": "dense", "scene": s, "method": "random", "accuracy": 50.0, "steps": 9.0}
                             for s in ("a", "b", "c")]}
    t = scene_table(metrics, start_distance={"a": StartDistance(1.0, 1.0), "b": StartDistance(1.0, 0.5), "c": None})
    assert t["header"][:2] == ["Scene", "Start distance (m)"]
    assert [r[1] for r in t["rows"]] == ["1", "0.5 (relaxed from 1)", "n/a"]


def test_the_report_reads_each_scenes_start_distance(report):
    from aclkit.uncertainty_format import read_start_distance
    from eval.report_tables import start_distance_cell

    md = (report / "report.md").read_text()
    assert "| Scene | Start distance (m) |" in md
    recorded = read_start_distance(report.parent / "data" / "scenes" / "oracle-test-00")
    assert recorded is not None
    assert f"| oracle-test-00 | {start_distance_cell(recorded)} |" in md


def test_dense_vs_sparse_compares_the_same_starts():
    """Sparse variants exist for a few scenes: the dense rows beside them must be over those starts only."""
    from eval.episodes import Episode, StepRecord
    from eval.report_metrics import compute_metrics
    from eval.report_results import Results
    from eval.report_tables import main_tables

    def episode(scene, start, ok):
        step = StepRecord(step=0, pose=(0.0, 0.0, 0.0), estimate=(0.0, 0.0, 0.0), error_deg=0.0,
                          error_cm=0.0 if ok else 50.0, success=ok, coarse_success=ok, cu_deg=1.0, cu_cm=1.0,
                          confident=True)
        return Episode("random", scene, start, 0, [step], "stop-rule")

    res = Results()
    # Dense: an easy scene "a" (all 10 localised) and a hard one "b" (none); sparse only on "a", 8 of 10.
    res.episodes[("dense", "random")] = [episode("a", i, True) for i in range(10)] + \
        [episode("b", i, False) for i in range(10)]
    res.episodes[("sparse", "random")] = [episode("a", i, i < 8) for i in range(10)]
    res.episodes[("dense", "no-movement")] = [episode("a", i, False) for i in range(10)]  # not run sparse
    metrics = compute_metrics(res, max_steps=5)
    assert next(r for r in metrics["overall"] if r["stream"] == "dense" and r["method"] == "random")[
        "accuracy"] == 50.0  # over both scenes
    (pair,) = metrics["dense_vs_sparse"]
    assert pair["method"] == "random" and pair["starts"] == 10 and pair["scenes"] == ["a"]
    assert pair["dense"]["accuracy"] == 100.0 and pair["sparse"]["accuracy"] == 80.0
    assert pair["sparse_minus_dense"]["difference"] == pytest.approx(-20.0)
    assert pair["curves"]["dense"]["accuracy"][0] == 100.0 and pair["curves"]["sparse"]["accuracy"][0] == 80.0
    title, table = next((k, v) for k, v in main_tables(metrics).items() if k.startswith("Dense vs sparse"))
    assert title.endswith("the same starts on both (1 scene)")
    dense_row, sparse_row = table["rows"]
    assert dense_row[:3] == ["Dense", "Random", "100.00"] and dense_row[6] == "10" and dense_row[7] == ""
    assert sparse_row[2] == "80.00" and sparse_row[7].startswith("-20.0 [")
    assert compute_metrics(Results(), 5)["dense_vs_sparse"] == []  # no sparse run: no table
