"""The "shade" stage: lit vertex colours that behave physically and calibrate to the observed frames."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from aclkit import fileio
from aclkit.conventions import Intrinsics, world_from_cam_look
from aclkit.fileio import FormatError
from aclkit.recipe import ShadeParams, validate_shade
from aclkit.scene_format import Frame, SceneLayout, write_frame, write_intrinsics
from aclkit.synthetic import box_room, grid_quad
from pipeline import area_lights, light_transport, lighting_calibration, shading_mesh, srgb
from pipeline import vertex_lighting as vl
from pipeline.mesh_export import AreaEmitter, mitsuba_scene_xml
from policy.scene.renderer import Open3DRenderer

ROOM = (3.0, 2.5, 2.5)
# A ceiling panel (0.4 m square, 1 mm below its fitting), emitting down.
LIGHT = AreaEmitter((1.5, 1.25, 2.479), (1.0, 0.0, 0.0), (0.0, -1.0, 0.0), 0.4, 0.4, 20.0)
TABLE = (0.6, 1.1, 1.0, 1.5, 0.7)  # x0, x1, y0, y1, z of a floating table top (facing up), a shadow caster
INTR = Intrinsics(160, 120, 120.0, 120.0, 80.0, 60.0)
TRUE_EXPOSURE = light_transport.Exposure(direct=0.8, indirect=1.3, specular=0.04)
SEED = 5
FAST = ShadeParams(indirect_rays=64, penumbra_samples=6)  # test-sized gather; the defaults are for scenes


def _inward_box(size, spacing, color_fn):
    """``box_room`` with its triangles wound to face into the room (the scene format's visible side).

    The shading takes a surface's facing from its winding; box_room's triangles
    wind counter-clockwise seen from outside (the renderers never needed it).
    """
    v, t, c = box_room(size, spacing=spacing, color_fn=color_fn)
    return v, t[:, [0, 2, 1]], c


def _two_tone(p: np.ndarray) -> np.ndarray:
    """Bright and dark bands of albedo (the specular term is only identifiable with both)."""
    band = (np.floor(p[:, 0] / 0.5) + np.floor(p[:, 2] / 0.5)).astype(int) % 2
    return np.where(band[:, None] == 1, [200, 190, 170], [60, 70, 90]).astype(np.uint8)


def _room_with_light_and_table(color_fn=_two_tone) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    parts = [_inward_box(ROOM, 0.05, color_fn)]
    x0, x1, y0, y1, z = TABLE
    parts.append(grid_quad(np.array([x0, y0, z]), np.array([x1 - x0, 0, 0]), np.array([0, y1 - y0, 0]), 11, 11,
                           lambda p: np.full((len(p), 3), 120, np.uint8)))
    # The light's fitting: a quad 1 mm above the light, facing down like it.
    c = np.array(LIGHT.center) + [0, 0, 0.001]
    parts.append(grid_quad(c + [-0.2, -0.2, 0], np.array([0, 0.4, 0]), np.array([0.4, 0, 0]), 9, 9,
                           lambda p: np.full((len(p), 3), 255, np.uint8)))
    verts, tris, cols, offset = [], [], [], 0
    for v, t, col in parts:
        verts.append(v)
        tris.append(t + offset)
        cols.append(col)
        offset += len(v)
    return np.concatenate(verts), np.concatenate(tris).astype(np.int32), np.concatenate(cols)


def _poses() -> list[np.ndarray]:
    out = []
    for i, yaw in enumerate(np.linspace(0, 2 * math.pi, 8, endpoint=False)):
        pitch = (-0.5, 0.3)[i % 2]
        out.append(world_from_cam_look(np.array([1.5 + 0.3 * math.cos(yaw), 1.25, 1.2]), float(yaw), pitch))
    return out


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    """A scene folder whose 'Cycles' frames show the model's lighting at a known exposure."""
    root = tmp_path_factory.mktemp("shade") / "scene"
    layout = SceneLayout(root)
    v, t, c = _room_with_light_and_table()
    fileio.write_mesh_ply(layout.mesh, v, t, c)
    fileio.write_text(layout.mitsuba_scene, mitsuba_scene_xml(layout.mesh.name, [LIGHT]))
    fileio.write_json(layout.scan_plan, {"stream": "seq-test"})
    # The observed frames: the same lighting (same seed, so the same samples) at TRUE_EXPOSURE,
    # rendered by an independent ray caster from a mesh of display colours.
    rng = np.random.default_rng([SEED, FAST.seed_stream])
    lit = light_transport.light_mesh(v, t, c, [LIGHT], FAST, rng)
    truth = root.parent / "truth.ply"
    fileio.write_mesh_ply(truth, lit.vertices, lit.triangles, srgb.display_uint8(lit.linear(TRUE_EXPOSURE)))
    stream = layout.stream("seq-test")
    write_intrinsics(stream / "intrinsics.yaml", INTR)
    renderer = Open3DRenderer(truth, INTR)
    for i, pose in enumerate(_poses()):
        f = renderer.render(pose)
        write_frame(stream, Frame(f"frame-{i:06d}", f.color, f.depth, pose))
    return root


@pytest.fixture(scope="module")
def shaded(scene) -> dict:
    return vl.shade_scene(scene, SEED, FAST)


# ------------------------------------------------------------------ physics


def test_polygon_irradiance_matches_numerical_integration():
    corners = area_lights.light_corners(LIGHT)
    nl = area_lights.light_normal(LIGHT)
    rng = np.random.default_rng(0)
    p = np.column_stack([rng.uniform(0.5, 2.5, 60), rng.uniform(0.3, 2.2, 60), rng.uniform(1.6, 2.45, 60)])
    n = rng.normal(size=(60, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)  # many see the light only partly above their horizon
    exact = area_lights.polygon_irradiance(p, n, corners)
    s = (np.arange(300) + 0.5) / 300
    uu, vv = np.meshgrid(s, s)
    q = (np.asarray(LIGHT.center) + (uu.reshape(-1, 1) - 0.5) * 0.4 * np.asarray(LIGHT.u_axis)
         + (vv.reshape(-1, 1) - 0.5) * 0.4 * np.asarray(LIGHT.v_axis))
    for pi, ni, e in zip(p, n, exact):
        d = q - pi
        r2 = (d * d).sum(axis=1)
        numeric = (np.maximum(d @ ni, 0) * np.maximum(-(d @ nl), 0) / r2 ** 2).sum() * 0.16 / len(q)
        assert e == pytest.approx(numeric, rel=2e-3, abs=1e-5)
    assert (exact == 0).any() and (exact > 0).any()  # both a light below the horizon and one above


def test_inverse_square_falloff_and_no_false_shadows():
    small = AreaEmitter((0.0, 0.0, 3.0), (1.0, 0.0, 0.0), (0.0, -1.0, 0.0), 0.02, 0.02, 50.0)
    floor = grid_quad(np.array([-5.0, -5.0, -1.0]), np.array([10.0, 0, 0]), np.array([0, 10.0, 0]), 3, 3,
                      lambda p: np.zeros((len(p), 3), np.uint8))
    caster = shading_mesh.RayCaster(floor[0], floor[1])  # nothing between the light and the points
    p = np.array([[0, 0, 2.5], [0, 0, 2.0], [0, 0, 1.0]])
    n = np.tile([0.0, 0.0, 1.0], (3, 1))
    e = light_transport.direct_irradiance(caster, p, n, [small], ShadeParams(), np.random.default_rng(0))
    d = 3.0 - p[:, 2]
    np.testing.assert_allclose(e, small.radiance * 0.02 * 0.02 / d ** 2, rtol=1e-3)
    assert e[0] / e[1] == pytest.approx(4.0, rel=1e-3) and e[0] / e[2] == pytest.approx(16.0, rel=1e-3)


def test_a_shadowed_point_is_darker():
    v, t, _ = _room_with_light_and_table()
    caster = shading_mesh.RayCaster(v, t)
    x0, x1, y0, y1, _z = TABLE
    cx = 1.5  # the light's nadir; the free point mirrors the shadowed one about it
    under = np.array([(x0 + x1) / 2, (y0 + y1) / 2, 0.0])
    free = np.array([2 * cx - under[0], under[1], 0.0])
    # Seen from x = 0.94 the table's edge (x = 1.1 at z = 0.7) cuts through the light (x 1.3-1.7): a penumbra.
    edge = np.array([0.94, under[1], 0.0])
    points = np.stack([under, free, edge])
    n = np.tile([0.0, 0.0, 1.0], (3, 1))
    e = light_transport.direct_irradiance(caster, points, n, [LIGHT], ShadeParams(), np.random.default_rng(0))
    unoccluded = area_lights.polygon_irradiance(points, n, area_lights.light_corners(LIGHT)) * LIGHT.radiance
    assert e[1] == pytest.approx(unoccluded[1], rel=1e-9)  # nothing in the way: exactly the analytic value
    assert e[0] == 0.0  # the table hides the whole light from the point below it
    assert 0.1 * unoccluded[2] < e[2] < 0.9 * unoccluded[2]


def test_closed_room_balances_interreflected_energy():
    """In a closed room every reflected watt lands on a wall: the area mean of each bounce is rho times the last."""
    rho_srgb = 188  # linear albedo ~0.503
    v, t, c = _inward_box(ROOM, 0.1, lambda p: np.full((len(p), 3), rho_srgb, np.uint8))
    rho = float(srgb.srgb_to_linear(rho_srgb / 255.0))
    _, area = shading_mesh.face_normals(v.astype(np.float64), t)
    vertex_area = np.bincount(t.ravel(), weights=np.repeat(area / 3, 3), minlength=len(v))
    means = {}
    for bounces in (1, 4):
        settings = ShadeParams(bounces=bounces, indirect_rays=144, max_edge_m=0.2)
        lit = light_transport.light_mesh(v, t, c, [LIGHT], settings, np.random.default_rng(1))
        weights = vertex_area  # no vertex is split at max_edge 0.2 > 0.1 spacing * sqrt(2)
        assert len(lit.vertices) == len(v)
        means[bounces] = (np.average(lit.e_direct, weights=weights),
                          np.average(lit.e_indirect.mean(axis=1), weights=weights))
    e_d, e_1 = means[1]
    # All the light's power (pi L A for a Lambertian emitter) lands on the room's surfaces.
    power = math.pi * LIGHT.radiance * LIGHT.u_len * LIGHT.v_len
    assert e_d * vertex_area.sum() == pytest.approx(power, rel=0.01)
    assert e_1 == pytest.approx(rho * e_d, rel=0.02)
    assert means[4][1] == pytest.approx(e_d * (rho + rho ** 2 + rho ** 3 + rho ** 4), rel=0.02)
    assert means[4][0] == e_d  # the direct term does not depend on the bounces


# ------------------------------------------------------------------ mesh


def test_subdivision_is_conforming_and_interpolates_attributes():
    v, t, _ = _inward_box((2.0, 1.5, 1.2), 0.5, None)
    v2, t2, attr = shading_mesh.subdivide_long_edges(v, t, v[:, :1] * 2.0 + 1.0, 0.1)
    edges = np.concatenate([t2[:, [0, 1]], t2[:, [1, 2]], t2[:, [2, 0]]])
    length = np.linalg.norm(v2[edges[:, 0]] - v2[edges[:, 1]], axis=1)
    assert length.max() <= 0.1 + 1e-9
    n0, a0 = shading_mesh.face_normals(v.astype(np.float64), t)
    n2, a2 = shading_mesh.face_normals(v2, t2)
    assert a2.sum() == pytest.approx(a0.sum(), rel=1e-9)
    for axis in np.eye(3).tolist() + (-np.eye(3)).tolist():  # the winding (facing) of every part survives
        assert a2[(n2 @ axis) > 0.999].sum() == pytest.approx(a0[(n0 @ axis) > 0.999].sum(), rel=1e-9)
    # No T-junction: an edge used by one triangle only lies on a quad's rim, so those edges add up to the rims.
    key = np.sort(edges, axis=1)
    _, inverse, count = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    single = count[inverse.ravel()] == 1
    rims = sum(2 * (a + b) for a, b in ((2.0, 1.5), (2.0, 1.5), (2.0, 1.2), (2.0, 1.2), (1.5, 1.2), (1.5, 1.2)))
    assert length[single].sum() == pytest.approx(rims, rel=1e-9)
    np.testing.assert_allclose(attr[:, 0], v2[:, 0] * 2.0 + 1.0, atol=1e-6)


def test_area_lights_round_trip_through_the_mitsuba_description(tmp_path):
    window = AreaEmitter((0.002, 1.0, 1.5), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0), 0.8, 0.6, 3.0)
    path = tmp_path / "scene.xml"
    fileio.write_text(path, mitsuba_scene_xml("scene.ply", [LIGHT, window]))
    back = area_lights.read_area_lights(path)
    assert len(back) == 2
    for a, b in zip(back, [LIGHT, window]):
        np.testing.assert_allclose(area_lights.light_corners(a), area_lights.light_corners(b), atol=1e-12)
        np.testing.assert_allclose(area_lights.light_normal(a), area_lights.light_normal(b), atol=1e-12)
        assert a.radiance == b.radiance
    fileio.write_text(path, '<scene version="3.0.0"><shape type="sphere"><emitter type="area"/></shape></scene>')
    with pytest.raises(FormatError, match="scene.xml.*rectangle"):
        area_lights.read_area_lights(path)


# ------------------------------------------------------------- calibration


def test_fit_exposure_recovers_known_factors_despite_outliers():
    rng = np.random.default_rng(3)
    n = 4000
    rho = srgb.srgb_to_linear(rng.uniform(0.05, 0.95, (n, 3)))
    e_d, e_i = rng.uniform(0, 2.0, n), rng.uniform(0.1, 0.8, (n, 3))
    truth = light_transport.Exposure(1.1, 0.7, 0.03)
    samples = lighting_calibration.Samples(rho, e_d, e_i, np.zeros((n, 3)), np.zeros((n, 3)), np.zeros(n, int))
    samples.observed = samples.predict(truth) + rng.normal(0, 1 / 255, (n, 3))
    samples.observed[:200] = 1.0  # specular highlights
    fit = lighting_calibration.fit_exposure(samples)
    assert fit.direct == pytest.approx(1.1, rel=0.02)
    assert fit.indirect == pytest.approx(0.7, rel=0.05)
    assert fit.specular == pytest.approx(0.03, abs=0.005)


def test_stage_recovers_the_exposure_of_the_observed_frames(shaded):
    got = shaded["exposure"]
    assert got["direct"] == pytest.approx(TRUE_EXPOSURE.direct, rel=0.03)
    assert got["indirect"] == pytest.approx(TRUE_EXPOSURE.indirect, rel=0.1)
    assert got["specular"] == pytest.approx(TRUE_EXPOSURE.specular, abs=0.01)
    held = shaded["held_out"]
    assert held["lit_calibrated"]["mean_abs_levels"] < 2.0  # quantisation and interpolation only
    assert held["lit_calibrated"]["mean_abs_levels"] < held["lit_uncalibrated"]["mean_abs_levels"]
    assert held["unlit_albedo"]["mean_abs_levels"] > 5 * held["lit_calibrated"]["mean_abs_levels"]


def test_lit_mesh_shows_light_shadow_and_the_lights_themselves(scene, shaded):
    layout = SceneLayout(scene)
    v, t, c = fileio.read_mesh_ply(layout.lit_mesh)
    assert len(v) == shaded["vertices"] and shaded["emitter_vertices"] > 0
    x0, x1, y0, y1, _z = TABLE
    floor = np.abs(v[:, 2]) < 1e-6
    rows = (v[:, 1] > y0 + 0.1) & (v[:, 1] < y1 - 0.1)
    under = floor & rows & (v[:, 0] > x0 + 0.1) & (v[:, 0] < x1 - 0.1)
    mirrored = floor & rows & (v[:, 0] > 3.0 - x1 + 0.1) & (v[:, 0] < 3.0 - x0 - 0.1)  # the same, about x = 1.5
    # The irradiance the colours carry, free of the (banded) albedo: radiance / (rho + specular).
    rho = srgb.srgb_to_linear(_two_tone(v.astype(np.float64)) / 255.0)
    lit = srgb.srgb_to_linear(c / 255.0) / (rho + shaded["exposure"]["specular"])
    assert np.median(lit[under]) < 0.5 * np.median(lit[mirrored])  # the table's shadow
    fitting = np.abs(v[:, 2] - (LIGHT.center[2] + 0.001)) < 1e-6
    assert (c[fitting] == 255).all()  # the camera sees the light's radiance (clipped to white)


def test_stage_is_deterministic_and_reruns_to_the_same_bytes(scene, shaded):
    layout = SceneLayout(scene)
    first = (layout.lit_mesh.read_bytes(), layout.lit_mesh.with_suffix(".json").read_bytes())
    again = vl.shade_scene(scene, SEED, FAST)
    assert (layout.lit_mesh.read_bytes(), layout.lit_mesh.with_suffix(".json").read_bytes()) == first
    assert "seconds" in again and "seconds" not in fileio.read_json(layout.lit_mesh.with_suffix(".json"))
    other = vl.shade_mesh(*fileio.read_mesh_ply(layout.mesh), [LIGHT], FAST, np.random.default_rng(99))
    assert not np.array_equal(other.colors, fileio.read_mesh_ply(layout.lit_mesh)[2])  # the seed matters


def test_stage_failures_name_the_file(tmp_path):
    class Spec:
        seed = 1

    recipe = tmp_path / "recipe.yaml"
    fileio.write_yaml(recipe, {"name": "t"})
    work = tmp_path / "work"
    v, t, c = _inward_box((2.0, 2.0, 2.0), 0.5, None)
    fileio.write_mesh_ply(SceneLayout(work).mesh, v, t, c)
    fileio.write_text(SceneLayout(work).mitsuba_scene, mitsuba_scene_xml("scene.ply", []))
    reason = vl.stage_shade(Spec(), recipe, work)
    assert reason and "scene.xml" in reason and "no area emitters" in reason
    fileio.write_text(SceneLayout(work).mitsuba_scene, mitsuba_scene_xml("scene.ply", [LIGHT]))
    reason = vl.stage_shade(Spec(), recipe, work)
    assert reason and "scan.json" in reason  # calibration needs the rendered basis stream
    assert not SceneLayout(work).lit_mesh.exists()
    fileio.write_yaml(recipe, {"name": "t", "shade": {"bounces": -1}})
    reason = vl.stage_shade(Spec(), recipe, work)
    assert reason and "recipe.yaml" in reason and "shade.bounces" in reason


def test_shade_params_validation_names_the_key():
    with pytest.raises(FormatError, match="shade.max_edge_m"):
        validate_shade(ShadeParams(max_edge_m=0.0), "r.yaml")
    assert validate_shade(ShadeParams(), "r.yaml") == ShadeParams()
