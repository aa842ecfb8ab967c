"""The uncertainty stage gives the same outputs whatever the number of worker processes (determinism)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from aclkit import fileio
from aclkit import uncertainty_format as uf
from aclkit.recipe import UncertaintyParams
from aclkit.scene_format import SceneLayout
from policy.scene_uncertainty import stage as um

TINY = UncertaintyParams(lattice_spacing_m=1.0, n_cd=3, n_wd_r=16, n_wd_p=1024, test_starts=10,
                         cd_chunk_nodes=3, wd_chunk_frames=5)


def test_one_worker_and_two_workers_write_identical_outputs(tmp_path, copy_synthetic_room):
    outputs = []
    for workers in (1, 2):
        scene = copy_synthetic_room(tmp_path / f"workers-{workers}")  # same name: the files mention it
        um.build_uncertainty(scene, TINY, seed=7, workers=workers)
        outputs.append(scene)
    one, two = outputs
    np.testing.assert_array_equal(uf.read_world_driven(one), uf.read_world_driven(two))
    np.testing.assert_array_equal(uf.read_camera_driven(one)[0], uf.read_camera_driven(two)[0])
    a, b = np.load(uf.lattice_path(one)), np.load(uf.lattice_path(two))
    assert sorted(a.files) == sorted(b.files)
    for key in a.files:
        if key != "meta":  # its timings differ
            np.testing.assert_array_equal(a[key], b[key], err_msg=f"lattice.npz[{key}]")
    meta = [{k: v for k, v in json.loads(str(x["meta"])).items() if k not in ("seconds", "worker_ms_per_frame")}
            for x in (a, b)]
    assert meta[0] == meta[1]
    assert fileio.sha256_file(SceneLayout(one).test_starts) == fileio.sha256_file(SceneLayout(two).test_starts)
