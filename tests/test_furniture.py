"""Furniture with parts and curves: closed outward-facing solids, real sizes, seeded, repeated copies identical;
the off-axis area share of default scenes, its metadata field, and the traversable map under turned furniture."""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import replace

import numpy as np
import pytest
import yaml

from aclkit.recipe import MapParams, SceneParams
from pipeline.furniture import Group, Member, MaterialLibrary, TemplateFactory, single
from pipeline.furnishing import _group_in_frame
from pipeline.geometry import Box, box_panels
from pipeline.materials import Material
from pipeline.meshing import build_mesh
from pipeline.scene_plan import plan_scene
from pipeline.shapes import (DEGENERATE_AREA_M2, Solid, cylinder, ellipsoid, lathe, mesh_of, off_axis_area_fraction,
                             ribbon, rounded_box, rot_z, signed_volume, triangle_areas)
from pipeline.traversable import compute_map

# Template bounds (w, d, h ranges in metres), loose around the real ranges each module cites.
TYPES = {
    "bed": ((0.95, 2.0), (2.05, 2.2), (0.9, 1.21)),
    "sofa": ((1.35, 2.5), (0.85, 1.0), (0.76, 0.95)),
    "armchair": ((0.8, 1.2), (0.85, 1.0), (0.76, 0.95)),
    "chair": ((0.40, 0.52), (0.40, 0.60), (0.76, 0.94)),
    "stool": ((0.30, 0.52), (0.30, 0.52), (0.45, 0.68)),
    "office_chair": ((0.55, 0.66), (0.55, 0.75), (0.85, 1.25)),
    "table": ((1.0, 1.8), (0.75, 1.0), (0.72, 1.35)),
    "coffee_table": ((0.7, 1.4), (0.5, 0.9), (0.40, 1.05)),
    "desk": ((1.2, 1.6), (0.6, 0.76), (1.05, 1.35)),
    "shelf": ((0.8, 1.2), (0.28, 0.36), (1.7, 2.0)),
    "cabinet": ((0.8, 2.0), (0.39, 0.52), (0.75, 1.5)),
    "nightstand": ((0.40, 0.52), (0.35, 0.47), (0.8, 1.15)),
    "lamp": ((0.3, 0.46), (0.3, 0.46), (1.4, 1.8)),
    "plant": ((0.3, 1.05), (0.3, 1.05), (0.3, 1.4)),
    "radiator": ((0.45, 1.44), (0.08, 0.16), (0.35, 0.7)),
    "curtain": ((0.33, 0.55), (0.05, 0.14), (2.25, 2.32)),
    "picture": ((0.4, 0.9), (0.03, 0.031), (0.3, 0.7)),
    "rug": ((1.2, 2.2), (0.9, 1.6), (0.01, 0.011)),
}


def _build(kind: str, seed: int):
    lib = MaterialLibrary()
    factory = TemplateFactory(lib, repetition=0.6, clutter=0.6)
    return getattr(factory, kind)(np.random.Generator(np.random.PCG64(seed))), lib


def _check_closed(solid: Solid, where: str) -> None:
    v, f = mesh_of(solid, 0.05)
    area = triangle_areas(v, f)
    assert area.min() > DEGENERATE_AREA_M2, where
    t = v[f]
    n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    # A closed surface's area-weighted normals cancel; facing outwards it encloses a positive volume.
    assert np.linalg.norm(n.sum(0)) / 2 <= 1e-6 * area.sum() + 1e-12, where
    assert signed_volume(v, f) > 0, where


@pytest.mark.parametrize("kind", sorted(TYPES))
def test_every_type_is_closed_outward_sized_and_seeded(kind):
    for seed in range(4):
        t, lib = _build(kind, seed)
        assert t.parts, kind
        solids = 0
        for i, (part, mat) in enumerate(t.parts):
            assert mat in lib.materials, (kind, mat)
            if isinstance(part, Solid):
                assert part.materials() <= set(lib.materials), (kind, part.materials())
                solids += 1
                _check_closed(part, f"{kind} seed {seed} part {i}")
        assert solids > 0, f"{kind} has no curved or bevelled part"
        (w0, w1), (d0, d1), (h0, h1) = TYPES[kind]
        w, d, h = t.bounds.size
        assert w0 <= w <= w1 and d0 <= d <= d1 and h0 <= h <= h1, (kind, seed, (w, d, h))
    a, b = _build(kind, 7)[0], _build(kind, 7)[0]
    c = _build(kind, 8)[0]
    pts = lambda tpl: np.concatenate([np.asarray(p.lo + p.hi) for p, _ in tpl.parts])  # noqa: E731
    assert len(a.parts) == len(b.parts) and np.array_equal(pts(a), pts(b))
    assert len(a.parts) != len(c.parts) or not np.array_equal(pts(a), pts(c))


def test_primitives_are_closed_and_outward():
    x = np.linspace(0.0, 0.6, 25)
    shapes = {
        "sharp box": rounded_box(0, 0, 0, 1, 2, 3, 0.0),
        "rounded box": rounded_box(0, 0, 0, 1, 0.5, 0.3, 0.05, corner=0.1, dome_top=0.02, dome_bottom=0.01),
        "cylinder": cylinder(0, 0, 0, 0.5, 1.0, 24, r_top=0.3),
        "sphere": ellipsoid(0, 0, 0, 1, 1, 1, 32, 16),
        "shell": lathe(0, 0, [(0.2, 0), (0.12, 0.25), (0.115, 0.25), (0.195, 0.0), (0.2, 0)], 32, closed_profile=True),
        "ribbon": ribbon(np.stack([x, 0.04 * np.sin(x * 30)], 1), 0.01, 0, 2),
    }
    for name, s in shapes.items():
        _check_closed(s, name)
    v, f = mesh_of(shapes["sharp box"], 0.1)
    assert signed_volume(v, f) == pytest.approx(6.0)
    v, f = mesh_of(shapes["sphere"], 0.1)
    assert signed_volume(v, f) == pytest.approx(4 / 3 * math.pi, rel=0.03)


def test_off_axis_share_of_boxes_and_turned_boxes():
    box = rounded_box(0, 0, 0, 1.0, 1.0, 1.0, 0.0)
    v, f = mesh_of(box)
    assert off_axis_area_fraction(v, f) == 0.0
    v, f = mesh_of(box.placed(rot_z(math.radians(45))))
    assert off_axis_area_fraction(v, f) == pytest.approx(4 / 6)  # the four sides, not top and bottom
    v, f = mesh_of(box.placed(rot_z(math.radians(8))))
    assert off_axis_area_fraction(v, f) == 0.0  # within 10 degrees of the axes


def _copies_congruent(a: np.ndarray, b: np.ndarray) -> float:
    """Residual (m) of the best rigid map of vertex set a onto b (same order)."""
    ca, cb = a - a.mean(0), b - b.mean(0)
    u, _, vt = np.linalg.svd(ca.T @ cb)
    r = u @ vt
    return float(np.abs(ca @ r - cb).max())


def test_repeated_templates_mesh_to_identical_geometry_and_colours():
    """Copies of one template (repetition, similar rooms) carry the same parts: solids mesh to the same triangles
    and colours up to a rigid motion, boxes keep their sizes (up to the quarter turn)."""
    params = replace(SceneParams(), repetition=1.0, similar_rooms_probability=1.0, rooms_min=2, rooms_max=3)
    checked = 0
    for seed in range(6):
        try:
            plan = plan_scene(params, 45.0, np.random.Generator(np.random.PCG64(seed)), seed)
        except ValueError:
            continue
        by_template = defaultdict(list)
        for o in plan.objects:
            by_template[o.template].append(o)
        for objs in by_template.values():
            first = objs[0]
            for other in objs[1:]:
                assert len(other.parts) == len(first.parts)
                for (a, ma), (b, mb) in zip(first.parts, other.parts):
                    assert ma == mb
                    if not isinstance(a, Solid):
                        assert sorted(a.size[:2]) == pytest.approx(sorted(b.size[:2])) and a.size[2] == pytest.approx(b.size[2])
                        continue
                    for pa, pb in zip(a.surfaces(ma), b.surfaces(mb)):
                        va, uva, fa = pa.mesh(0.05)
                        vb, uvb, fb = pb.mesh(0.05)
                        assert np.array_equal(fa, fb) and np.array_equal(uva, uvb)
                        assert _copies_congruent(va, vb) < 1e-9
                    checked += 1
    assert checked >= 20


def test_default_scene_plans_are_at_least_five_percent_off_axis():
    params = SceneParams()
    shares = []
    for seed in range(8):
        try:
            plan = plan_scene(params, 40.0, np.random.Generator(np.random.PCG64(seed)), seed)
        except ValueError:
            continue
        mesh = build_mesh(plan.object_panels(), plan.materials, 0.5, 0.5)
        shares.append(off_axis_area_fraction(mesh.vertices, mesh.faces))
    assert len(shares) >= 6
    assert min(shares) >= 0.05, shares
    assert np.mean(shares) >= 0.06, shares


def test_turned_furniture_blocks_the_cells_under_it():
    lib = MaterialLibrary()
    lib.add(Material("paint", "paint", (0.8, 0.8, 0.8)))
    factory = TemplateFactory(lib, 0.5, 0.0)
    arm = factory.armchair(np.random.Generator(np.random.PCG64(3)))
    group = single(arm, "free", yaw_deg=40.0)
    parts = [p for ps in _group_in_frame(group, 0, math.radians(35.0)) for p in ps]
    parts = [(b.translated(1.0, 1.0), m) for b, m in parts]
    room = Box((0.0, 0.0, 0.0), (4.0, 4.0, 2.5))
    panels = {"floor": box_panels(Box((0.0, 0.0, -0.1), (4.0, 4.0, 0.0)), "paint")[:1],
              "chair": [p for b, m in parts for p in (b.surfaces(m) if isinstance(b, Solid) else box_panels(b, m))]}
    mesh = build_mesh(panels, lib.materials, 0.5, 0.5)
    params = MapParams(resolution_m=0.05, agent_radius_m=0.2)
    result = compute_map(mesh.vertices, mesh.faces, params, xy_bounds=(np.array(room.lo[:2]), np.array(room.hi[:2])))
    tmap = result.tmap
    chair = mesh.object_slice(1)
    band = chair.vertices[(chair.vertices[:, 2] > params.step_height_m) & (chair.vertices[:, 2] < params.body_height_m)]
    assert len(band) > 100
    assert not tmap.is_free(band[:, :2].astype(np.float64)).any()  # every part of the turned chair blocks its cell
    free = tmap.cell_to_world(np.argwhere(tmap.free))
    nearest = np.min(np.linalg.norm(free[:, None, :] - band[None, ::7, :2], axis=2), axis=1)
    assert nearest.min() >= params.agent_radius_m - 1e-6
    # The turned footprint is not its bounding box: some cells inside the box stay free.
    b = Solid.of([p for s, _ in parts if isinstance(s, Solid) for p in s.world_patches()])
    inside = (free[:, 0] > b.lo[0]) & (free[:, 0] < b.hi[0]) & (free[:, 1] > b.lo[1]) & (free[:, 1] < b.hi[1])
    assert inside.any()


def test_group_members_keep_clear_of_each_other():
    factory = TemplateFactory(MaterialLibrary(), 0.6, 0.5)
    from pipeline.furniture import desk_set, dining_set

    for seed in range(5):
        rng = np.random.Generator(np.random.PCG64(seed))
        for g in (dining_set(factory, rng), desk_set(factory, rng)):
            members = g.member_parts()
            assert any(m.yaw for m in g.members), "some member stands at a natural angle"
            for i, a in enumerate(members):
                for b in members[i + 1:]:
                    assert not any(p.overlaps(q) for p, _ in a for q, _ in b)


def test_window_groups_need_windows():
    assert Group("curtain", "window", [Member(_build("curtain", 0)[0], (0.0, 0.0, 0.0))]).mount == "window"
    with pytest.raises(ValueError):
        Group("curtain", "window", [], window_spot="above")


@pytest.mark.parametrize("seed", [3])
def test_scene_metadata_reports_the_off_axis_share(tmp_path, seed):
    from aclkit.fileio import read_mesh_ply
    from aclkit.scene_format import SceneLayout, read_metadata
    from pipeline.build_scene import build
    from aclkit import recipe as recipes

    spec = {"name": "tiny-furniture", "description": "one small room", "seed": seed, "splits": {"train": 1, "test": 0},
            "scene": {"rooms_min": 1, "rooms_max": 1, "area_min_m2": 18.0, "area_max_m2": 22.0,
                      "area_mean_train_m2": 20.0, "area_mean_test_m2": 20.0, "texture_spacing_m": 0.1},
            "map": {"resolution_m": 0.05, "min_traversable_m2": 3.0}}
    path = tmp_path / "r.yaml"
    path.write_text(yaml.safe_dump(spec))
    recipe = recipes.load_recipe(path)
    (s,) = recipes.scene_specs(recipe)
    meta = build(recipe, s.scene_id, "train", s.seed, tmp_path / "scene", with_blend=False)
    v, f, _ = read_mesh_ply(SceneLayout(tmp_path / "scene").mesh)
    share = read_metadata(SceneLayout(tmp_path / "scene")).statistics["off_axis_area_fraction"]
    assert share == meta.statistics["off_axis_area_fraction"]
    assert share == pytest.approx(off_axis_area_fraction(v, f), abs=1e-4)
    assert 0.0 < share < 1.0
