"""The evaluation report renders in a real headless browser and is self-contained."""

from __future__ import annotations

import json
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


RULES = ("ambiguity", "paper")  # the default rule (primary) and the paper's
METHODS = ["no-movement", "scene-descent", "random"]
# Copies of Random's episodes under long unknown names (their labels are the names): a report as wide as one
# with every baseline and several policies both ways, for the layout checks.
WIDE = [f"{prefix}policy-with-a-rather-long-name-for-the-layout-check-{i}"
        for i in range(4) for prefix in ("learned:", "learned-sampled:")]


def _copy_as(results: Path, src: str, names: list[str]) -> None:
    from eval.episodes import read_results, write_results

    for path in sorted((results / "dense" / src).glob("*.jsonl")):
        head, eps = read_results(path)
        for name in names:
            for e in eps:
                e.method = name
            write_results(results / "dense" / P._safe(name) / path.name, {**head, "method": name}, eps)


@pytest.fixture(scope="module")
def report(tmp_path_factory) -> Path:
    """``out/<rule>/`` for each of RULES (that rule's results and, for the primary, its own report) and ``out``'s
    report with both rules side by side: the layout of ``eval.cli --stop-rule ambiguity,paper``."""
    from eval.cli import with_stop_rule

    root = tmp_path_factory.mktemp("report")
    data = build_oracle_dataset(root / "data", scenes=1, test_starts=4)
    out = root / "out"
    for rule in RULES:
        config = with_stop_rule(P.EvalConfig(workers=1, max_steps=25), rule)
        results = out / rule / "results"
        units = P.plan_units({"dense": P.dataset_scenes(data)}, METHODS, config, results)
        P.run_units(units, config, results, progress=False)
        _copy_as(results, "random", WIDE)
    write_report(out / RULES[0], frames=True)
    write_report(out, frames=True, rules={rule: out / rule for rule in RULES})
    return out


def test_report_is_self_contained(report):
    for folder in (report, report / RULES[0]):
        text = (folder / "report.html").read_text()
        refs = re.findall(r'(?:src|href)\s*=\s*["\']([^"\']+)', text)
        assert refs and all(r.startswith("data:image/png;base64,") for r in refs), [r[:40] for r in refs]
        md = (folder / "report.md").read_text()
        for pic in re.findall(r"\]\((figures/[^)]+)\)", md):
            assert (folder / pic).is_file(), pic


def _rendered(page: Path) -> tuple[str, str]:
    """(the page's body tag after its load handler ran, the whole DOM) at a 1280 px wide window."""
    dom = _browser("--window-size=1280,2000", "--dump-dom", page.resolve().as_uri())
    assert dom.returncode == 0, dom.stderr[-2000:]
    body = re.search(r"<body[^>]*>", dom.stdout)
    assert body, dom.stdout[:500]
    return body.group(0), dom.stdout


def test_report_renders_in_headless_chromium_without_horizontal_scrolling(report, tmp_path):
    doms = {}
    for page in (report / "report.html", report / RULES[0] / "report.html"):
        body, dom = doms[page] = _rendered(page)
        images = re.search(r'data-images="(\d+)/(\d+)"', body)
        assert images, body  # the page's load handler ran
        ok, total = int(images.group(1)), int(images.group(2))
        assert total >= 3 and ok == total  # curve, trajectories, frames: every picture decoded
        assert int(re.search(r'data-tables="(\d+)"', body).group(1)) >= 4
        assert "Fine-scale accuracy" in dom and "Scene-descent" in dom and WIDE[-1] in dom
        # 11 methods, long unbreakable labels, two rules side by side: still no horizontal scrolling at 1280 px.
        client = int(re.search(r'data-client-width="(\d+)"', body).group(1))
        width = int(re.search(r'data-scroll-width="(\d+)"', body).group(1))
        assert client == 1280 and width <= 1280, (page, width)
    both = doms[report / "report.html"][1]  # the two rules over their columns, and their difference
    assert "stop rule 'ambiguity'" in both and "stop rule 'paper'" in both and "'paper' − 'ambiguity'" in both
    assert "stop rule 'paper'" not in doms[report / RULES[0] / "report.html"][1]

    page = (report / "report.html").resolve().as_uri()
    shot = tmp_path / "shot.png"
    r = _browser(f"--screenshot={shot}", "--window-size=1280,1600", page)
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


def test_table_1_sets_the_stop_rules_side_by_side_with_their_paired_difference(report):
    import json

    from eval.episodes import paired_difference, wilson_interval
    from eval.report_results import load_results

    metrics = json.loads((report / "metrics.json").read_text())
    assert metrics["stop_rules"] == list(RULES) and metrics["primary_stop_rule"] == "ambiguity"
    table = metrics["tables"]["Fine-scale accuracy, 5 cm / 5°"]
    assert table["header"][:7] == ["Method", "ambiguity: Acc (%)", "ambiguity: 95% CI", "ambiguity: #steps",
                                   "paper: Acc (%)", "paper: 95% CI", "paper: #steps"]
    assert table["header"][7] == "paper − ambiguity (points) [95% CI]"
    res = {rule: load_results(report / rule / "results") for rule in RULES}
    assert [r.stop_rule for r in res.values()] == list(RULES)
    assert len(table["rows"]) == len(METHODS) + len(WIDE)  # every method, under both rules
    row = next(r for r in table["rows"] if r[0] == "Scene-descent")
    for rule, col in zip(RULES, (1, 4)):
        eps = res[rule].episodes[("dense", "scene-descent")]
        ok = sum(e.success for e in eps)
        assert row[col] == f"{100 * ok / len(eps):.2f}"
        lo, hi = wilson_interval(ok, len(eps))
        assert row[col + 1] == f"[{lo:.1f}, {hi:.1f}]"
    d = paired_difference(res["paper"].episodes[("dense", "scene-descent")],
                          res["ambiguity"].episodes[("dense", "scene-descent")])
    assert row[7] == f"{d['difference']:+.1f} [{d['ci95'][0]:+.1f}, {d['ci95'][1]:+.1f}]"
    assert metrics["rule_differences"]["paper"]["scene-descent"]["fine"]["difference"] == d["difference"]
    # The same starts and seeds under both rules, in separate folders with separate settings keys.
    heads = {rule: [h for h in r.headers if h["method"] == "random"][0] for rule, r in res.items()}
    assert heads["ambiguity"]["stop_rule"] == "ambiguity" and heads["paper"]["stop_rule"] == "paper"
    assert heads["ambiguity"]["settings_key"] != heads["paper"]["settings_key"]
    assert [e.seed for e in res["ambiguity"].episodes[("dense", "random")]] == \
        [e.seed for e in res["paper"].episodes[("dense", "random")]]


def test_the_report_reads_like_a_results_section(report):
    """Table 1 and the accuracy curve first, then the diagnostics in their own sections, the pictures last."""
    md = (report / "report.md").read_text()
    heads = [line for line in md.splitlines() if line.startswith("#")]
    order = ["## Results", "### Table 1. Fine-scale accuracy", "### Figure 1. Accuracy against the maximum step",
             "### Table 2. Coarse-scale accuracy", "### Where we stand against the paper", "## Diagnostics",
             "### How the episodes ended", "### Behaviour", "### Per scene", "### Cost", "### Protocol notes",
             "## Example episodes", "### oracle-test-00"]
    at = [next(i for i, h in enumerate(heads) if h.startswith(o)) for o in order]
    assert at == sorted(at), heads
    assert md.index("![curve](figures/curve.png)") < md.index("## Diagnostics")
    # The per-scene table is cut into tables of a few methods each (a page 1280 px wide holds them).
    per_scene = md[md.index("### Per scene"):md.index("### Cost")]
    assert per_scene.count("| Scene | Start distance (m) |") == 3


def test_the_most_likely_action_is_the_headline_learned_row():
    from eval.episodes import Episode, StepRecord
    from eval.report_metrics import compute_metrics
    from eval.report_results import Results, headline_learned, method_order
    from eval.report_tables import main_tables, paper_cells
    from eval import methods as M

    def episode(method, start, ok):
        step = StepRecord(step=0, pose=(0.0, 0.0, 0.0), estimate=(0.0, 0.0, 0.0), error_deg=0.0,
                          error_cm=0.0 if ok else 50.0, success=ok, coarse_success=ok, cu_deg=1.0, cu_cm=1.0,
                          confident=True)
        return Episode(method, "s", start, 0, [step], "stop-rule")

    greedy, sampled = "learned:x.zip", "learned-sampled:x.zip"
    assert method_order("random") < method_order(greedy) < method_order(sampled)
    assert headline_learned([sampled, "random", greedy]) == greedy  # by name, not by the better number
    assert headline_learned([sampled]) == sampled and headline_learned(["random"]) is None
    res = Results()
    res.episodes[("dense", "random")] = [episode("random", i, i < 5) for i in range(10)]
    res.episodes[("dense", greedy)] = [episode(greedy, i, i < 6) for i in range(10)]
    res.episodes[("dense", sampled)] = [episode(sampled, i, i < 9) for i in range(10)]  # the better row
    metrics = compute_metrics(res, max_steps=5)
    assert metrics["learned_vs_best_baseline"]["learned"] == greedy
    assert metrics["learned_vs_best_baseline"]["difference"] == pytest.approx(10.0)
    rows = main_tables(metrics)["Fine-scale accuracy, 5 cm / 5°"]["rows"]
    assert [r[0] for r in rows] == ["Random", greedy, sampled]
    assert paper_cells(M.PAPER_FINE, sampled) == ("", "")  # the paper's numbers stand beside the greedy row only


def test_the_wilson_interval():
    from eval.episodes import wilson_interval

    lo, hi = wilson_interval(50, 100)
    assert lo == pytest.approx(40.38, abs=0.01) and hi == pytest.approx(59.62, abs=0.01)
    assert wilson_interval(0, 4)[0] == 0.0 and wilson_interval(4, 4)[1] == pytest.approx(100.0)
    assert 0 < wilson_interval(0, 4)[1] < 60 and wilson_interval(0, 0) is None


def test_the_committed_summary_of_a_fixture_evaluation(report, tmp_path):
    """``export_results``: summary.json per stop rule and mode, with the schema, numbers equal to the episodes'
    and the paired difference from the other rule; the reports' Markdown with the accuracy curves only."""
    from eval.episodes import paired_difference, summarise, wilson_interval
    from eval.report_results import load_results
    from eval.results_summary import export_results, read_summary

    dest = tmp_path / "results" / "oracle"
    written = export_results(report, dest)
    assert dest / "cached" / "ambiguity" / "summary.json" in written and (dest / "cached" / "report.md").is_file()
    res = {rule: load_results(report / rule / "results") for rule in RULES}
    for rule in RULES:
        s = read_summary(dest / "cached" / rule / "summary.json")
        assert (s["stop_rule"], s["mode"], s["dataset"], s["split"]) == (rule, "cached", "data", "test")
        assert s["scenes"] == ["oracle-test-00"] and s["starts_per_scene"] == 4 and s["ci95_method"] == "wilson"
        assert len(s["settings_key"]) == 16 and s["date"].endswith("Z") and "git" in s
        assert list(s["methods"])[:3] == METHODS and s["headline_learned"] == WIDE[0]
        assert s["methods"][WIDE[0]]["headline"] and s["methods"][WIDE[1]]["acts"] == "sampled"
        for method, row in s["methods"].items():
            eps = res[rule].episodes[("dense", method)]
            m = summarise(eps)
            assert row["episodes"] == 4 and row["acc_5cm_5deg"] == pytest.approx(m["accuracy"])
            assert row["acc_20cm_90deg"] == pytest.approx(m["coarse_accuracy"])
            assert row["mean_steps"] == (None if m["steps"] is None else pytest.approx(m["steps"]))
            assert row["ci95"] == pytest.approx(wilson_interval(sum(e.success for e in eps), 4), abs=1e-4)
        other = RULES[1 - RULES.index(rule)]
        d = paired_difference(res[rule].episodes[("dense", "random")], res[other].episodes[("dense", "random")])
        assert s["versus_stop_rules"][other]["random"]["difference"] == pytest.approx(d["difference"], abs=1e-4)
    # The fixture wrote the primary rule's own report (the command line writes every rule's) and the combined one.
    assert not (dest / "cached" / "paper" / "report.md").exists()
    for folder in (dest / "cached" / "ambiguity", dest / "cached"):
        md = (folder / "report.md").read_text()
        assert "![curve](figures/curve.png)" in md and (folder / "figures" / "curve.png").is_file()
        assert "trajectories-oracle-test-00.png`: in the full report, not committed" in md
    assert sorted(p.name for p in (dest / "cached" / "figures").iterdir()) == ["curve-paper.png", "curve.png"]


def test_the_oracle_ceiling_is_a_line_and_a_column_never_a_method_row(report):
    """The oracle (eval/oracle.py) is given the true pose: the report shows it as the ceiling, not as a method."""
    from eval.report_tables import CEILING_COLUMN

    md = (report / "report.md").read_text()
    assert "Oracle ceiling (not a method):" in md and CEILING_COLUMN in md
    metrics = json.loads((report / "metrics.json").read_text())
    ceiling = metrics["oracle_ceiling"]
    scene = ceiling["scenes"]["oracle-test-00"]
    assert scene["starts"] == 4 and scene["max_steps"] == 25 and scene["replay_disagreements"] == 0
    assert ceiling["overall"]["accuracy"] == 100.0 * scene["reached"] / 4
    assert not any("oracle" in r["method"].lower() or "oracle" in r["label"].lower() for r in metrics["overall"])
    for t in metrics["tables"].values():
        assert not any("oracle" in str(row[0]).lower() for row in t["rows"])
    # Nothing the methods reached on these starts lies above it.
    best = max(r["accuracy"] for r in metrics["per_scene"] if r["stream"] == "dense")
    assert scene["accuracy"] >= best
    assert (report / "oracle_ceiling.json").is_file()  # cached beside the report
