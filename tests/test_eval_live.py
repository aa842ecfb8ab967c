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
