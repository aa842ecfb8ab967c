"""The oracle scene (``policy.fixtures.oracle_scene``) the harness tests run on passes the format's checks."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from aclkit import uncertainty_format as uf
from policy.fixtures.oracle_scene import build_oracle_scene


@pytest.fixture(scope="module")
def oracle_scene(tmp_path_factory) -> Path:
    return build_oracle_scene(tmp_path_factory.mktemp("oracle") / "oracle-test-00")


def test_oracle_scene_files_pass_the_format_checks(oracle_scene):
    lat = uf.read_lattice(oracle_scene)
    u, tmap = uf.read_camera_driven(oracle_scene)
    starts = uf.read_test_starts(oracle_scene)
    uf.read_world_driven(oracle_scene)
    free = u[tmap.free]
    assert (free <= 0.5).any() and (free == 1).any()  # both an easy and a hopeless region
    assert lat.success().any() and not lat.success().all()
    # Every start is >= 1 m from every cell with U_cd <= 0.5 (so No-movement cannot succeed).
    easy = tmap.cell_to_world(np.argwhere(tmap.free & (u <= 0.5)))
    for p in starts:
        assert np.min(np.hypot(easy[:, 0] - p.x, easy[:, 1] - p.y)) >= 1.0 - 1e-6
