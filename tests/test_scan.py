"""Basis scan planning: a smooth walk in free space, threshold keyframes, measured coverage (see also
test_scan_rooms.py: every room entered, the far-area bound, failures)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import yaml

from aclkit import fileio
from aclkit.conventions import Intrinsics, PlanarPose, rotation_error_deg, world_from_cam_planar
from aclkit.recipe import ScanParams, load_recipe
from aclkit.scene_format import SceneLayout, TraversableMap, write_traversable_map
from aclkit.synthetic import box_room
from pipeline.basis_scan import plan_basis_scan
from pipeline.coverage import sample_surface, seen_by
from pipeline.scan_trajectory import plan_trajectory, select_keyframes, sparse_keyframes

RES = 0.05


def two_rooms() -> TraversableMap:
    """Rooms [0.3, 5.3] x [0.3, 4.3] and [5.5, 9.3] x [0.3, 4.3], joined by a 0.8 m door at y in [2.0, 2.8]."""
    free = np.zeros((int(round(4.6 / RES)), int(round(9.6 / RES))), bool)

    def box(x0, x1, y0, y1):
        rows = slice(free.shape[0] - int(round(y1 / RES)), free.shape[0] - int(round(y0 / RES)))
        free[rows, int(round(x0 / RES)):int(round(x1 / RES))] = True

    box(0.3, 5.3, 0.3, 4.3)
    box(5.5, 9.3, 0.3, 4.3)
    box(5.2, 5.6, 2.0, 2.8)
    return TraversableMap(free, RES, (0.0, 0.0))


@pytest.fixture(scope="module")
def walk():
    tmap = two_rooms()
    params = ScanParams()
    return tmap, params, plan_trajectory(tmap, params, np.random.default_rng(3))


def test_the_walk_stays_in_free_space_and_visits_both_rooms(walk):
    tmap, params, traj = walk
    assert tmap.is_free(traj.positions[:, :2]).all()
    assert (traj.viewpoints[:, 0] < 5.3).any() and (traj.viewpoints[:, 0] > 5.5).any()
    steps = np.linalg.norm(np.diff(traj.positions[:, :2], axis=0), axis=1)
    assert steps.max() < 3 * params.sample_step_m  # continuous: no jumps
    assert (steps < 1e-9).any()  # it stops to look around at viewpoints


def test_the_gaze_height_and_pitch_move_smoothly_within_bounds(walk):
    _, params, traj = walk
    dyaw = np.abs(np.angle(np.exp(1j * np.diff(traj.yaw))))
    assert dyaw.max() < math.radians(10)  # no sudden turns between 2 cm samples
    assert np.abs(traj.positions[:, 2] - 1.0).max() <= params.height_jitter_m + 1e-9
    assert np.abs(traj.pitch).max() <= math.radians(params.pitch_jitter_deg) + 1e-9
    # The gaze is not locked to the walking direction: it sweeps.
    assert np.std(np.angle(np.exp(1j * np.diff(traj.yaw)))) > 0


def test_keyframes_follow_the_thresholds_exactly(walk):
    _, _, traj = walk
    keys = select_keyframes(traj, 0.5, 60.0)
    assert keys[0] == 0 and np.all(np.diff(keys) > 0)
    for a, b in zip(keys[:-1], keys[1:]):
        pa = traj.pose(a)
        for i in range(a + 1, b):  # nothing in between already crossed a threshold
            p = traj.pose(i)
            assert np.linalg.norm(p[:3, 3] - pa[:3, 3]) < 0.5 and rotation_error_deg(p[:3, :3], pa[:3, :3]) < 60
        pb = traj.pose(b)
        assert np.linalg.norm(pb[:3, 3] - pa[:3, 3]) >= 0.5 or rotation_error_deg(pb[:3, :3], pa[:3, :3]) >= 60
    assert 20 < len(keys) < 200
    np.testing.assert_array_equal(sparse_keyframes(keys), keys[::2])


def test_the_walk_is_deterministic_under_a_seed(walk):
    tmap, params, traj = walk
    again = plan_trajectory(tmap, params, np.random.default_rng(3))
    np.testing.assert_array_equal(again.positions, traj.positions)
    other = plan_trajectory(tmap, params, np.random.default_rng(4))
    assert other.positions.shape != traj.positions.shape or not np.array_equal(other.positions, traj.positions)


def test_standing_height():
    params = ScanParams(camera_height="standing", height_jitter_m=0.0)
    traj = plan_trajectory(two_rooms(), params, np.random.default_rng(0))
    np.testing.assert_allclose(traj.positions[:, 2], 1.5)


def test_a_room_with_a_single_viewpoint_gives_a_look_around_not_a_crash():
    free = np.zeros((20, 20), bool)
    free[8:12, 8:12] = True  # 20 cm x 20 cm of floor: one viewpoint, no walk
    params = ScanParams()
    traj = plan_trajectory(TraversableMap(free, RES, (0.0, 0.0)), params, np.random.default_rng(0))
    assert np.ptp(traj.positions[:, :2], axis=0).max() < 0.2  # stands (almost) still
    assert len(traj.positions) > 1 and np.ptp(traj.yaw) > math.radians(params.look_around_deg) / 2


def test_seen_by_handles_frustum_range_and_occlusion():
    intr = Intrinsics(40, 30, 30.0, 30.0, 20.0, 15.0)
    pose = world_from_cam_planar(PlanarPose(0.0, 0.0, 0.0))  # looks along +y from (0, 0, 1)
    depth = np.full((30, 40), 2.0, np.float32)  # a wall 2 m ahead
    pts = np.array([[0.0, 2.0, 1.0],   # on the wall: seen
                    [0.0, 1.0, 1.0],   # in front of the wall (not the rendered surface): not seen
                    [0.0, 3.0, 1.0],   # behind the wall: occluded
                    [0.0, -2.0, 1.0],  # behind the camera
                    [5.0, 2.0, 1.0]])  # outside the field of view
    assert seen_by(pts, pose, depth, intr, 5.0, 0.03).tolist() == [True, False, False, False, False]
    assert not seen_by(pts[:1], pose, depth, intr, 1.5, 0.03)[0]  # beyond the sensor's range


def test_surface_samples_are_uniform_by_area():
    v, t, _ = box_room((4.0, 3.0, 2.5), spacing=0.5)
    pts = sample_surface(v, t, 30000, np.random.default_rng(0))
    floor = np.mean(np.abs(pts[:, 2]) < 1e-9)
    total = 2 * (4 * 3 + 4 * 2.5 + 3 * 2.5)
    assert floor == pytest.approx(12 / total, abs=0.01)


@pytest.fixture(scope="module")
def box_scene(tmp_path_factory):
    """A scene folder with a 4 x 3 m box room: mesh and a traversable map 0.3 m from the walls."""
    root = tmp_path_factory.mktemp("scene")
    layout = SceneLayout(root)
    fileio.write_mesh_ply(layout.mesh, *box_room((4.0, 3.0, 2.5), spacing=0.1))
    free = np.zeros((60, 80), bool)
    free[6:54, 6:74] = True
    write_traversable_map(layout.traversable_map, TraversableMap(free, RES, (0.0, 0.0)))
    recipe_path = root.parent / "scan-recipe.yaml"
    recipe_path.write_text(yaml.safe_dump({"name": "scan-test", "render": {"width": 160, "height": 120,
                                                                           "focal_px": 120.0},
                                           "scan": {"coverage_target": 0.6, "coverage_samples": 4000}}))
    return layout, load_recipe(recipe_path)


def test_plan_basis_scan_records_rooms_coverage_and_the_far_area(box_scene):
    layout, recipe = box_scene
    plan = plan_basis_scan(layout.root, recipe, seed=11)
    assert plan["stream"] == "seq-50cm-60deg" and plan["sparse_stream"] == "seq-50cm-60deg-sparse"
    assert plan["sparse_keyframes"] == [k["name"] for k in plan["keyframes"][::2]]
    # No scene.yaml: the rooms are the traversable map's regions (one box room: one region).
    assert plan["rooms_from"] == "traversable map" and len(plan["rooms"]) == 1
    room = plan["rooms"][0]
    assert room["keyframes"] == len(plan["keyframes"]) and {k["room"] for k in plan["keyframes"]} == {0}
    assert 0.0 < room["coverage"] <= 1.0 and room["observable_points"] > 0 and room["viewpoints"] >= 1
    assert 0.0 < plan["coverage"] <= 1.0 and plan["coverage"] == pytest.approx(room["coverage"], abs=1e-3)
    assert plan["far_area"]["share"] <= plan["far_area"]["max_share"] and plan["far_area"]["radius_m"] == 2.0
    assert plan["trajectory_length_m"] > 0 and len(plan["viewpoints"]) == room["viewpoints"]
    for k in plan["keyframes"]:
        pose = np.array(k["world_from_cam"])
        assert 0.2 < pose[0, 3] < 3.8 and 0.2 < pose[1, 3] < 2.8
    assert layout.scan_plan.with_suffix(".png").is_file()
    # A rerun skips; an overwrite reproduces it exactly.
    mtime = layout.scan_plan.stat().st_mtime_ns
    assert plan_basis_scan(layout.root, recipe, seed=11) == plan and layout.scan_plan.stat().st_mtime_ns == mtime
    assert plan_basis_scan(layout.root, recipe, seed=11, overwrite=True) == plan


def test_observable_surface_excludes_what_a_level_camera_never_sees(tmp_path):
    from aclkit.conventions import Intrinsics
    from pipeline.coverage import observable_points
    from policy.scene.renderer import MitsubaRenderer

    fileio.write_mesh_ply(tmp_path / "room.ply", *box_room((4.0, 3.0, 2.5), spacing=0.25))
    intr = Intrinsics(80, 60, 60.0, 60.0, 40.0, 30.0)
    renderer = MitsubaRenderer(tmp_path / "room.ply", intr)
    free = np.zeros((60, 80), bool)
    free[20:40, 30:50] = True  # a 1 x 1 m patch in the middle of the room
    tmap = TraversableMap(free, RES, (0.0, 0.0))
    pts = np.array([[2.0, 0.0, 1.0],    # wall at camera height: observable
                    [0.0, 1.5, 1.2],    # another wall: observable
                    [2.0, 1.5, 2.5],    # ceiling straight above: outside a level camera's view
                    [2.0, 1.5, 0.0]])   # floor under the camera: likewise
    seen = observable_points(pts, tmap, 1.0, lambda p: renderer.render(p).depth, intr, 5.0, 0.05)
    assert seen.tolist() == [True, True, False, False]
