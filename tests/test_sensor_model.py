"""Optional sensor realism: depth noise statistics, holes where a structured-light sensor has them, pose drift."""

from __future__ import annotations

import math

import numpy as np
import pytest

from aclkit.conventions import Intrinsics, PlanarPose, pose_error, world_from_cam_planar
from aclkit.recipe import SensorParams
from pipeline.render_basis import recorded_poses
from pipeline.sensor_model import drifted_poses, noisy_depth

INTR = Intrinsics(160, 120, 120.0, 120.0, 80.0, 60.0)
ON = SensorParams(enabled=True)


def test_axial_noise_follows_the_model_and_is_seeded():
    depth = np.full((120, 160), 2.0, np.float32)
    params = SensorParams(enabled=True, dropout=0.0, quantisation=0.0)
    a = noisy_depth(depth, INTR, params, np.random.default_rng(0))
    expected = params.noise_a_m + params.noise_b_per_m * (2.0 - 0.4) ** 2
    assert a[a > 0].std() == pytest.approx(expected, rel=0.05)
    assert abs(a[a > 0].mean() - 2.0) < 1e-3
    np.testing.assert_array_equal(a, noisy_depth(depth, INTR, params, np.random.default_rng(0)))


def test_quantisation_grows_with_depth():
    params = SensorParams(enabled=True, dropout=0.0, noise_a_m=0.0, noise_b_per_m=0.0)
    for z in (1.0, 3.0):
        out = noisy_depth(np.full((120, 160), z + 0.0011, np.float32), INTR, params, np.random.default_rng(0))
        inv = 1.0 / out.astype(np.float64) / params.quantisation
        np.testing.assert_allclose(inv, np.round(inv), atol=1e-3)
        assert abs(out[0, 0] - z) < params.quantisation * z * z  # within one step, which grows as z^2


def test_holes_out_of_range_at_far_side_of_edges_and_random():
    depth = np.full((120, 160), 2.0, np.float32)
    depth[:, 80:] = 3.0  # a step: the far side along the edge goes missing
    depth[:10] = 6.0  # beyond the range
    depth[-10:] = 0.0  # already invalid
    out = noisy_depth(depth, INTR, SensorParams(enabled=True, dropout=0.0), np.random.default_rng(1))
    assert (out[:10] == 0).all() and (out[-10:] == 0).all()
    assert (out[20:100, 80:82] == 0).all()  # far side of the 1 m jump, edge_width 2 px
    assert (out[20:100, 76:79] > 0).all()  # the near side stays (but the pixel at the jump itself)
    assert (out[20:100, 90:150] > 0).all()
    dropped = noisy_depth(np.full((120, 160), 2.0, np.float32), INTR, SensorParams(enabled=True, dropout=0.05),
                          np.random.default_rng(2))
    assert np.mean(dropped == 0) == pytest.approx(0.05, abs=0.01)


def test_grazing_surfaces_return_nothing():
    # A floor plane seen from 1 m height: far rows are seen at grazing angles.
    rays = INTR.pixel_rays()
    pose = world_from_cam_planar(PlanarPose(0, 0, 0))
    world_dirs = rays @ pose[:3, :3].T
    t = np.where(world_dirs[..., 2] < -1e-6, 1.0 / np.maximum(-world_dirs[..., 2], 1e-9), 0.0)
    depth = np.where(t > 0, t, 0).astype(np.float32)  # z-depth equals t for z=1 rays
    depth[depth > 4.4] = 0.0
    out = noisy_depth(depth, INTR, SensorParams(enabled=True, dropout=0.0), np.random.default_rng(0))
    incidence = np.degrees(np.arccos(np.abs(world_dirs[..., 2]) / np.linalg.norm(world_dirs, axis=2)))
    ok = depth > 0
    assert (out[ok & (incidence > 80)] == 0).all()
    assert (out[ok & (incidence < 70)] > 0).mean() > 0.95


def test_drift_starts_exact_grows_with_travel_and_is_zero_when_disabled():
    poses = [world_from_cam_planar(PlanarPose(0.5 * i, 0.0, 0.3 * i)) for i in range(40)]
    drifted = drifted_poses(poses, ON, np.random.default_rng(0))
    errors = [pose_error(a, b) for a, b in zip(poses, drifted)]
    assert errors[0] == (0.0, 0.0)
    assert np.mean([e[1] for e in errors[30:]]) > np.mean([e[1] for e in errors[1:10]]) > 0
    assert max(e[1] for e in errors) < 50 and max(e[0] for e in errors) < 10  # drift, not chaos
    still = drifted_poses(poses, SensorParams(enabled=True, drift_translation_per_m=0.0,
                                              drift_rotation_deg_per_rad=0.0), np.random.default_rng(0))
    for a, b in zip(poses, still):
        np.testing.assert_allclose(a, b, atol=1e-12)


def test_recorded_poses_follow_the_switch():
    plan = {"seed": 3, "keyframes": [{"name": f"frame-{i:06d}", "world_from_cam":
                                      world_from_cam_planar(PlanarPose(0.5 * i, 0, 0.2 * i)).tolist()}
                                     for i in range(5)]}
    off = recorded_poses(plan, SensorParams())
    on = recorded_poses(plan, ON)
    for k in plan["keyframes"]:
        np.testing.assert_array_equal(off[k["name"]], np.array(k["world_from_cam"]))
    assert max(pose_error(off[n], on[n])[1] for n in on) > 0
    assert all(np.array_equal(on[n], recorded_poses(plan, ON)[n]) for n in on)  # seeded
