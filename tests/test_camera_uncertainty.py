"""Camera uncertainty U_cu (coloured ICP against the scene model) and the stop rule."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from aclkit.conventions import Intrinsics, PlanarPose, invert_pose, pose_error, world_from_cam_planar
from aclkit.fileio import FormatError
from policy.camera_uncertainty.clouds import colored_cloud, strided_intrinsics, subsample
from policy.camera_uncertainty.estimator import CameraUncertaintyEstimator, model_renderer
from policy.camera_uncertainty.icp import (CHECKED_ICP, DEFAULT_ICP, PAPER_ICP, ICPConfig, pixel_stride, register, relative_pose_uncertainty)
from policy.camera_uncertainty.uncertainty import ICP_FAILED, CameraUncertainty
from policy.scene.renderer import scene_renderer
from policy.camera_uncertainty.analysis import perturb, random_rotation
from policy.fixtures.synthetic_scene import SyntheticRoom

# A view of the textured corner (x = 0, y = 3) of the synthetic room: two walls, floor and ceiling,
# so every direction of motion is constrained by geometry and texture.
CORNER_VIEW = PlanarPose(1.2, 1.2, math.atan2(1.2, 1.8))


@pytest.fixture(scope="module")
def synthetic_scene(tmp_path_factory, copy_synthetic_room):
    """A complete synthetic scene folder inside a dataset folder (``<ds>/scenes/<id>``)."""
    return copy_synthetic_room(tmp_path_factory.mktemp("camera-uncertainty") / "scenes")


@pytest.fixture(scope="module")
def intr() -> Intrinsics:
    return SyntheticRoom().intrinsics


@pytest.fixture(scope="module")
def observed(synthetic_scene, intr):
    truth = world_from_cam_planar(CORNER_VIEW)
    return truth, scene_renderer(synthetic_scene, intr).render(truth)


@pytest.fixture(scope="module")
def estimator(synthetic_scene, intr):
    return CameraUncertaintyEstimator(synthetic_scene, intr)


def moved(pose: np.ndarray, deg: float, cm: float, axis=(0.3, 1.0, 0.2), direction=(1.0, 0.2, -0.4)) -> np.ndarray:
    """``pose`` rotated by ``deg`` about a fixed axis through its centre and shifted by ``cm`` along a fixed direction."""
    axis = np.asarray(axis) / np.linalg.norm(axis)
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    a = math.radians(deg)
    out = pose.copy()
    out[:3, :3] = (np.eye(3) + math.sin(a) * k + (1 - math.cos(a)) * k @ k) @ pose[:3, :3]
    out[:3, 3] += np.asarray(direction) / np.linalg.norm(direction) * cm / 100.0
    return out


# ------------------------------------------------------------------ pixels and configuration


@pytest.mark.parametrize("stride", [1, 2, 3, 4])
def test_strided_intrinsics_cast_the_kept_pixels_rays(stride):
    intr = Intrinsics(64, 48, 50.0, 52.0, 31.0, 25.0)
    sub = strided_intrinsics(intr, stride)
    full = subsample(intr.pixel_rays(), stride)
    assert full.shape[:2] == (sub.height, sub.width)
    np.testing.assert_allclose(sub.pixel_rays(), full, atol=1e-12)


def test_pixel_stride_follows_the_focal_length():
    assert pixel_stride(Intrinsics(), DEFAULT_ICP) == 4  # 640x480, fx = 480 -> fx 120
    assert pixel_stride(Intrinsics(320, 240, 240.0, 240.0, 160.0, 120.0), DEFAULT_ICP) == 2
    assert pixel_stride(Intrinsics(), PAPER_ICP) == 1


def test_config_rejects_bad_values():
    for bad in (dict(voxel_sizes_m=(0.1, 0.05), iterations=(3,)), dict(voxel_sizes_m=(), iterations=()),
                dict(voxel_sizes_m=(0.0,), iterations=(3,)), dict(iterations=(30, -1, 10)),
                dict(backend="cuda"), dict(max_focal_px=0.0), dict(lambda_geometric=1.5), dict(normal_max_nn=2)):
        with pytest.raises(ValueError):
            ICPConfig(**bad)


def test_confident_is_strict_and_never_for_a_failure():
    assert CameraUncertainty(4.99, 4.99, True).confident()
    assert not CameraUncertainty(5.0, 1.0, True).confident()
    assert not CameraUncertainty(1.0, 5.0, True).confident()
    assert CameraUncertainty(19.0, 19.0, True).confident(20.0, 20.0)
    assert not ICP_FAILED.confident() and not ICP_FAILED.confident(1e9, 1e9)
    assert (ICP_FAILED.rotation_deg, ICP_FAILED.translation_cm, ICP_FAILED.converged) == (100.0, 100.0, False)


def test_colored_cloud_drops_invalid_depth(intr):
    depth = np.full((intr.height, intr.width), 2.0, np.float32)
    depth[0, :10] = 0.0
    depth[1, :10] = np.nan
    depth[2, :10] = np.inf
    depth[3, :10] = -1.0
    color = np.full((intr.height, intr.width, 3), 255, np.uint8)
    pts, cols = colored_cloud(color, depth, intr)
    assert len(pts) == intr.width * intr.height - 40
    assert np.all(np.isfinite(pts)) and np.allclose(pts[:, 2], 2.0) and np.allclose(cols, 1.0)
    expected = intr.backproject(np.where(np.isfinite(depth) & (depth > 0), depth, 0.0)).reshape(-1, 3)
    np.testing.assert_allclose(pts, expected[np.isfinite(depth.ravel()) & (depth.ravel() > 0)])


# ------------------------------------------------------------------ registration


def test_ours_equals_open3d_on_the_same_clouds(synthetic_scene, intr, observed, estimator):
    """Our implementation against Open3D's, on identical full-resolution clouds: the same algorithm."""
    truth, frame = observed
    ref_renderer = model_renderer(synthetic_scene / "model" / "mesh.ply", intr)
    for deg, cm in ((3.0, 4.0), (6.0, 2.0)):
        estimate = moved(truth, deg, cm)
        ref = ref_renderer.render(estimate)
        ours = relative_pose_uncertainty(frame.color, frame.depth, ref.color, ref.depth, intr,
                                         dataclasses.replace(DEFAULT_ICP, max_focal_px=None))
        theirs = relative_pose_uncertainty(frame.color, frame.depth, ref.color, ref.depth, intr, PAPER_ICP)
        assert ours.converged and theirs.converged
        assert abs(ours.rotation_deg - theirs.rotation_deg) < 1e-3
        assert abs(ours.translation_cm - theirs.translation_cm) < 1e-3


def test_icp_recovers_a_known_perturbation_exactly_on_the_true_mesh(synthetic_scene, intr, observed):
    """Reference rendered from the same mesh as the observation: ICP must find inv(estimate) @ truth."""
    truth, frame = observed
    renderer = scene_renderer(synthetic_scene, intr)
    for deg, cm in ((2.0, 3.0), (4.0, 1.0), (1.0, 8.0)):
        estimate = moved(truth, deg, cm)
        ref = renderer.render(estimate)
        stride = pixel_stride(intr, DEFAULT_ICP)
        reg = register(*colored_cloud(frame.color, frame.depth, intr, stride),
                       *colored_cloud(ref.color, ref.depth, intr, stride), DEFAULT_ICP)
        # the views' frusta differ by the perturbation: a few % of the reference lies outside the observation
        assert reg.transform is not None and reg.reference_overlap > 0.9
        rot, trans = pose_error(reg.transform, invert_pose(estimate) @ truth)
        assert rot < 0.2 and trans < 0.5, (deg, cm, rot, trans)


def test_estimator_recovers_a_known_perturbation_against_the_scene_model(observed, estimator):
    """Against the fused scene model (the realistic case) U_cu tracks the true error."""
    truth, frame = observed
    for deg, cm in ((0.0, 0.0), (2.0, 3.0), (4.0, 1.0), (8.0, 8.0)):
        u = estimator(frame.color, frame.depth, moved(truth, deg, cm))
        assert u.converged
        assert abs(u.rotation_deg - deg) < 0.5 and abs(u.translation_cm - cm) < 1.5, (deg, cm, u)


def test_stop_rule_is_monotone_in_the_perturbation(observed, estimator):
    truth, frame = observed
    steps = np.arange(0, 9)  # 0 .. 8 deg together with 0 .. 12 cm
    verdicts = [estimator(frame.color, frame.depth, moved(truth, 1.0 * s, 1.5 * s)).confident() for s in steps]
    assert verdicts[0] and not verdicts[-1], verdicts
    assert all(a >= b for a, b in zip(verdicts, verdicts[1:])), verdicts  # once not confident, never again
    # the true error crosses 5 cm at step 3.33: the verdict flips within a step of it
    flip = verdicts.index(False)
    assert 3 <= flip <= 5, verdicts


def test_overlap_check_rejects_a_reference_the_camera_does_not_see(synthetic_scene, intr, observed):
    """The model predicts an object at the estimate that the observation lacks: the paper's rule is
    confident (the rest aligns perfectly), the overlap check is not."""
    truth, frame = observed
    ref = scene_renderer(synthetic_scene, intr).render(truth)
    depth = ref.depth.copy()
    h, w = depth.shape
    depth[:, w // 4: 3 * w // 4] *= 0.6  # a wide panel in front of the walls the observation does not contain
    plain = relative_pose_uncertainty(frame.color, frame.depth, ref.color, ref.depth, intr, CHECKED_ICP)
    assert plain.confident()  # the true reference passes the check
    assert relative_pose_uncertainty(frame.color, frame.depth, ref.color, depth, intr, DEFAULT_ICP).confident()
    assert relative_pose_uncertainty(frame.color, frame.depth, ref.color, depth, intr, CHECKED_ICP) == ICP_FAILED
    stride = pixel_stride(intr, DEFAULT_ICP)
    reg = register(*colored_cloud(frame.color, frame.depth, intr, stride),
                   *colored_cloud(ref.color, depth, intr, stride), DEFAULT_ICP)
    assert 0.4 < reg.reference_overlap < CHECKED_ICP.min_reference_overlap


def test_deterministic(observed, estimator, synthetic_scene, intr):
    truth, frame = observed
    estimate = moved(truth, 3.0, 3.0)
    a = estimator(frame.color, frame.depth, estimate)
    b = estimator(frame.color, frame.depth, estimate)
    c = CameraUncertaintyEstimator(synthetic_scene, intr)(frame.color, frame.depth, estimate)
    assert a == b == c


# ------------------------------------------------------------------ failures are values, not exceptions


@pytest.mark.parametrize("config", [DEFAULT_ICP, dataclasses.replace(PAPER_ICP, max_focal_px=120.0)],
                         ids=["ours", "open3d"])
def test_garbage_input_gives_icp_failed(observed, intr, config):
    truth, frame = observed
    zeros = np.zeros_like(frame.depth)
    nan = np.full_like(frame.depth, np.nan)
    inf = np.full_like(frame.depth, np.inf)
    for depth in (zeros, nan, inf):
        assert relative_pose_uncertainty(frame.color, depth, frame.color, frame.depth, intr, config) == ICP_FAILED
        assert relative_pose_uncertainty(frame.color, frame.depth, frame.color, depth, intr, config) == ICP_FAILED
    far = frame.depth + 50.0  # the same picture 50 m further: no point within any correspondence distance
    assert relative_pose_uncertainty(frame.color, frame.depth, frame.color, far, intr, config) == ICP_FAILED


def test_estimator_failures_give_icp_failed(observed, estimator):
    truth, frame = observed
    assert estimator(frame.color, frame.depth, None) == ICP_FAILED
    assert estimator(frame.color, frame.depth, np.full((4, 4), np.nan)) == ICP_FAILED
    outside = world_from_cam_planar(PlanarPose(100.0, 100.0, 0.0))  # far outside the room, sees nothing
    assert estimator.reference(outside).depth.max() == 0.0
    assert estimator(frame.color, frame.depth, outside) == ICP_FAILED
    assert estimator(np.zeros_like(frame.color), np.zeros_like(frame.depth), truth) == ICP_FAILED


def test_mismatched_images_raise(observed, intr, estimator):
    truth, frame = observed
    with pytest.raises(ValueError, match="observed frame"):
        relative_pose_uncertainty(frame.color[:-1], frame.depth[:-1], frame.color, frame.depth, intr)
    with pytest.raises(ValueError, match="reference frame"):
        relative_pose_uncertainty(frame.color, frame.depth, frame.color[:, :-1], frame.depth, intr)
    with pytest.raises(ValueError, match="4x4"):
        estimator(frame.color, frame.depth, np.eye(3))


# ------------------------------------------------------------------ the analysis command


def test_perturbation_has_the_drawn_magnitude():
    rng = np.random.default_rng(0)
    pose = world_from_cam_planar(PlanarPose(1.0, 2.0, 0.3))
    for _ in range(20):
        out = perturb(pose, 10.0, rng)
        deg, cm = pose_error(out, pose)
        assert 0 <= deg <= 10.0 + 1e-9 and 0 <= cm <= 10.0 + 1e-9
        assert np.allclose(out[:3, :3].T @ out[:3, :3], np.eye(3))
    r = random_rotation(math.radians(7.0), rng)
    assert math.isclose(math.degrees(math.acos((np.trace(r) - 1) / 2)), 7.0, abs_tol=1e-9)


def test_stop_rule_analysis_command_writes_and_resumes(synthetic_scene, tmp_path, capsys):
    from policy.camera_uncertainty.analysis import main

    dataset, out = synthetic_scene.parent.parent, tmp_path / "analysis"
    args = ["--data", str(dataset), "--samples", "6", "--chunk", "4", "--paper-every", "3", "--out", str(out)]
    assert main(args) == 0
    summary = json.loads((out / "stop_rule.json").read_text())
    assert (out / "stop_rule_histogram.png").stat().st_size > 1000
    assert summary["overall"]["samples"] == 6
    assert summary["by_kind"]["relocaliser"]["samples"] == 3 and summary["by_kind"]["perturbed"]["samples"] == 3
    for key in ("5/5", "20/20"):
        s = summary["overall"][key]
        assert s["claimed_and_truly_within"] <= min(s["claimed_within"], s["truly_within"])
    assert summary["paper_config_comparison"]["samples"] == 2
    rules = summary["overall"]["rules"]
    assert rules["paper"]["5/5"] == summary["overall"]["5/5"]  # the same rule, decided by StopRule.fires
    claimed = [rules[n]["5/5"]["claimed_within"] for n in ("paper", "checked", "ambiguity")]
    assert claimed == sorted(claimed, reverse=True)  # each adds checks to the one before
    assert summary["extra_evidence"]["candidates"] <= claimed[0]
    chunks = sorted((out / "rows" / synthetic_scene.name).glob("chunk-*.json"))
    assert len(chunks) == 2
    before = {p: p.read_bytes() for p in chunks}
    capsys.readouterr()
    assert main(args) == 0  # a rerun computes nothing and gives the same numbers
    assert {p: p.read_bytes() for p in chunks} == before
    assert json.loads((out / "stop_rule.json").read_text())["overall"] == summary["overall"]
    with pytest.raises(FormatError, match="seed"):
        main(args + ["--seed", "1"])


# ------------------------------------------------------------------ the stop rules beyond the paper's

from policy.camera_uncertainty.stop_rules import (AMBIGUITY_RULE, PAPER_RULE, REFINE_ICP, STOP_RULES, RivalEvidence, StopEvidence, StopRule, StopRuleChecker)

TWIN_OFFSET_M = 10.0  # the twin room of the ambiguous model, along x


def shifted(pose: np.ndarray, dx: float) -> np.ndarray:
    out = pose.copy()
    out[0, 3] += dx
    return out


@pytest.fixture(scope="module")
def twin_model(synthetic_scene, tmp_path_factory):
    """A scene model of two identical rooms, TWIN_OFFSET_M apart: the wrong room explains every frame."""
    import open3d as o3d

    from aclkit.scene_format import SceneLayout
    from policy.scene.model import MESH_NAME

    mesh = o3d.io.read_triangle_mesh(str(SceneLayout(synthetic_scene).scene_model / MESH_NAME))
    twin = o3d.geometry.TriangleMesh(mesh)
    twin.translate((TWIN_OFFSET_M, 0.0, 0.0))
    root = tmp_path_factory.mktemp("twin")
    model = SceneLayout(root).scene_model
    model.mkdir(parents=True)
    assert o3d.io.write_triangle_mesh(str(model / MESH_NAME), mesh + twin)
    return root


def test_ambiguity_rule_refuses_the_wrong_twin_and_fires_on_the_right_pose(twin_model, intr, observed):
    truth, frame = observed
    checker = StopRuleChecker.for_scene(twin_model, intr, AMBIGUITY_RULE)
    paper = StopRuleChecker.for_scene(twin_model, intr, PAPER_RULE)
    wrong = shifted(truth, TWIN_OFFSET_M)  # the twin room: 10 m off, the model there looks the same
    assert pose_error(wrong, truth)[1] > 900
    # The paper's rule fires on the wrong twin: the model rendered there aligns with the observation.
    assert paper(frame.color, frame.depth, wrong).stop
    # Ours: the relocaliser's other hypothesis (the right room) explains the frame as well -> ambiguous.
    decision = checker(frame.color, frame.depth, wrong, [truth])
    assert not decision.stop
    rival = decision.evidence.rivals[0]
    assert rival.uncertainty.confident() and rival.separation_cm > 900
    # On the right pose with hypotheses that do not explain the frame otherwise (one the same pose a few cm
    # off, which ICP corrects onto it; one turned 90 degrees, which does not align), it still fires.
    near = moved(truth, 2.0, 3.0)
    turned = truth @ np.array([[0.0, 0.0, 1.0, 0.0], [0.0, 1.0, 0.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0, 0, 0, 1.0]])
    decision = checker(frame.color, frame.depth, truth, [near, turned])
    assert decision.stop, decision
    assert decision.evidence.refined is not None and decision.evidence.refined.confident()
    seps = [r.separation_cm for r in decision.evidence.rivals]
    assert seps[0] < 2.0  # the near hypothesis lands on the same pose: not a rival
    # Both the twin and the truth proposed: the frame cannot tell them apart, neither is accepted.
    assert not checker(frame.color, frame.depth, truth, [wrong]).stop
    # The paper's rule and ours agree where there is nothing to refuse; a far-off estimate is no candidate.
    far = checker(frame.color, frame.depth, moved(truth, 10.0, 20.0), [truth])
    assert not far.stop and far.evidence.rivals is None and far.extra_ms == 0.0


def _evidence(cm=1.0, deg=1.0, overlap=0.95, source=0.95, refined=(1.0, 1.0), rivals=()):
    from policy.camera_uncertainty.uncertainty import CameraUncertainty

    return StopEvidence(CameraUncertainty(deg, cm, True), overlap, source,
                        None if refined is None else CameraUncertainty(refined[1], refined[0], True),
                        None if rivals is None else tuple(
                            RivalEvidence(CameraUncertainty(d, c, True), ov, sd, sc) for c, d, ov, sc, sd in rivals))


def test_stop_rule_verdicts_from_evidence():
    rule = StopRule(min_reference_overlap=0.8, refine=REFINE_ICP, check_rivals=True)
    assert rule.fires(_evidence())
    assert not rule.fires(_evidence(cm=5.0))  # strictly below lambda_cu
    assert not rule.fires(_evidence(overlap=0.79))
    assert not rule.fires(_evidence(refined=(5.2, 1.0)))  # the refined U_cu says outside
    assert rule.fires(_evidence(rivals=[(1.0, 1.0, 0.9, 10.0, 10.0)]))  # a rival 10 cm / 10 deg away: the same pose
    assert not rule.fires(_evidence(rivals=[(1.0, 1.0, 0.9, 25.0, 0.0)]))  # 25 cm away and as good: ambiguous
    assert not rule.fires(_evidence(rivals=[(1.0, 1.0, 0.9, 0.0, 90.0)]))  # turned by 90 degrees
    assert rule.fires(_evidence(rivals=[(1.0, 1.0, 0.5, 300.0, 90.0)]))  # a far rival failing the overlap check
    assert rule.fires(_evidence(rivals=[(7.0, 1.0, 0.9, 300.0, 90.0)]))  # a far rival outside 5 cm
    assert not dataclasses.replace(rule, rival_factor=2.0).fires(_evidence(rivals=[(7.0, 1.0, 0.9, 300.0, 90.0)]))
    assert not StopRule(min_source_overlap=0.9).fires(_evidence(source=0.85))
    assert PAPER_RULE.fires(_evidence(overlap=0.1, source=0.1, refined=None, rivals=None))
    assert not PAPER_RULE.reads_evidence and AMBIGUITY_RULE.reads_evidence and STOP_RULES["ambiguity"] is AMBIGUITY_RULE
    with pytest.raises(ValueError, match="refined"):
        rule.fires(_evidence(refined=None))
    with pytest.raises(ValueError, match="rivals"):
        rule.fires(_evidence(rivals=None))
    assert not rule.fires(_evidence(cm=30.0, refined=None, rivals=None))  # no candidate: nothing more needed
    assert rule.with_thresholds(20.0, 20.0).fires(_evidence(cm=15.0, refined=(15.0, 1.0)))
