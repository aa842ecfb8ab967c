"""Kabsch and preemptive RANSAC on synthetic correspondences with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from aclkit.conventions import pose_error, transform_points
from policy.relocaliser.leaves import Modes
from policy.relocaliser.ransac import RansacConfig, kabsch, preemptive_ransac


def _random_pose(rng) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = rng.uniform(-3, 3, 3)
    return T


def test_kabsch_recovers_exact_pose():
    rng = np.random.default_rng(0)
    T = _random_pose(rng)
    P = rng.uniform(-1, 1, (3, 3)) + [0, 0, 2]
    np.testing.assert_allclose(kabsch(P, transform_points(T, P)), T, atol=1e-9)
    P = rng.uniform(-1, 1, (50, 3))
    np.testing.assert_allclose(kabsch(P, transform_points(T, P)), T, atol=1e-9)


def test_kabsch_returns_a_rotation_for_mirrored_points():
    rng = np.random.default_rng(1)
    P = rng.uniform(-1, 1, (10, 3))
    Q = P * [1, 1, -1]  # a reflection: the best rotation must still have det +1
    assert np.linalg.det(kabsch(P, Q)[:3, :3]) == pytest.approx(1.0)


def test_kabsch_rejects_bad_input():
    with pytest.raises(ValueError):
        kabsch(np.zeros((2, 3)), np.zeros((2, 3)))
    with pytest.raises(ValueError):
        kabsch(np.full((3, 3), np.nan), np.zeros((3, 3)))


def _scene(rng, n=3000, outlier_rate=0.4, sigma=0.005):
    """Keypoints in front of a camera at a known pose; each pixel gets its true mode, or a wrong one."""
    T = _random_pose(rng)
    cam = np.stack([rng.uniform(-1.5, 1.5, n), rng.uniform(-1.0, 1.0, n), rng.uniform(1.0, 4.0, n)], axis=1)
    world = transform_points(T, cam)
    wrong = rng.random(n) < outlier_rate
    means = world + rng.normal(0, sigma, (n, 3))
    means[wrong] = rng.uniform(-5, 5, (int(wrong.sum()), 3))
    # A second, always wrong mode on every other pixel.
    extra = rng.uniform(-5, 5, (n, 3))
    has_extra = np.arange(n) % 2 == 0
    mean = np.concatenate([means, extra[has_extra]]).astype(np.float32)
    m = len(mean)
    icov = np.broadcast_to(np.eye(3) / sigma ** 2, (m, 3, 3)).astype(np.float32)
    lognorm = np.full(m, -0.5 * np.log((2 * np.pi * sigma ** 2) ** 3), np.float32)
    colour = np.full((m, 3), 128, np.uint8)
    modes = Modes(np.zeros(1, np.int64), mean, icov, lognorm, colour, np.full(m, 50, np.int32))
    pix_modes = np.full((n, 2), -1, np.int32)
    pix_modes[:, 0] = np.arange(n)
    pix_modes[has_extra, 1] = n + np.arange(int(has_extra.sum()))
    pix_n = np.where(has_extra, 2, 1).astype(np.int32)
    return T, cam, np.full((n, 3), 128, np.uint8), pix_modes, pix_n, modes


def test_ransac_recovers_known_pose_despite_outliers():
    rng = np.random.default_rng(5)
    T, cam, colour, pm, pn, modes = _scene(rng)
    hyps = preemptive_ransac(cam, colour, pm, pn, modes, RansacConfig(), np.random.default_rng(7))
    assert 1 <= len(hyps) <= 4
    rot, trans = pose_error(hyps[0].world_from_cam, T)
    assert rot < 0.5 and trans < 0.5  # degrees, centimetres
    # The best hypothesis explains the inlier pixels: about 60% of the final samples.
    assert hyps[0].inliers > 0.45 * 512 * 6
    assert hyps[0].energy <= min(h.energy for h in hyps[1:]) + 1e-9 or len(hyps) == 1


def test_ransac_is_deterministic_under_a_seed():
    T, cam, colour, pm, pn, modes = _scene(np.random.default_rng(6))
    a = preemptive_ransac(cam, colour, pm, pn, modes, RansacConfig(), np.random.default_rng(11))
    b = preemptive_ransac(cam, colour, pm, pn, modes, RansacConfig(), np.random.default_rng(11))
    assert len(a) == len(b)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.world_from_cam, y.world_from_cam)
        assert x.energy == y.energy and x.inliers == y.inliers


def test_ransac_gives_no_estimate_with_too_few_pixels():
    T, cam, colour, pm, pn, modes = _scene(np.random.default_rng(8), n=400)
    assert preemptive_ransac(cam, colour, pm, pn, modes, RansacConfig(), np.random.default_rng(0)) == []


def test_ransac_gives_no_estimate_when_nothing_is_consistent():
    # Pure noise correspondences in a tiny region: the 0.3 m spread test rejects every triple.
    rng = np.random.default_rng(9)
    T, cam, colour, pm, pn, modes = _scene(rng, n=1000, outlier_rate=0.0)
    modes.mean[:] = rng.uniform(0, 0.1, modes.mean.shape)
    cfg = RansacConfig(max_hypotheses=64, max_generation_attempts=200)
    assert preemptive_ransac(cam, colour, pm, pn, modes, cfg, np.random.default_rng(0)) == []


def test_ransac_checks_its_inputs():
    T, cam, colour, pm, pn, modes = _scene(np.random.default_rng(10), n=600)
    with pytest.raises(ValueError):
        preemptive_ransac(cam, colour[:5], pm, pn, modes, RansacConfig(), np.random.default_rng(0))
    bad = pn.copy()
    bad[0] = 0
    with pytest.raises(ValueError):
        preemptive_ransac(cam, colour, pm, bad, modes, RansacConfig(), np.random.default_rng(0))
    with pytest.raises(ValueError):
        RansacConfig(batch_size=0)
