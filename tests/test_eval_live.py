"""Live perception (render + relocalise + ICP every step and every look-ahead) through the evaluation harness.

The scene is the real synthetic scene folder (basis stream, fused scene model,
adapted relocaliser: ``policy.fixtures.synthetic_scene``) with oracle uncertainty files
(``policy.fixtures.oracle_scene``) so no uncertainty stage has to run: live mode reads only
the U_cd map (Scene-descent) and the test starts from them.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from aclkit import uncertainty_format as uf
from aclkit.scene_format import read_traversable_map
from eval import protocol as P
from eval.episodes import read_results
from policy.fixtures.oracle_scene import oracle_lattice


@pytest.fixture(scope="module")
def live_scene(tmp_path_factory):
    from policy.fixtures.synthetic_scene import SyntheticRoom, write_synthetic_scene
    from policy.scene_uncertainty.test_starts import select_test_starts
    from policy.scene_uncertainty.camera_driven import fill_camera_driven

    root = tmp_path_factory.mktemp("live") / "synthetic-test-00"
    layout = write_synthetic_scene(root, SyntheticRoom(scan_spacing_m=1.5, scan_headings=6))
    tmap = read_traversable_map(layout.traversable_map)
    lat = oracle_lattice(tmap, spacing=0.5)
    uf.write_lattice(root, lat, {"oracle": True})
    u = fill_camera_driven(tmap, lat.positions, lat.camera_driven(frames="world"))
    uf.write_camera_driven(root, u)
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(0, 6, 512), rng.uniform(0, 3, 512), rng.uniform(0, 2.5, 512), rng.uniform(0, 1, 512)]
    uf.write_world_driven(root, pts.astype(np.float32))
    uf.write_test_starts(root, select_test_starts(u, tmap, 2, 0.5, 0.5, rng).poses)
    return root.name, root


def test_live_episodes_are_real_and_reproducible(live_scene, tmp_path):
    methods = ["no-movement", "camera-descent-t1"]
    config = P.EvalConfig(mode="live", workers=1, max_steps=2)
    runs = []
    for name in ("a", "b"):
        units = P.plan_units({"dense": [live_scene]}, methods, config, tmp_path / name)
        P.run_units(units, config, tmp_path / name, progress=False)
        runs.append({u.method: read_results(u.path)[1] for u in units})
    for m in methods:
        a = [json.dumps({k: v for k, v in e.to_json().items() if k not in ("wall_s", "cpu_s")}) for e in runs[0][m]]
        b = [json.dumps({k: v for k, v in e.to_json().items() if k not in ("wall_s", "cpu_s")}) for e in runs[1][m]]
        assert a == b  # RANSAC and motion noise come from the seeded environment
    for e in runs[0]["camera-descent-t1"]:
        assert e.lookahead_queries == 3 * e.n_steps
        for s in e.steps:
            # Live camera uncertainty: an ICP result (finite, not the lattice's 0.5 / 100 oracle values) or the
            # no-estimate value.
            assert math.isfinite(s.cu_deg) and 0 <= s.cu_deg <= 100
            assert (s.estimate is None) == (not math.isfinite(s.error_cm))
    lat = uf.read_lattice(live_scene[1])
    cus = {round(s.cu_cm, 3) for eps in runs[0].values() for e in eps for s in e.steps}
    assert cus - {0.5, 100.0}, "camera uncertainties are the lattice's, not live ICP results"
    assert lat.n_nodes > 0


def _run(scene, tmp, name, mode, methods, max_steps=2):
    config = P.EvalConfig(mode=mode, workers=1, max_steps=max_steps)
    units = P.plan_units({"dense": [scene]}, methods, config, tmp / name / "results")
    P.run_units(units, config, tmp / name / "results", progress=False)
    return tmp / name


def test_live_against_cached_agreement(live_scene, tmp_path):
    import dataclasses

    from aclkit.fileio import FormatError
    from eval.mode_agreement import mode_agreement, read_agreement, write_agreement
    from eval.report import write_report
    from eval.report_results import load_results
    from eval.results_summary import export_results

    methods = ["no-movement", "turn-around"]
    cached = _run(live_scene, tmp_path, "cached", "cached", methods)
    live = _run(live_scene, tmp_path, "live", "live", methods)
    path = write_agreement(live, cached)
    record = read_agreement(live)
    assert path.is_file() and record["stop_rule"] and set(record["methods"]) == set(methods)
    res_c, res_l = load_results(cached / "results"), load_results(live / "results")
    for m, row in record["methods"].items():
        c, lv = res_c.episodes[("dense", m)], res_l.episodes[("dense", m)]
        assert row["starts"] == len(c) == len(lv) == 2
        acc_c = 100.0 * sum(e.success for e in c) / len(c)
        acc_l = 100.0 * sum(e.success for e in lv) / len(lv)
        assert row["fine"]["cached"]["acc"] == pytest.approx(acc_c)
        assert row["fine"]["live"]["acc"] == pytest.approx(acc_l)
        assert row["fine"]["difference"] == pytest.approx(acc_l - acc_c)
        lo, hi = row["fine"]["ci95"]
        assert row["fine"]["agree"] == (lo <= 0.0 <= hi)
        assert row["live_cpu_s_per_episode"] > 0
    # the report shows it, and the committed results carry it beside the live summary
    write_report(live, frames=False)
    assert "Live against cached perception" in (live / "report.md").read_text()
    written = export_results(live, tmp_path / "committed")
    assert any(p.name == "live_vs_cached.json" and p.parent.parent.name == "live" for p in written)

    # A live run every start of which fails against a cached run every start of which succeeds: no agreement.
    def forced(res, ok):
        for key, eps in res.episodes.items():
            res.episodes[key] = [dataclasses.replace(e, steps=[dataclasses.replace(s, success=ok) for s in e.steps])
                                 for e in eps]
        return res

    worse = mode_agreement(forced(load_results(cached / "results"), True), forced(load_results(live / "results"), False))
    assert all(r["fine"]["difference"] == -100.0 and not r["fine"]["agree"] for r in worse["methods"].values())
    assert set(worse["disagree_5cm_5deg"]) == set(methods)
    # Not a cached and a live run of one protocol: refused, naming why.
    with pytest.raises(FormatError, match="a cached and a live"):
        mode_agreement(res_c, res_c)
    other = _run(live_scene, tmp_path, "live-3", "live", ["no-movement"], max_steps=3)
    with pytest.raises(FormatError, match="max_steps"):
        mode_agreement(res_c, load_results(other / "results"))


def test_versus_cached_needs_live_mode(tmp_path):
    from eval.cli import main

    assert main(["--data", str(tmp_path), "--out", str(tmp_path / "o"), "--versus-cached", str(tmp_path)]) == 2
