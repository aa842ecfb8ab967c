"""Property tests of the shared geometric conventions."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from aclkit import conventions as cv

angles = st.floats(-4 * math.pi, 4 * math.pi, allow_nan=False)
coords = st.floats(-50, 50, allow_nan=False)


def random_pose(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    pose = np.eye(4)
    pose[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    pose[:3, 3] = rng.uniform(-5, 5, 3)
    return pose


def blender_camera_matrix(x: float, y: float, z: float, yaw: float) -> np.ndarray:
    """A level Blender camera: rotation_euler (90 deg, 0, yaw) as Blender composes it (XYZ)."""
    m = np.eye(4)
    m[:3, :3] = Rotation.from_euler("xyz", [math.pi / 2, 0.0, yaw]).as_matrix()
    m[:3, 3] = [x, y, z]
    return m


@given(coords, coords, angles)
def test_planar_pose_matches_a_level_blender_camera(x, y, yaw):
    blender = blender_camera_matrix(x, y, cv.AGENT_CAMERA_HEIGHT, yaw)
    np.testing.assert_allclose(cv.opencv_from_blender_camera(blender),
                               cv.world_from_cam_planar(cv.PlanarPose(x, y, yaw)), atol=1e-9)


@given(coords, coords, angles)
def test_planar_round_trip(x, y, yaw):
    p = cv.PlanarPose(x, y, yaw)
    q = cv.planar_from_world_from_cam(cv.world_from_cam_planar(p))
    assert q.x == pytest.approx(p.x) and q.y == pytest.approx(p.y)
    assert math.cos(q.yaw - p.yaw) == pytest.approx(1.0)
    assert 0.0 <= q.yaw < 2 * math.pi


@given(coords, coords, angles, st.floats(-3, 3))
def test_forward_moves_along_the_optical_axis(x, y, yaw, d):
    p = cv.PlanarPose(x, y, yaw)
    moved = cv.world_from_cam_planar(p.forward(d))[:3, 3]
    optical_axis = cv.world_from_cam_planar(p)[:3, 2]
    np.testing.assert_allclose(moved - [x, y, cv.AGENT_CAMERA_HEIGHT], d * optical_axis, atol=1e-9)


def test_turn_left_is_counter_clockwise_seen_from_above():
    p = cv.PlanarPose(0, 0, 0)  # looking along +y
    left = p.turn(math.pi / 2).heading()
    np.testing.assert_allclose(left, [-1, 0, 0], atol=1e-12)  # +y turned left is -x
    # The camera's x axis (right) of the original pose points to +x: turning left faces away from it.
    assert cv.world_from_cam_planar(p)[:3, 0] @ left < 0


@given(angles)
def test_wrap_yaw_range(yaw):
    w = cv.wrap_yaw(yaw)
    assert 0.0 <= w < 2 * math.pi
    assert math.cos(w - yaw) == pytest.approx(1.0)


def test_wrap_yaw_never_returns_two_pi():
    # fmod(-1e-20, 2 pi) + 2 pi rounds to exactly 2 pi in float64.
    assert -1e-20 + 2 * math.pi == 2 * math.pi
    assert cv.wrap_yaw(-1e-20) == 0.0


@given(st.integers(0, 10_000))
def test_blender_flip_is_an_involution(seed):
    pose = random_pose(seed)
    np.testing.assert_allclose(cv.blender_camera_from_opencv(cv.opencv_from_blender_camera(pose)), pose, atol=1e-12)
    cv.check_rigid(cv.opencv_from_blender_camera(pose))


@given(st.integers(0, 10_000), st.integers(0, 10_000))
def test_pose_error_is_symmetric_and_zero_on_identity(sa, sb):
    a, b = random_pose(sa), random_pose(sb)
    ra, ta = cv.pose_error(a, b)
    rb, tb = cv.pose_error(b, a)
    assert ra == pytest.approx(rb, abs=1e-6) and ta == pytest.approx(tb)
    assert cv.pose_error(a, a) == pytest.approx((0.0, 0.0), abs=1e-5)
    assert 0.0 <= ra <= 180.0


@given(st.integers(0, 10_000), st.integers(0, 10_000))
def test_pose_error_is_invariant_to_a_common_world_change(sa, sw):
    a, world = random_pose(sa), random_pose(sw)
    b = a.copy()
    b[:3, 3] += [0.03, 0.0, 0.0]
    b[:3, :3] = Rotation.from_euler("z", 4, degrees=True).as_matrix() @ b[:3, :3]
    err = cv.pose_error(a, b)
    # Rotation error is invariant under any rigid world change; translation too.
    moved = cv.pose_error(world @ a, world @ b)
    assert moved == pytest.approx(err, abs=1e-6)
    assert err[0] == pytest.approx(4.0, abs=1e-6) and err[1] == pytest.approx(3.0, abs=1e-6)


@given(st.integers(0, 10_000), st.integers(0, 10_000))
def test_composition_and_inverse(sa, sb):
    a, b = random_pose(sa), random_pose(sb)
    np.testing.assert_allclose(cv.invert_pose(a) @ a, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(cv.invert_pose(a @ b), cv.invert_pose(b) @ cv.invert_pose(a), atol=1e-10)
    cv.check_rigid(a @ b)


def test_within_thresholds_are_strict_and_need_both():
    a = np.eye(4)
    b = np.eye(4)
    b[0, 3] = 0.049
    assert cv.within(a, b)
    b[0, 3] = 0.05
    assert not cv.within(a, b)
    c = np.eye(4)
    c[:3, :3] = Rotation.from_euler("z", 6, degrees=True).as_matrix()
    assert not cv.within(a, c) and cv.within(a, c, cm=5, deg=7)
    assert not cv.within(a, cv.NO_ESTIMATE) and cv.pose_error(a, cv.NO_ESTIMATE) == (math.inf, math.inf)


@pytest.mark.parametrize("bad, message", [
    (np.eye(3), "4x4"),
    (np.full((4, 4), np.nan), "NaN"),
    (np.diag([1.0, 1.0, 1.0, 2.0]), "last row"),
    (np.diag([2.0, 1.0, 1.0, 1.0]), "not rigid"),
    (np.diag([-1.0, 1.0, 1.0, 1.0]), "not rigid"),  # a reflection
])
def test_check_rigid_rejects(bad, message):
    with pytest.raises(cv.PoseError, match=message):
        cv.check_rigid(bad, "test pose")


def test_intrinsics_project_backproject_round_trip():
    intr = cv.Intrinsics()
    rng = np.random.default_rng(1)
    depth = rng.uniform(0.5, 5.0, (intr.height, intr.width)).astype(np.float32)
    pts = intr.backproject(depth).reshape(-1, 3)
    uv = intr.project(pts)
    u, v = np.meshgrid(np.arange(intr.width) + 0.5, np.arange(intr.height) + 0.5)
    np.testing.assert_allclose(uv, np.stack([u.ravel(), v.ravel()], -1), atol=1e-6)
    np.testing.assert_allclose(pts[:, 2], depth.ravel(), rtol=1e-6)
    assert intr.K[0, 0] == 480 and intr.K[0, 2] == 320 and intr.K[1, 2] == 240


def test_intrinsics_scaled_and_validation():
    small = cv.Intrinsics().scaled(0.25)
    assert (small.width, small.height, small.fx, small.cx) == (160, 120, 120.0, 80.0)
    with pytest.raises(ValueError, match="focal"):
        cv.Intrinsics(fx=0.0)
    with pytest.raises(ValueError, match="skew-free"):
        cv.Intrinsics.from_K(np.ones((3, 3)), 640, 480)


def test_planar_pose_rejects_nan_and_vertical_cameras():
    with pytest.raises(ValueError, match="finite"):
        cv.PlanarPose(float("nan"), 0, 0)
    down = np.eye(4)  # OpenCV camera with z forward = world +z: looks straight up
    with pytest.raises(ValueError, match="yaw is undefined"):
        cv.planar_from_world_from_cam(down)


@given(coords, coords, angles, st.floats(-1.2, 1.2))
def test_look_pose_tilts_the_optical_axis_up_and_keeps_yaw(x, y, yaw, pitch):
    pose = cv.world_from_cam_look(np.array([x, y, 1.4]), yaw, pitch)
    cv.check_rigid(pose)
    forward = pose[:3, 2]
    assert forward[2] == pytest.approx(math.sin(pitch), abs=1e-9)  # positive pitch looks up
    assert pose[:3, 0][2] == pytest.approx(0.0, abs=1e-9)  # no roll: the x axis stays level
    q = cv.planar_from_world_from_cam(pose)
    assert math.cos(q.yaw - yaw) == pytest.approx(1.0) and q.x == x and q.y == y
    level = cv.world_from_cam_look(np.array([x, y, cv.AGENT_CAMERA_HEIGHT]), yaw)
    np.testing.assert_allclose(level, cv.world_from_cam_planar(cv.PlanarPose(x, y, yaw)), atol=1e-12)
