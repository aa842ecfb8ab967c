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


# ---------------------------------------------------------------- benchmarks/bench_lattice_fidelity.py


def _fidelity():
    from orchestrate import benchrun

    return benchrun.load("lattice_fidelity")


def _fidelity_row(scene: str, **good: bool) -> dict:
    return {"scene": scene, "offset_m": 0.1, "offset_deg": 5.0,
            **{k: {"stop": v, "correct": v, "good": v} for k, v in good.items()}}


class _FidelityCfg:
    stop_rule, stop_cm, stop_deg = "ambiguity", 5.0, 5.0


def test_lattice_fidelity_counts_agreement_and_the_second_look():
    """Four poses by hand: live_a succeeds at 1, live_b at 2 of the 3 live_a missed (gain 2/3), the cached
    mode at 2; every rate and agreement is what counting gives."""
    from pathlib import Path

    B = _fidelity()
    r = _fidelity_row
    rows = [r("s", cached=True, live_a=True, live_b=True, live_node=True),
            r("s", cached=True, live_a=False, live_b=True, live_node=False),
            r("s", cached=False, live_a=False, live_b=True, live_node=False),
            r("s", cached=False, live_a=False, live_b=False, live_node=True)]
    m = B.summarise(rows, [Path("s")], 4, 1.0, 2.0, _FidelityCfg())["metrics"]
    assert m["poses"]["value"] == 4
    assert m["live_a_good_pct"]["value"] == 25.0 and m["live_b_good_pct"]["value"] == 75.0
    assert m["cached_good_pct"]["value"] == 50.0
    assert m["agree_live_a_vs_live_b_pct"]["value"] == 50.0
    assert m["agree_cached_vs_live_node_pct"]["value"] == 50.0
    assert m["second_look_gain_pct"]["value"] == pytest.approx(66.7)
    assert m["repeat_given_success_pct"]["value"] == 100.0
    lo, hi = B.wilson(1, 4)
    assert 0 < lo < 25 < hi < 100


def test_lattice_fidelity_run_is_deterministic(live_scene, monkeypatch):
    """Three poses twice on the live scene: the same verdicts (seeded poses and RANSAC streams), and the snap
    offsets within the oracle lattice's cell (0.5 m) and half its heading step."""
    _, root = live_scene
    B = _fidelity()
    monkeypatch.setenv("ACL_BENCH_FIDELITY_SCENES", str(root))
    monkeypatch.setenv("ACL_BENCH_FIDELITY_POSES", "3")
    first, second = B.run(), B.run()
    for name in first["metrics"]:
        if name != "cpu_s_per_pose":
            assert first["metrics"][name]["value"] == second["metrics"][name]["value"], name
    m = first["metrics"]
    assert 1 <= m["poses"]["value"] <= 3
    assert 0 <= m["mean_snap_offset_cm"]["value"] <= 100 * 0.5 / math.sqrt(2) + 1
    assert 0 <= m["mean_snap_offset_deg"]["value"] <= 180.0 / len(uf.read_lattice(root).headings) + 1e-6
    assert first["settings"]["scenes"] == [root.name]


def test_cached_revisits_are_perceived_live_when_asked(live_scene):
    """A full turn in place comes back to the start's lattice frame. Frozen, the cached mode answers it with
    the same lattice estimate; with ``Revisits.LIVE`` that revisit (and only revisits) is perceived live: a
    fresh relocaliser estimate at the true pose, reproducible with the seed. A bad value is refused by name."""
    from policy.agent.env import ActiveLocalizationEnv, EnvConfig, Revisits

    name, root = live_scene
    start = uf.read_test_starts(root)[0]

    def turn_around(revisits):
        env = ActiveLocalizationEnv([root], EnvConfig(start="test", revisits=revisits), sigma_yaw_deg=0.0)
        obs, info = env.reset(seed=3, options={"scene": name, "start": start})
        keys, estimates = [info["lattice_index"]], [info["estimate"]]
        for _ in range(12):  # 12 x 30 deg
            obs, _, terminated, truncated, info = env.step(1)
            keys.append(info["lattice_index"])
            estimates.append(info["estimate"])
        return env, keys, estimates

    frozen_env, keys, frozen = turn_around(Revisits.FROZEN)
    assert keys[-1] == keys[0] and frozen_env.live_revisits == 0
    revisited = [i for i, k in enumerate(keys) if k in keys[:i]]
    assert revisited and revisited[-1] == 12
    assert np.allclose(frozen[12], frozen[0], atol=1e-6)  # the same frozen draw (the pose did not move)
    live_env, live_keys, live = turn_around("live")  # the YAML / CLI spelling
    assert live_keys == keys and live_env.live_revisits == len(revisited)
    for i in range(12):
        if i not in revisited:
            assert (live[i] is None) == (frozen[i] is None) and (live[i] is None or np.allclose(live[i], frozen[i]))
    assert live[12] is not None and not np.allclose(live[12], frozen[12], atol=1e-6)  # a live estimate
    again = turn_around(Revisits.LIVE)[2]
    assert np.allclose(again[12], live[12])
    with pytest.raises(ValueError, match="revisits"):
        EnvConfig(revisits="sometimes")


def test_look_ahead_trials_read_the_lattice_like_steps_under_live_revisits(live_scene):
    """Camera descent's look-ahead shares the episode's lattice reads with the steps: frozen, a trial at the
    start's pose reads the same frozen draw the start did; with ``Revisits.LIVE`` that trial is a revisit
    (perceived live), and a trial at a frame not yet read reads it, so a second trial there is live too."""
    from eval.baselines import LookAhead, true_pose
    from policy.agent.env import ActiveLocalizationEnv, EnvConfig, Revisits

    name, root = live_scene
    start = uf.read_test_starts(root)[0]
    counts = {}
    for revisits in (Revisits.FROZEN, Revisits.LIVE):
        env = ActiveLocalizationEnv([root], EnvConfig(start="test", revisits=revisits), sigma_yaw_deg=0.0)
        _, info = env.reset(seed=3, options={"scene": name, "start": start})
        look = LookAhead(env, info, np.random.default_rng(1), noisy=False)
        here = true_pose(info)
        look.score_at(here)  # the start's frame, read by the reset
        after_start = env.live_revisits
        turned = look.after(here, 1)
        look.score_at(turned)  # a frame nobody read yet: read now
        look.score_at(turned)  # ... and so read again
        counts[revisits] = (after_start, env.live_revisits)
    assert counts[Revisits.FROZEN] == (0, 0)
    assert counts[Revisits.LIVE] == (1, 2)
