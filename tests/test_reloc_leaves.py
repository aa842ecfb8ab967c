"""Leaf reservoirs (reservoir sampling statistics) and really-quick-shift modes."""

from __future__ import annotations

import numpy as np
import pytest

from policy.relocaliser.leaves import ModeConfig, Modes, Reservoirs, compute_modes, pixel_modes, update_modes


def test_reservoir_keeps_every_example_with_equal_probability():
    # Stream 50 examples into a 10-slot reservoir, many times: each example
    # must survive with probability 10 / 50 (algorithm R's guarantee).
    capacity, stream, trials = 10, 50, 3000
    rng = np.random.default_rng(0)
    kept = np.zeros(stream)
    for _ in range(trials):
        res = Reservoirs(1, capacity)
        pos = np.zeros((stream, 3), np.float32)
        pos[:, 0] = np.arange(stream)
        res.add(np.zeros(stream, np.int64), pos, np.zeros((stream, 3), np.uint8), rng)
        assert res.seen[0] == stream and res.fill[0] == capacity
        ids = res.positions[0, :, 0].astype(int)
        assert len(set(ids.tolist())) == capacity  # no example stored twice
        kept[ids] += 1
    p = capacity / stream
    sd = np.sqrt(trials * p * (1 - p))
    assert np.all(np.abs(kept - trials * p) < 4.5 * sd)  # every example, 4.5 sigma
    chi2 = float((((kept - trials * p) ** 2) / (trials * p)).sum())
    assert chi2 < 100.0  # 49 degrees of freedom: p-value ~1e-5 at 100


def test_reservoir_fills_in_order_before_sampling():
    res = Reservoirs(3, 4)
    pos = np.arange(9, dtype=np.float32).reshape(3, 3)
    res.add(np.array([2, 2, 0]), pos, np.zeros((3, 3), np.uint8), np.random.default_rng(0))
    np.testing.assert_array_equal(res.seen, [1, 0, 2])
    np.testing.assert_array_equal(res.positions[2, :2], pos[:2])
    assert res.dirty.tolist() == [True, False, True]
    with pytest.raises(ValueError):
        res.add(np.array([3]), pos[:1], np.zeros((1, 3), np.uint8), np.random.default_rng(0))
    with pytest.raises(ValueError):
        res.add(np.array([0]), np.full((1, 3), np.nan, np.float32), np.zeros((1, 3), np.uint8),
                np.random.default_rng(0))


def _blobs(rng):
    a = rng.normal([0.0, 0.0, 1.0], 0.01, (120, 3))
    b = rng.normal([1.0, 0.5, 1.0], 0.01, (60, 3))
    c = rng.normal([3.0, 3.0, 3.0], 0.01, (10, 3))  # too small to be a mode
    pts = np.concatenate([a, b, c]).astype(np.float32)
    cols = np.concatenate([np.full((120, 3), 200), np.full((60, 3), 40), np.full((10, 3), 0)]).astype(np.uint8)
    perm = rng.permutation(len(pts))
    return pts[perm], cols[perm], a, b


def test_quick_shift_finds_the_blobs_largest_first():
    rng = np.random.default_rng(2)
    pts, cols, a, b = _blobs(rng)
    res = Reservoirs(1, 256)
    res.add(np.zeros(len(pts), np.int64), pts, cols, rng)
    counts, (mean, icov, lognorm, colour, count) = compute_modes(res, np.array([0]), ModeConfig())
    assert counts.tolist() == [2]
    np.testing.assert_array_equal(count, [120, 60])
    np.testing.assert_allclose(mean[0], a.mean(0), atol=1e-5)
    np.testing.assert_allclose(mean[1], b.mean(0), atol=1e-5)
    np.testing.assert_array_equal(colour, [[200, 200, 200], [40, 40, 40]])
    cov = np.cov(a.T, bias=True) + 1e-6 * np.eye(3)
    np.testing.assert_allclose(icov[0], np.linalg.inv(cov), rtol=1e-3)
    np.testing.assert_allclose(lognorm[0], -0.5 * np.log((2 * np.pi) ** 3 * np.linalg.det(cov)), rtol=1e-4)
    # At most max_modes, and min_cluster_size filters.
    assert compute_modes(res, np.array([0]), ModeConfig(max_modes=1))[0].tolist() == [1]
    assert compute_modes(res, np.array([0]), ModeConfig(min_cluster_size=100))[0].tolist() == [1]
    assert compute_modes(res, np.array([0]), ModeConfig(min_cluster_size=200))[0].tolist() == [0]


def test_incremental_update_equals_full_recomputation():
    rng = np.random.default_rng(4)
    res = Reservoirs(5, 64)
    pts, cols, _, _ = _blobs(rng)
    res.add(rng.integers(0, 3, len(pts)), pts, cols, rng)
    modes = update_modes(Modes.empty(5), res, ModeConfig(min_cluster_size=5))
    assert not res.dirty.any()
    res.add(np.full(40, 4), pts[:40], cols[:40], rng)  # only leaf 4 changes
    incremental = update_modes(modes, res, ModeConfig(min_cluster_size=5))
    res.dirty[:] = True
    full = update_modes(Modes.empty(5), res, ModeConfig(min_cluster_size=5))
    for name in ("start", "mean", "inv_cov", "log_norm", "colour", "count"):
        np.testing.assert_array_equal(getattr(incremental, name), getattr(full, name))
    assert incremental.per_leaf()[4] > 0


def test_pixel_modes_merge_trees_largest_first():
    # Leaf 0 has modes of 50 and 10 points, leaf 1 one of 30, leaf 2 none.
    modes = Modes(np.array([0, 2, 3, 3]), np.zeros((3, 3), np.float32), np.zeros((3, 3, 3), np.float32),
                  np.zeros(3, np.float32), np.zeros((3, 3), np.uint8), np.array([50, 10, 30], np.int32))
    idx, n = pixel_modes(np.array([[0, 1], [2, 2], [1, 0]]), modes, max_per_pixel=2)
    assert n.tolist() == [2, 0, 2]
    assert idx[0].tolist() == [0, 2] and idx[2].tolist() == [0, 2]  # 50, then 30; 10 falls off
