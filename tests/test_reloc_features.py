"""Depth-adaptive pixel-difference features and grid keypoints against hand-computed values."""

from __future__ import annotations

import numpy as np
import pytest

from aclkit.conventions import Intrinsics
from policy.relocaliser.features import DEPTH_CHANNEL, FeatureSet, Keypoints, compute_features, grid_keypoints, random_feature_set


def _tiny_frame() -> tuple[np.ndarray, np.ndarray]:
    depth = np.full((8, 8), 2.0, dtype=np.float32)
    depth[3, 6] = 2.5  # the pixel the first offset lands on
    depth[5, 4] = 0.0  # an invalid pixel another offset lands on
    color = np.zeros((8, 8, 3), dtype=np.uint8)
    color[4, 4] = (10, 20, 30)  # the keypoint
    color[3, 6] = (200, 100, 50)
    color[0, 7] = (0, 255, 0)  # top-right corner, reached by clamping
    return color, depth


def _keypoint(depth: np.ndarray, x: int, y: int) -> Keypoints:
    d = np.array([depth[y, x]], dtype=np.float32)
    return Keypoints(np.array([x], np.int32), np.array([y], np.int32), d, np.zeros((1, 3), np.float32),
                     np.zeros((1, 3), np.uint8))


def test_features_match_hand_computed_values():
    color, depth = _tiny_frame()
    # Offsets are pixel-metres: divided by the keypoint depth (2 m) they give pixels.
    offsets = np.array([
        [4.0, -2.0],    # depth: (+2, -1) px -> (6, 3): 2500 - 2000 = 500 mm
        [0.0, 2.0],     # depth: (0, +1) px -> (4, 5): invalid depth reads 0 -> 0 - 2000 = -2000 mm
        [-3.0, 0.0],    # depth: -1.5 px truncates toward zero to -1 -> (3, 4): 2000 - 2000 = 0
        [4.0, -2.0],    # colour channel 0 at (6, 3): 200 - 10 = 190
        [4.0, -2.0],    # colour channel 2 at (6, 3): 50 - 30 = 20
        [100.0, -100.0],  # colour channel 1, far outside: clamped to (7, 0): 255 - 20 = 235
    ], dtype=np.float32)
    channels = np.array([DEPTH_CHANNEL, DEPTH_CHANNEL, DEPTH_CHANNEL, 0, 2, 1], dtype=np.int8)
    feats = compute_features(color, depth, _keypoint(depth, 4, 4), FeatureSet(offsets, channels))
    np.testing.assert_array_equal(feats, [[500.0, -2000.0, 0.0, 190.0, 20.0, 235.0]])
    assert feats.dtype == np.float32


def test_offsets_scale_with_depth():
    # The same metric offset reaches half as many pixels at twice the depth.
    depth = np.full((1, 40), 1.0, dtype=np.float32)
    depth[0, 10:] = 2.0
    depth[0, 30] = 3.0
    depth[0, 15] = 1.5
    color = np.zeros((1, 40, 3), np.uint8)
    fs = FeatureSet(np.array([[10.0, 0.0]], np.float32), np.array([DEPTH_CHANNEL], np.int8))
    near = compute_features(color, depth, _keypoint(depth, 5, 0), fs)  # 1 m: +10 px -> x = 15 (1.5 m)
    far = compute_features(color, depth, _keypoint(depth, 25, 0), fs)  # 2 m: +5 px -> x = 30 (3 m)
    np.testing.assert_array_equal(near, [[500.0]])
    np.testing.assert_array_equal(far, [[1000.0]])


def test_grid_keypoints_positions_validity_and_backprojection():
    intr = Intrinsics(16, 12, 20.0, 22.0, 8.0, 6.0)
    depth = np.full((12, 16), 1.5, dtype=np.float32)
    depth[2, 2] = 0.0        # invalid
    depth[6, 10] = np.nan    # NaN counts as invalid
    depth[10, 14] = -1.0     # so does a negative depth
    color = np.random.default_rng(0).integers(0, 256, (12, 16, 3), dtype=np.uint8)
    kp = grid_keypoints(color, depth, intr, step=4)
    grid = {(x, y) for y in (2, 6, 10) for x in (2, 6, 10, 14)}
    assert set(zip(kp.xs.tolist(), kp.ys.tolist())) == grid - {(2, 2), (10, 6), (14, 10)}
    expected = intr.backproject(np.where(np.isfinite(depth) & (depth > 0), depth, 0.0))[kp.ys, kp.xs]
    np.testing.assert_allclose(kp.cam, expected, rtol=1e-6)
    np.testing.assert_array_equal(kp.colour, color[kp.ys, kp.xs])


def test_bad_inputs_raise_value_error():
    intr = Intrinsics(16, 12, 20.0, 20.0, 8.0, 6.0)
    with pytest.raises(ValueError):
        grid_keypoints(np.zeros((12, 16, 3), np.float32), np.ones((12, 16), np.float32), intr)
    with pytest.raises(ValueError):
        grid_keypoints(np.zeros((12, 16, 3), np.uint8), np.ones((10, 16), np.float32), intr)
    with pytest.raises(ValueError):
        grid_keypoints(np.zeros((12, 16, 3), np.uint8), np.ones((12, 16), np.float32), intr, step=0)
    with pytest.raises(ValueError):
        FeatureSet(np.zeros((3, 2), np.float32), np.array([0, 1, 5], np.int8))
    with pytest.raises(ValueError):
        FeatureSet(np.full((1, 2), np.nan, np.float32), np.array([0], np.int8))


def test_random_feature_set_is_seeded_and_in_range():
    a = random_feature_set(np.random.default_rng(3), 16, 8, 65.0, 130.0)
    b = random_feature_set(np.random.default_rng(3), 16, 8, 65.0, 130.0)
    np.testing.assert_array_equal(a.offsets, b.offsets)
    assert a.count == 24 and (a.channels[:16] == DEPTH_CHANNEL).all() and set(a.channels[16:]) <= {0, 1, 2}
    assert np.abs(a.offsets[:16]).max() <= 65.0 and np.abs(a.offsets[16:]).max() <= 130.0
