"""Split-function training, routing and the versioned forest artifact."""

from __future__ import annotations

import json

import numpy as np
import pytest

from aclkit.exchange import read_7scenes_frame, read_7scenes_intrinsics
from aclkit.fileio import FormatError
from policy.relocaliser.features import compute_features, grid_keypoints
from policy.relocaliser.forest import DEFAULT_FOREST, Forest, ForestTrainingConfig, load_default_forest, train_forest, train_tree

TINY = ForestTrainingConfig(n_trees=2, max_depth=6, n_depth_features=8, n_colour_features=8,
                            examples_per_frame=1500, examples_per_tree=3000, candidate_features=8,
                            candidate_thresholds=4, min_examples_leaf=20)


@pytest.fixture(scope="module")
def real_frames(seven_scenes):
    frames = [read_7scenes_frame(seven_scenes, f"frame-{i:06d}")[0] for i in (0, 20, 40)]
    return read_7scenes_intrinsics(seven_scenes, 640, 480), frames


@pytest.fixture(scope="module")
def tiny_forest(real_frames):
    return train_forest([real_frames], TINY, np.random.default_rng(0))


def test_tree_finds_the_informative_feature():
    rng = np.random.default_rng(1)
    X = rng.normal(size=(4000, 6)).astype(np.float32)
    Y = np.zeros((4000, 3), np.float32)
    Y[:, 0] = np.where(X[:, 4] > 0.3, 5.0, -5.0)  # world x is decided by feature 4 alone
    cfg = ForestTrainingConfig(n_trees=1, max_depth=1, candidate_features=32, candidate_thresholds=16,
                               min_examples_leaf=10)
    feature, threshold, left = train_tree(X, Y, cfg, rng)
    assert feature[0] == 4 and abs(threshold[0] - 0.3) < 0.1
    assert left[0] == 1 and (feature[1:] == -1).all()


def test_forest_structure_and_routing_agree(tiny_forest, real_frames):
    intr, frames = real_frames
    assert tiny_forest.n_trees == 2
    assert all(1 < n <= 2 ** TINY.max_depth for n in tiny_forest.leaves_per_tree())
    f = frames[1]
    kp = grid_keypoints(f.color, f.depth, intr)
    lazy = tiny_forest.route(f.color, f.depth, kp)
    stored = tiny_forest.route_features(compute_features(f.color, f.depth, kp, tiny_forest.features))
    np.testing.assert_array_equal(lazy, stored)  # on-the-fly features equal the stored ones bit for bit
    # Leaves of tree 0 come before those of tree 1 in the global numbering.
    n0 = tiny_forest.leaves_per_tree()[0]
    assert lazy[:, 0].max() < n0 <= lazy[:, 1].min()


def test_training_is_deterministic_under_a_seed(real_frames, tiny_forest):
    again = train_forest([real_frames], TINY, np.random.default_rng(0))
    np.testing.assert_array_equal(again.feature, tiny_forest.feature)
    np.testing.assert_array_equal(again.threshold, tiny_forest.threshold)


def test_artifact_round_trip_and_version_check(tiny_forest, tmp_path):
    path = tmp_path / "forest.npz"
    tiny_forest.save(path)
    loaded = Forest.load(path)
    for name in ("feature", "threshold", "left", "leaf", "roots"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(tiny_forest, name))
    assert loaded.config == TINY
    arrays = tiny_forest.to_arrays()
    meta = json.loads(str(arrays["meta"]))
    meta["version"] = 999
    arrays["meta"] = np.array(json.dumps(meta))
    np.savez(tmp_path / "future.npz", **arrays)
    with pytest.raises(FormatError, match="version"):
        Forest.load(tmp_path / "future.npz")
    with pytest.raises(FormatError, match="not found"):
        Forest.load(tmp_path / "missing.npz")
    cut = tmp_path / "cut.npz"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(FormatError, match="cut.npz.*unreadable forest artifact"):
        Forest.load(cut)


def test_shipped_forest_loads():
    forest = load_default_forest()
    assert DEFAULT_FOREST.stat().st_size < 5_000_000
    assert forest.n_trees == 5 and forest.config.max_depth == 15
    assert forest.features.count == 256
    assert forest.provenance["scenes"] and all(s.startswith("acl-synthetic-train-") for s in forest.provenance["scenes"])
