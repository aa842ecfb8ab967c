"""Lit vertex colours for the fast renderer: the "shade" dataset stage (no bpy).

The scene mesh (``mesh/scene.ply``) carries sRGB *albedo*; Cycles renders the
scene *lit* by its area lights (ceiling panels, window daylight). So that the
fast renderer stays a pure ray cast and still shows what Cycles shows, this
stage computes, once per scene, the display-referred outgoing radiance of
every vertex of a finer copy of the mesh and writes it as
``mesh/scene_lit.ply`` (``SceneLayout.lit_mesh``), with the settings, the
fitted exposure and its held-out errors in ``mesh/scene_lit.json``.

Model (Lambertian surfaces: radiance ``rho / pi * E``):

* **Resolution.** Lighting varies over tens of centimetres (soft shadows,
  fall-off near a light, darkening in corners) while plain walls are meshed
  at 0.5 m. Edges longer than ``max_edge_m`` are split at their midpoints
  (per edge, so neighbours agree: no T-junctions, no cracks) until none is;
  textured surfaces (2-3 cm) are left alone, so their colour detail is kept
  vertex for vertex. The surface itself does not move (depth is unchanged).
  Facing comes from the winding (counter-clockwise seen from the visible side,
  as the scene format's meshes are written).
* **Direct light.** The lights are read from ``mesh/scene.xml``: the same
  rectangles at the same radiance as the Blender area lights (see
  ``pipeline.scene_folder.emitters_from_lights``; Cycles' area light of power
  P has radiance P / (pi A), and the fitted direct factor of ~1.0 confirms
  it). Each vertex's unoccluded irradiance from each rectangle is *exact*
  (Lambert's polygon formula, the rectangle clipped to the vertex's
  hemisphere), so fall-off and cosines carry no noise; visibility is the
  integrand-weighted fraction of unblocked shadow rays to a stratified grid
  on the rectangle (Open3D / Embree). Vertices in a penumbra get a second,
  denser grid. One pattern serves every vertex of a light, so what noise
  remains is smooth banding, not speckle on textured surfaces.
* **Indirect light.** Interreflection is smooth: it is gathered at one point
  per ``indirect_spacing_m`` voxel of each connected surface and normal
  direction, with ``indirect_rays`` cosine-distributed rays, and interpolated
  to that surface's vertices with a Gaussian kernel. The hits are kept, so a
  bounce is a gather over the last bounce's vertex radiance (per channel:
  colour bleeds); ``bounces`` follows Cycles' default of 4 diffuse bounces.
  In a closed room the gathered energy is rho times the reflected energy to
  within 1 % per bounce (tested).
* **Display.** Cycles' frames use the "Standard" view transform (sRGB
  encoding of the clipped linear radiance, exposure 0); so does this. A
  vertex just behind a light (the fitting, the window pane) shows the light's
  radiance, as Blender's camera-visible area lights do.
* **Calibration.** Blender's Principled BSDF is not Lambertian: its
  dielectric coat (IOR 1.5) reflects a few per cent of the light whatever
  the albedo, which shows on dark materials, and Cycles clamps indirect
  samples. So radiance = (rho + s) / pi * (a E_direct + b E_indirect) with
  three constants (``Exposure``) fitted by robust least squares in display
  space to the scene's Cycles basis frames (the stage runs after "render"):
  pixels are matched by ray casting at the frames' true poses and kept where
  the depths agree, away from depth edges and unsaturated. A fit on the even
  frames is scored on the odd ones (``scene_lit.json``, beside the errors of
  the unlit albedo and of the uncalibrated model). On the mini and
  acl-synthetic scenes a ~ 1.00-1.05, b ~ 1.07-1.16, s ~ 0.03, and the
  held-out error falls from 30-55 levels (unlit albedo) and ~10 (uncalibrated)
  to ~4 (mean absolute, 8-bit).

Measured (2 shared cores): ~13 s of CPU for a mini scene (170k vertices
after subdivision), ~1 min for a 640x480 acl-synthetic scene (1.1 M
triangles); see ``benchmarks/bench_relocaliser_synthetic.py`` for what it
does to the relocaliser.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from aclkit import fileio
from aclkit.conventions import Intrinsics
from aclkit.fileio import FormatError
from aclkit.recipe import ShadeParams, validate_shade
from pipeline.mesh_export import AreaEmitter

log = logging.getLogger("aclkit")

_EPS_ORIGIN_M = 1e-3  # shadow and gather rays start this far off the surface (clear of its own triangles)
_EPS_ALONG_M = 2e-3  # ... and this far along the ray: a vertex on a contact line (a box standing on a
# shelf) would otherwise start inside the plane of the surface it touches and find it at t = 0
_EPS_LIGHT_M = 4e-3  # shadow rays stop this short of the light: fittings and window panes sit 1-2 mm behind it


# ----------------------------------------------------------------- colour


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """sRGB-encoded values in [0, 1] -> linear (IEC 61966-2-1)."""
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    """Linear radiance -> sRGB-encoded display value in [0, 1], clipped first (Blender's "Standard" view)."""
    x = np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1.0 / 2.4) - 0.055)


def display_uint8(linear: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(linear_to_srgb(linear) * 255.0), 0, 255).astype(np.uint8)


# ----------------------------------------------------------------- lights


def read_area_lights(xml_path: Path | str) -> list[AreaEmitter]:
    """The rectangular area emitters of a Mitsuba scene description (``mesh/scene.xml``).

    Mitsuba's rectangle is [-1, 1]^2 in z = 0 facing +z, so the ``to_world``
    matrix's first two columns are the half-extent axes and the third the
    emission direction. Raises ``FormatError`` naming the file for anything
    this reader cannot take: a non-rectangle emitter, a sheared or mirroring
    matrix, a coloured radiance (the scenes' lights are white).
    """
    xml_path = Path(xml_path)
    if not xml_path.is_file():
        raise FormatError(xml_path, "file not found")
    try:
        root = ET.parse(xml_path).getroot()
    except ET.ParseError as e:
        raise FormatError(xml_path, f"not valid XML: {e}") from e
    lights = []
    for shape in root.iter("shape"):
        emitter = shape.find("emitter")
        if emitter is None:
            continue
        sid = shape.get("id", "?")
        if shape.get("type") != "rectangle" or emitter.get("type") != "area":
            raise FormatError(xml_path, f"shape {sid!r}: only rectangle area emitters are supported")
        mat = shape.find("./transform[@name='to_world']/matrix")
        rad = emitter.find("./rgb[@name='radiance']")
        if mat is None or rad is None:
            raise FormatError(xml_path, f"shape {sid!r}: needs a to_world matrix and an rgb radiance")
        try:
            m = np.array([float(x) for x in mat.get("value", "").replace(",", " ").split()]).reshape(4, 4)
            rgb = [float(x) for x in rad.get("value", "").replace(",", " ").split()]
        except ValueError as e:
            raise FormatError(xml_path, f"shape {sid!r}: unreadable matrix or radiance: {e}") from e
        if len(rgb) not in (1, 3) or (len(rgb) == 3 and max(rgb) - min(rgb) > 1e-6 * max(1.0, max(rgb))):
            raise FormatError(xml_path, f"shape {sid!r}: radiance {rgb} is not grey (white lights only)")
        a, b, n = m[:3, 0], m[:3, 1], m[:3, 2]
        la, lb = np.linalg.norm(a), np.linalg.norm(b)
        if la <= 0 or lb <= 0 or abs(a @ b) > 1e-6 * la * lb:
            raise FormatError(xml_path, f"shape {sid!r}: the rectangle's axes are degenerate or not orthogonal")
        u, v = a / la, b / lb
        if np.dot(np.cross(u, v), n) <= 0:
            raise FormatError(xml_path, f"shape {sid!r}: the matrix mirrors the rectangle")
        lights.append(AreaEmitter(tuple(m[:3, 3]), tuple(u), tuple(v), 2 * la, 2 * lb, float(rgb[0])))
    return lights


def light_corners(light: AreaEmitter) -> np.ndarray:
    """(4, 3) corners, counter-clockwise seen from the side the light emits to."""
    c, u, v = (np.asarray(x, dtype=np.float64) for x in (light.center, light.u_axis, light.v_axis))
    hu, hv = 0.5 * light.u_len * u, 0.5 * light.v_len * v
    return np.stack([c - hu - hv, c + hu - hv, c + hu + hv, c - hu + hv])


def light_normal(light: AreaEmitter) -> np.ndarray:
    return np.cross(np.asarray(light.u_axis, dtype=np.float64), np.asarray(light.v_axis, dtype=np.float64))


def polygon_irradiance(points: np.ndarray, normals: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """Irradiance (N,) at ``points`` with unit ``normals`` from a unit-radiance Lambertian polygon.

    Lambert's formula: E = 1/2 sum_i theta_i (g_i . n), g_i the unit normal
    of the plane through the point and edge i, theta_i the angle the edge
    subtends. The polygon is first clipped to the point's upper hemisphere
    (Sutherland-Hodgman against the tangent plane), as the formula assumes.
    Whether the polygon emits towards the point is the caller's test.
    """
    p = np.asarray(points, dtype=np.float64)
    n = np.asarray(normals, dtype=np.float64)
    k = len(corners)
    r = corners[None, :, :] - p[:, None, :]  # (N, K, 3)
    h = np.einsum("nkc,nc->nk", r, n)
    above = h > 0
    slots, valid = [], []
    for i in range(k):
        j = (i + 1) % k
        slots.append(r[:, i])
        valid.append(above[:, i])
        denom = np.where(h[:, i] == h[:, j], 1.0, h[:, i] - h[:, j])
        t = (h[:, i] / denom)[:, None]
        slots.append(r[:, i] + t * (r[:, j] - r[:, i]))
        valid.append(above[:, i] != above[:, j])
    poly = np.stack(slots, axis=1)  # (N, 2K, 3)
    ok = np.stack(valid, axis=1)
    # Move the kept vertices to the front, in order, and repeat the last one in
    # the unused slots: the padding edges have zero length and the wrap-around
    # edge closes the polygon.
    order = np.argsort(~ok, axis=1, kind="stable")
    poly = np.take_along_axis(poly, order[:, :, None], axis=1)
    count = ok.sum(axis=1)
    idx = np.minimum(np.arange(2 * k)[None, :], np.maximum(count - 1, 0)[:, None])
    poly = np.take_along_axis(poly, idx[:, :, None], axis=1)
    a, b = poly, np.roll(poly, -1, axis=1)
    cross = np.cross(a, b)
    norm = np.linalg.norm(cross, axis=2)
    theta = np.arctan2(norm, np.einsum("nkc,nkc->nk", a, b))
    proj = np.einsum("nkc,nc->nk", cross, n) / np.where(norm > 0, norm, 1.0)
    e = 0.5 * np.abs((theta * np.where(norm > 0, proj, 0.0)).sum(axis=1))
    return np.where(count >= 3, e, 0.0)


def _stratified(s: int, rng: np.random.Generator) -> np.ndarray:
    """(s*s, 2) jittered stratified points in [0, 1)^2."""
    i, j = np.meshgrid(np.arange(s), np.arange(s), indexing="ij")
    return (np.stack([i.ravel(), j.ravel()], 1) + rng.uniform(size=(s * s, 2))) / s


# ------------------------------------------------------------------- mesh


def subdivide_long_edges(vertices: np.ndarray, triangles: np.ndarray, attributes: np.ndarray,
                         max_edge: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split every edge longer than ``max_edge`` at its midpoint, repeatedly, until none is.

    Decisions are per edge, so the two triangles of an edge agree and the
    result is conforming; a triangle with 1, 2 or 3 split edges becomes 2, 3
    or 4 triangles of the same winding. ``attributes`` (N, k) are
    interpolated linearly to the new vertices. Returns float64 vertices,
    int32 triangles and float64 attributes.
    """
    v = np.asarray(vertices, dtype=np.float64)
    t = np.asarray(triangles, dtype=np.int64)
    attr = np.asarray(attributes, dtype=np.float64)
    while len(t):
        m = len(t)
        e = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])  # edge j of triangle i at row j*m + i
        lo, hi = e.min(axis=1), e.max(axis=1)
        key, inverse = np.unique(lo * len(v) + hi, return_inverse=True)
        a, b = key // len(v), key % len(v)
        split = np.linalg.norm(v[a] - v[b], axis=1) > max_edge
        if not split.any():
            break
        new_id = np.full(len(key), -1, np.int64)
        new_id[split] = len(v) + np.arange(int(split.sum()))
        v = np.concatenate([v, 0.5 * (v[a[split]] + v[b[split]])])
        attr = np.concatenate([attr, 0.5 * (attr[a[split]] + attr[b[split]])])
        mid = new_id[inverse].reshape(3, m).T  # (M, 3): midpoint of edge (0,1), (1,2), (2,0) or -1
        s = mid >= 0
        cnt = s.sum(axis=1)
        # Rotate each triangle so its split pattern is canonical: one split -> edge 0;
        # two splits -> edge 2 unsplit.
        rot = np.where(cnt == 1, np.argmax(s, axis=1), np.where(cnt == 2, (np.argmin(s, axis=1) + 1) % 3, 0))
        roll = (rot[:, None] + np.arange(3)[None, :]) % 3
        tv = np.take_along_axis(t, roll, axis=1)
        tm = np.take_along_axis(mid, roll, axis=1)
        x, y, z = tv[:, 0], tv[:, 1], tv[:, 2]
        mxy, myz, mzx = tm[:, 0], tm[:, 1], tm[:, 2]
        out = [t[cnt == 0]]
        c1 = cnt == 1
        out += [np.stack([x, mxy, z], 1)[c1], np.stack([mxy, y, z], 1)[c1]]
        c2 = cnt == 2
        out += [np.stack([mxy, y, myz], 1)[c2], np.stack([x, mxy, myz], 1)[c2], np.stack([x, myz, z], 1)[c2]]
        c3 = cnt == 3
        out += [np.stack([x, mxy, mzx], 1)[c3], np.stack([mxy, y, myz], 1)[c3], np.stack([mzx, myz, z], 1)[c3],
                np.stack([mxy, myz, mzx], 1)[c3]]
        t = np.concatenate(out)
    return v, t.astype(np.int32), attr


def face_normals(vertices: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit face normals (M, 3) from the winding, and face areas (M,)."""
    p = vertices[triangles]
    c = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    area2 = np.linalg.norm(c, axis=1)
    return c / np.where(area2 > 0, area2, 1.0)[:, None], 0.5 * area2


def vertex_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (N, 3); +z for a vertex no triangle uses."""
    fn, area = face_normals(vertices, triangles)
    acc = np.zeros((len(vertices), 3))
    for k in range(3):
        for c in range(3):
            acc[:, c] += np.bincount(triangles[:, k], weights=fn[:, c] * area, minlength=len(vertices))
    norm = np.linalg.norm(acc, axis=1)
    out = acc / np.where(norm > 0, norm, 1.0)[:, None]
    out[norm == 0] = (0.0, 0.0, 1.0)
    return out


def connected_surfaces(n_vertices: int, triangles: np.ndarray) -> np.ndarray:
    """(N,) label of each vertex's connected component (vertices joined by triangle edges)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    e = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]]])
    graph = coo_matrix((np.ones(len(e), np.int8), (e[:, 0], e[:, 1])), shape=(n_vertices, n_vertices))
    return connected_components(graph, directed=False)[1].astype(np.int64)


def emitter_vertices(vertices: np.ndarray, normals: np.ndarray, lights: Sequence[AreaEmitter],
                     depth_m: float = 5e-3, margin_m: float = 2e-3) -> np.ndarray:
    """(N,) index of the light that covers each vertex as seen by a camera, or -1.

    Blender's area lights are visible to the camera and sit 1-2 mm in front
    of the mesh's light fittings and window panes, so a vertex just behind a
    light's rectangle, facing its way, shows the light's radiance.
    """
    out = np.full(len(vertices), -1, np.int64)
    for i, lt in enumerate(lights):
        c = np.asarray(lt.center, dtype=np.float64)
        n = light_normal(lt)
        d = vertices - c
        behind = -(d @ n)
        su, sv = d @ np.asarray(lt.u_axis), d @ np.asarray(lt.v_axis)
        hit = ((behind >= -1e-4) & (behind <= depth_m) & (np.abs(su) <= 0.5 * lt.u_len + margin_m)
               & (np.abs(sv) <= 0.5 * lt.v_len + margin_m) & (normals @ n > 0.9))
        out[hit & (out < 0)] = i
    return out


# --------------------------------------------------------------- ray casts


class _Caster:
    """Open3D (Embree) ray casting of one triangle mesh, in chunks to bound memory."""

    CHUNK = 1 << 20

    def __init__(self, vertices: np.ndarray, triangles: np.ndarray):
        import open3d as o3d

        self.o3d = o3d
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(vertices, dtype=np.float32)),
                                 o3d.core.Tensor(np.ascontiguousarray(triangles, dtype=np.uint32)))

    def occluded(self, origins: np.ndarray, dirs: np.ndarray, tfar: float | np.ndarray = 1.0) -> np.ndarray:
        """(R,) bool: something is hit along origin + t dir for t in (0, tfar) (tfar in units of |dir|)."""
        out = np.empty(len(origins), bool)
        for s in range(0, len(origins), self.CHUNK):
            sl = slice(s, s + self.CHUNK)
            rays = np.concatenate([origins[sl], dirs[sl]], axis=1).astype(np.float32)
            if np.ndim(tfar) == 0:
                occ = self.scene.test_occlusions(self.o3d.core.Tensor(rays), tnear=0.0, tfar=float(tfar))
                out[sl] = occ.numpy().astype(bool)
            else:  # per-ray far limits: scale each direction so that its limit is 1
                far = np.asarray(tfar, dtype=np.float64)[sl]
                rays[:, 3:] *= far[:, None].astype(np.float32)
                occ = self.scene.test_occlusions(self.o3d.core.Tensor(rays), tnear=0.0, tfar=1.0)
                out[sl] = occ.numpy().astype(bool)
        return out

    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """First hits: distance t (inf = miss), triangle id (-1 = miss), barycentrics (R, 3) of its vertices."""
        t = np.empty(len(origins), np.float32)
        prim = np.empty(len(origins), np.int64)
        bary = np.empty((len(origins), 3), np.float32)
        for s in range(0, len(origins), self.CHUNK):
            sl = slice(s, s + self.CHUNK)
            rays = np.concatenate([origins[sl], dirs[sl]], axis=1).astype(np.float32)
            out = self.scene.cast_rays(self.o3d.core.Tensor(rays))
            tt = out["t_hit"].numpy()
            uv = out["primitive_uvs"].numpy()
            hit = np.isfinite(tt)
            t[sl] = tt
            prim[sl] = np.where(hit, out["primitive_ids"].numpy().astype(np.int64), -1)
            # Open3D's (u, v) weight vertices 1 and 2; vertex 0 gets 1 - u - v.
            bary[sl] = np.stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=1)
        return t, prim, bary


# ------------------------------------------------------------------ direct


def direct_irradiance(caster: _Caster, points: np.ndarray, normals: np.ndarray, lights: Sequence[AreaEmitter],
                      settings: ShadeParams, rng: np.random.Generator, chunk: int = 50_000) -> np.ndarray:
    """(N,) irradiance (W/m^2 for the lights' radiance units) at ``points`` from every light, with shadows."""
    points = np.asarray(points, dtype=np.float64)
    normals = np.asarray(normals, dtype=np.float64)
    total = np.zeros(len(points))
    for lt in lights:
        corners, nl = light_corners(lt), light_normal(lt)
        c, u, v = (np.asarray(x, dtype=np.float64) for x in (lt.center, lt.u_axis, lt.v_axis))
        # One stratified pattern per pass and light, shared by every vertex (smooth, not speckled).
        passes = [_stratified(settings.light_samples, rng)]
        if settings.penumbra_samples:
            passes.append(_stratified(settings.penumbra_samples, rng))
        samples = [c + (st[:, :1] - 0.5) * lt.u_len * u + (st[:, 1:] - 0.5) * lt.v_len * v for st in passes]
        front = (points - c) @ nl > 1e-6  # the light emits only to its front
        # ... and reaches only points that have some of it above their tangent plane.
        front &= (np.einsum("nc,kc->nk", normals, corners) - (normals * points).sum(axis=1)[:, None] > 0).any(axis=1)
        for s in range(0, len(points), chunk):
            idx = np.nonzero(front[s:s + chunk])[0] + s
            if not len(idx):
                continue
            e0 = polygon_irradiance(points[idx], normals[idx], corners) * lt.radiance
            lit = e0 > 0
            idx, e0 = idx[lit], e0[lit]
            if not len(idx):
                continue
            vis_w = np.zeros(len(idx))
            all_w = np.zeros(len(idx))
            todo = np.arange(len(idx))
            for k, q in enumerate(samples):
                p, n = points[idx[todo]], normals[idx[todo]]
                d = q[None, :, :] - p[:, None, :]  # (n, S, 3)
                r2 = np.einsum("nsc,nsc->ns", d, d)
                w = (np.maximum(np.einsum("nsc,nc->ns", d, n), 0.0) * np.maximum(-(d @ nl), 0.0) / (r2 * r2))
                all_w[todo] += w.sum(axis=1)
                ii, ss = np.nonzero(w > 0)
                if len(ii):
                    along = d[ii, ss] * (_EPS_ALONG_M / np.sqrt(r2[ii, ss]))[:, None]
                    origin = p[ii] + _EPS_ORIGIN_M * n[ii] + along
                    span = q[ss] - origin
                    far = 1.0 - _EPS_LIGHT_M / np.linalg.norm(span, axis=1)
                    blocked = caster.occluded(origin, span, far)
                    w[ii[blocked], ss[blocked]] = 0.0
                vis_w[todo] += w.sum(axis=1)
                if k + 1 < len(samples):  # only penumbra vertices get the denser pass
                    frac = vis_w[todo] / np.where(all_w[todo] > 0, all_w[todo], 1.0)
                    todo = todo[(frac > 0) & (frac < 1)]
                    if not len(todo):
                        break
            # Where no sample is above the horizon (a light grazing the tangent plane) the exact
            # unoccluded value is tiny; keep it rather than guess its visibility.
            vis = np.where(all_w > 0, vis_w / np.where(all_w > 0, all_w, 1.0), 1.0)
            total[idx] += e0 * vis
    return total


# ---------------------------------------------------------------- indirect


def _tangent_frames(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit tangents per unit normal (Frisvad / Duff et al. branchless frame)."""
    sign = np.where(n[:, 2] >= 0, 1.0, -1.0)
    a = -1.0 / (sign + n[:, 2])
    b = n[:, 0] * n[:, 1] * a
    t1 = np.stack([1.0 + sign * n[:, 0] ** 2 * a, sign * b, -sign * n[:, 0]], axis=1)
    t2 = np.stack([b, sign + n[:, 1] ** 2 * a, -n[:, 1]], axis=1)
    return t1, t2


@dataclass
class IndirectGather:
    """Gather rays of the representative points and the interpolation back to the vertices."""

    hit_tri: np.ndarray  # (R, M) int32 triangle hit by each ray, -1 = miss or back face
    weights: Any  # scipy CSR (N vertices x R representatives), rows sum to 1
    representatives: int

    def irradiance(self, radiance: np.ndarray, triangles: np.ndarray) -> np.ndarray:
        """(N, C) irradiance at the vertices from outgoing vertex radiance (N, C): pi * mean incoming radiance.

        A ray takes the mean radiance of the triangle it hits (triangles are
        at most ``max_edge_m`` across, and each point averages hundreds of
        rays), which keeps a bounce a cheap gather instead of a per-ray
        barycentric blend.
        """
        n_rep, m = self.hit_tri.shape
        per_tri = np.concatenate([radiance[triangles].mean(axis=1), np.zeros((1, radiance.shape[1]))])
        out = np.empty((n_rep, radiance.shape[1]))
        for s in range(0, n_rep, 8192):  # -1 (nothing) reads the appended zero row
            out[s:s + 8192] = per_tri[self.hit_tri[s:s + 8192]].sum(axis=1)
        return self.weights @ (out * (math.pi / m))


def build_indirect_gather(caster: _Caster, vertices: np.ndarray, triangles: np.ndarray, normals: np.ndarray,
                          tri_normals: np.ndarray, settings: ShadeParams,
                          rng: np.random.Generator) -> IndirectGather:
    """Representative points per surface voxel, their gather rays' hits, and the vertex interpolation."""
    from scipy.sparse import csr_matrix
    from scipy.spatial import cKDTree

    s = settings.indirect_spacing_m
    comp = connected_surfaces(len(vertices), triangles)
    axis = np.argmax(np.abs(normals), axis=1)
    nbin = 2 * axis + (normals[np.arange(len(normals)), axis] < 0)  # dominant normal direction, 6 bins
    _, group = np.unique(comp * 6 + nbin, return_inverse=True)  # one surface = component x normal bin
    vox = np.floor(vertices / s).astype(np.int64)
    keys = np.concatenate([group[:, None], vox], axis=1)
    _, cell = np.unique(keys, axis=0, return_inverse=True)
    cell = cell.ravel()
    n_rep = int(cell.max()) + 1
    # Representative point of a cell: the members' centroid, projected onto the tangent plane of the
    # member vertex nearest to it. On a flat surface that is the centroid itself, well inside the
    # cell's patch (a vertex on the patch's rim would send half its rays through the adjoining wall);
    # on a curved one the tangent plane keeps it from sinking below the surface.
    counts = np.bincount(cell, minlength=n_rep).astype(np.float64)
    centroid = np.stack([np.bincount(cell, weights=vertices[:, c], minlength=n_rep) for c in range(3)], 1)
    centroid /= counts[:, None]
    dist = np.linalg.norm(vertices - centroid[cell], axis=1)
    order = np.lexsort((np.arange(len(vertices)), dist, cell))
    first = np.ones(len(order), bool)
    first[1:] = cell[order[1:]] != cell[order[:-1]]
    rep = order[first]  # rep[c] = vertex index of cell c (cells come out sorted)
    rep_n = normals[rep]
    rep_p = centroid - ((centroid - vertices[rep]) * rep_n).sum(axis=1, keepdims=True) * rep_n

    # Cosine-distributed directions: a jittered stratified grid, rotated at random about each normal.
    m = settings.indirect_rays
    side = max(1, int(round(math.sqrt(m))))
    m = side * side
    t1, t2 = _tangent_frames(rep_n)
    hit_tri = np.empty((n_rep, m), np.int32)
    for a in range(0, n_rep, 8192):
        b = min(n_rep, a + 8192)
        st = (np.stack(np.meshgrid(np.arange(side), np.arange(side), indexing="ij"), -1).reshape(-1, 2)[None]
              + rng.uniform(size=(b - a, m, 2))) / side
        phi = 2 * math.pi * st[..., 1] + rng.uniform(0, 2 * math.pi, size=(b - a, 1))
        rad = np.sqrt(st[..., 0])
        lx, ly, lz = rad * np.cos(phi), rad * np.sin(phi), np.sqrt(np.maximum(0.0, 1.0 - st[..., 0]))
        d = (lx[..., None] * t1[a:b, None] + ly[..., None] * t2[a:b, None] + lz[..., None] * rep_n[a:b, None])
        o = (rep_p[a:b] + _EPS_ORIGIN_M * rep_n[a:b])[:, None, :] + _EPS_ALONG_M * d
        _, prim, _ = caster.cast(o.reshape(-1, 3), d.reshape(-1, 3))
        prim = prim.reshape(b - a, m)
        # A back face is the inside of a closed object (or a gap): it sends nothing.
        front = np.einsum("rmc,rmc->rm", tri_normals[np.where(prim >= 0, prim, 0)], d) < 0
        hit_tri[a:b] = np.where((prim >= 0) & front, prim, -1)

    # Vertex <- representatives of the same surface, Gaussian weights of width s; a large
    # offset in a fourth coordinate keeps other surfaces out of each neighbourhood.
    sep = 1e4
    tree = cKDTree(np.concatenate([rep_p, group[rep, None] * sep], axis=1))
    k = min(8, n_rep)
    d, j = tree.query(np.concatenate([vertices, group[:, None] * sep], axis=1), k=k)
    d, j = d.reshape(len(vertices), k), j.reshape(len(vertices), k)
    w = np.exp(-0.5 * (d / s) ** 2) * (d < 2.5 * s)
    own = cell  # the vertex's own cell always counts
    w_own = np.exp(-0.5 * (np.linalg.norm(vertices - rep_p[own], axis=1) / s) ** 2) + 1e-12
    j = np.concatenate([j, own[:, None]], axis=1)
    w = np.concatenate([w * (j[:, :k] != own[:, None]), w_own[:, None]], axis=1)
    w /= w.sum(axis=1, keepdims=True)
    rows = np.repeat(np.arange(len(vertices)), k + 1)
    weights = csr_matrix((w.ravel(), (rows, j.ravel())), shape=(len(vertices), n_rep))
    return IndirectGather(hit_tri, weights, n_rep)


# -------------------------------------------------------------- calibration


@dataclass(frozen=True)
class Exposure:
    """How Cycles' Principled surface turns the modelled irradiance into radiance (fitted, see ``fit_exposure``).

    radiance = (rho + specular) / pi * (direct * E_direct + indirect * E_indirect):
    ``direct`` and ``indirect`` scale the two irradiance estimates;
    ``specular`` is a grey reflectance added to the linear albedo, the
    dielectric coat's (IOR 1.5) reflection, which on rough surfaces is close to
    diffuse and shows most on dark materials.
    """

    direct: float = 1.0
    indirect: float = 1.0
    specular: float = 0.0

    def radiance(self, rho: np.ndarray, e_direct: np.ndarray, e_indirect: np.ndarray) -> np.ndarray:
        """(N, 3) linear radiance from albedo (N, 3), direct irradiance (N,) and indirect irradiance (N, 3)."""
        return (rho + self.specular) / math.pi * (self.direct * e_direct[:, None] + self.indirect * e_indirect)

    def to_dict(self) -> dict[str, float]:
        return {k: round(float(v), 4) for k, v in dataclasses.asdict(self).items()}


PHYSICAL = Exposure()  # the model without calibration: Lambertian albedo, irradiance as computed


@dataclass
class Samples:
    """Pixels of the basis frames matched to the mesh, with what the model needs at each hit."""

    rho: np.ndarray  # (P, 3) linear albedo at the hit
    e_direct: np.ndarray  # (P,) irradiance from the lights
    e_indirect: np.ndarray  # (P, 3) irradiance from interreflection (coloured by the surroundings)
    albedo: np.ndarray  # (P, 3) sRGB albedo in [0, 1] (the unlit renderer's colour)
    observed: np.ndarray  # (P, 3) the Cycles pixel, sRGB in [0, 1]
    frame: np.ndarray  # (P,) index of the frame

    def subset(self, keep: np.ndarray) -> "Samples":
        return Samples(*(getattr(self, f.name)[keep] for f in dataclasses.fields(self)))

    def predict(self, exposure: Exposure) -> np.ndarray:
        return linear_to_srgb(exposure.radiance(self.rho, self.e_direct, self.e_indirect))


def match_pixels(lit: "LitVertices", intr: Intrinsics, frames: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]],
                 stride: int) -> Samples:
    """Cast the pixels (every ``stride``-th) of each (colour, depth, true pose) and keep the trustworthy ones.

    Kept: the ray hits a non-emitter surface whose depth agrees with the
    frame's (2 cm or 2 %), there is no depth edge in the 5x5 neighbourhood
    (antialiasing and the denoiser mix colours there), and no channel is
    saturated (a clipped pixel says nothing about exposure).
    """
    from scipy.ndimage import maximum_filter, minimum_filter

    v, u = np.mgrid[0:intr.height:stride, 0:intr.width:stride]
    u, v = u.ravel(), v.ravel()
    dirs = np.stack([(u + 0.5 - intr.cx) / intr.fx, (v + 0.5 - intr.cy) / intr.fy, np.ones(len(u))], 1)
    per_vertex = {"rho": lit.rho, "e_direct": lit.e_direct[:, None], "e_indirect": lit.e_indirect,
                  "albedo": lit.albedo}
    out: dict[str, list] = {k: [] for k in ("rho", "e_direct", "e_indirect", "albedo", "observed", "frame")}
    for fi, (color, depth, pose) in enumerate(frames):
        d = dirs @ pose[:3, :3].T
        o = np.broadcast_to(pose[:3, 3], d.shape)
        t, prim, bary = lit.caster.cast(o, d)  # the camera rays have z = 1: t is the planar depth
        z = depth[v, u].astype(np.float64)
        hi = maximum_filter(depth, size=5)[v, u]
        lo = minimum_filter(depth, size=5)[v, u]
        obs = color[v, u].astype(np.float64) / 255.0
        tol = np.maximum(0.02, 0.02 * z)
        ok = (prim >= 0) & (z > 0) & (lo > 0) & (np.abs(t - z) < tol) & ((hi - lo) < tol)
        ok &= obs.max(axis=1) < 254.5 / 255.0
        vid = lit.triangles[np.where(ok, prim, 0)]
        ok &= (lit.emitter[vid] < 0).all(axis=1)
        vid, w = vid[ok], bary[ok].astype(np.float64)[:, :, None]
        for k, arr in per_vertex.items():
            out[k].append((arr[vid] * w).sum(axis=1))
        out["observed"].append(obs[ok])
        out["frame"].append(np.full(int(ok.sum()), fi))
    cat = {k: np.concatenate(x) for k, x in out.items()}
    cat["e_direct"] = cat["e_direct"][:, 0]
    return Samples(**cat)


def fit_exposure(samples: Samples) -> Exposure:
    """The ``Exposure`` that best maps the model onto the observed colours (display space, robust loss).

    Display space, because that is what the relocaliser's colour features
    compare; the soft-L1 loss keeps specular highlights and silhouette pixels
    from pulling the fit.
    """
    from scipy.optimize import least_squares

    if len(samples.observed) < 10:
        raise ValueError(f"too few matched pixels ({len(samples.observed)}) to fit the exposure")

    def residual(x: np.ndarray) -> np.ndarray:
        return (samples.predict(Exposure(*x)) - samples.observed).ravel()

    sol = least_squares(residual, x0=np.array([1.0, 1.0, 0.02]), bounds=([0.0, 0.0, 0.0], [20.0, 20.0, 1.0]),
                        loss="soft_l1", f_scale=0.03, method="trf")
    return Exposure(*(float(x) for x in sol.x))


def _errors(pred: np.ndarray, observed: np.ndarray) -> dict[str, float]:
    """Mean and median absolute error in 8-bit levels, and the mean signed error (brightness bias)."""
    diff = 255.0 * (pred - observed)
    return {"mean_abs_levels": round(float(np.abs(diff).mean()), 2),
            "median_abs_levels": round(float(np.median(np.abs(diff))), 2),
            "mean_signed_levels": round(float(diff.mean()), 2)}


# ------------------------------------------------------------------ driver


@dataclass
class LitVertices:
    """The lighting of a subdivided copy of the mesh, per vertex, before exposure and display."""

    vertices: np.ndarray  # (N, 3) float64
    triangles: np.ndarray  # (M, 3) int32
    albedo: np.ndarray  # (N, 3) sRGB albedo in [0, 1] (what the unlit renderer shows)
    rho: np.ndarray  # (N, 3) linear albedo (0 at emitter vertices)
    emitter: np.ndarray  # (N,) index of the light a camera sees at the vertex, -1 for a surface
    e_direct: np.ndarray  # (N,) irradiance from the lights, with shadows
    e_indirect: np.ndarray  # (N, 3) irradiance from interreflection, per channel (colour bleeding)
    emitted: np.ndarray  # (N,) radiance of the light a camera sees at an emitter vertex, else 0
    representatives: int  # indirect gather points
    caster: _Caster  # ray casting of this mesh

    def linear(self, exposure: Exposure = PHYSICAL) -> np.ndarray:
        """(N, 3) linear radiance."""
        return exposure.radiance(self.rho, self.e_direct, self.e_indirect) + self.emitted[:, None]


def light_mesh(vertices: np.ndarray, triangles: np.ndarray, albedo_srgb: np.ndarray,
               lights: Sequence[AreaEmitter], settings: ShadeParams, rng: np.random.Generator,
               timings: dict | None = None) -> LitVertices:
    """Subdivide the mesh and light every vertex (direct with shadows, then ``settings.bounces`` bounces).

    ``albedo_srgb`` (N, 3) uint8 sRGB albedo; ``timings`` collects seconds per step.
    """
    validate_shade(settings, "shade settings")
    if not lights:
        raise ValueError("the scene has no lights")
    timings = {} if timings is None else timings
    t0 = time.perf_counter()
    albedo_in = np.asarray(albedo_srgb, dtype=np.float64) / 255.0
    v, t, albedo = subdivide_long_edges(vertices, triangles, albedo_in, settings.max_edge_m)
    fn, _ = face_normals(v, t)
    n = vertex_normals(v, t)
    emitter = emitter_vertices(v, n, lights)
    caster = _Caster(v, t)
    timings["subdivide_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    surf = emitter < 0
    e_direct = np.zeros(len(v))
    e_direct[surf] = direct_irradiance(caster, v[surf], n[surf], lights, settings, rng)
    timings["direct_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    rho = srgb_to_linear(albedo)  # Blender decodes the sRGB byte attribute to linear albedo
    rho[~surf] = 0.0  # the light's emission is in the direct term already; its fitting reflects next to nothing
    e_indirect = np.zeros((len(v), 3))
    representatives = 0
    if settings.bounces:
        gather = build_indirect_gather(caster, v, t, n, fn, settings, rng)
        representatives = gather.representatives
        for _ in range(settings.bounces):
            e_indirect = gather.irradiance(rho / math.pi * (e_direct[:, None] + e_indirect), t)
    timings["indirect_s"] = time.perf_counter() - t0
    emitted = np.zeros(len(v))
    emitted[~surf] = np.array([lights[i].radiance for i in emitter[~surf]])
    return LitVertices(v, t, albedo, rho, emitter, e_direct, e_indirect, emitted, representatives, caster)


def calibrate(lit: LitVertices, intr: Intrinsics, frames: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]],
              settings: ShadeParams, rng: np.random.Generator) -> tuple[Exposure, dict]:
    """Fit the ``Exposure`` to Cycles ``frames``, and score a fit on the even frames on the odd ones.

    ``frames`` are (colour uint8, depth m, true world_from_cam) at ``intr``.
    Returns the exposure fitted on all frames and a report.
    """
    samples = match_pixels(lit, intr, frames, settings.calibration_stride_px)
    if len(samples.observed) > settings.calibration_max_pixels:
        samples = samples.subset(np.sort(rng.choice(len(samples.observed), settings.calibration_max_pixels,
                                                    replace=False)))
    report: dict[str, Any] = {}
    even, odd = samples.frame % 2 == 0, samples.frame % 2 == 1
    if even.sum() >= 10 and odd.sum() >= 10:
        half = fit_exposure(samples.subset(even))
        test = samples.subset(odd)
        report["held_out"] = {
            "fit_on": "even frames", "scored_on": "odd frames", "pixels": int(odd.sum()),
            "exposure": half.to_dict(),
            "unlit_albedo": _errors(test.albedo, test.observed),
            "lit_uncalibrated": _errors(test.predict(PHYSICAL), test.observed),
            "lit_calibrated": _errors(test.predict(half), test.observed)}
    exposure = fit_exposure(samples)
    report["calibration"] = {"frames": len(frames), "pixels": int(len(samples.observed)),
                             "exposure": exposure.to_dict(),
                             "fit_error": _errors(samples.predict(exposure), samples.observed)}
    return exposure, report


@dataclass
class ShadeResult:
    vertices: np.ndarray  # (N, 3) float32
    triangles: np.ndarray  # (M, 3) int32
    colors: np.ndarray  # (N, 3) uint8 display-referred sRGB
    info: dict  # settings, counts, fitted exposure and errors: deterministic (written to scene_lit.json)
    seconds: dict  # timings of the steps (not written: a rebuild must give the same bytes)


def shade_mesh(vertices: np.ndarray, triangles: np.ndarray, albedo_srgb: np.ndarray,
               lights: Sequence[AreaEmitter], settings: ShadeParams, rng: np.random.Generator,
               intr: Intrinsics | None = None,
               frames: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]] = ()) -> ShadeResult:
    """Lit display colours of a (subdivided) copy of the mesh; calibrated on ``frames`` when given.

    ``albedo_srgb`` (N, 3) uint8; ``frames`` are (colour uint8, depth m, true
    world_from_cam) at ``intr``, rendered by Cycles. Without frames (or with
    ``settings.calibrate`` off) the physical model is used as is (``PHYSICAL``).
    """
    timings: dict[str, float] = {}
    lit = light_mesh(vertices, triangles, albedo_srgb, lights, settings, rng, timings)
    info: dict[str, Any] = {"settings": dataclasses.asdict(settings), "lights": len(lights),
                            "vertices_in": int(len(vertices)), "triangles_in": int(len(triangles)),
                            "vertices": int(len(lit.vertices)), "triangles": int(len(lit.triangles)),
                            "emitter_vertices": int((lit.emitter >= 0).sum()),
                            "indirect_representatives": lit.representatives,
                            "view_transform": "Standard (sRGB, exposure 0)", "calibration": None,
                            "exposure": PHYSICAL.to_dict()}
    exposure = PHYSICAL
    t0 = time.perf_counter()
    if settings.calibrate and len(frames):
        if intr is None:
            raise ValueError("calibration frames need their intrinsics")
        exposure, report = calibrate(lit, intr, frames, settings, rng)
        info.update(report, exposure=exposure.to_dict())
    timings["calibrate_s"] = time.perf_counter() - t0
    return ShadeResult(lit.vertices.astype(np.float32), lit.triangles, display_uint8(lit.linear(exposure)), info,
                       {k: round(x, 2) for k, x in timings.items()})


class _StreamFrames:
    """The dense basis stream as (colour, depth, true pose) tuples, read one at a time (a 640x480 scene has
    hundreds of frames: holding them all would cost more memory than the rest of the stage)."""

    def __init__(self, layout, plan: dict):
        from aclkit.scene_format import list_frames, read_intrinsics

        self.stream = layout.stream(plan["stream"])
        self.intr = read_intrinsics(self.stream / "intrinsics.yaml")
        self.names = list_frames(self.stream)
        # With the sensor model on, pose.txt holds the drifted (recorded) pose; pixels must be
        # matched at the true one.
        self.truth = {}
        if (self.stream / "truth.json").is_file():
            self.truth = fileio.read_json(self.stream / "truth.json").get("world_from_cam_true", {})

    def __len__(self) -> int:
        return len(self.names)

    def __getitem__(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        from aclkit.scene_format import read_frame

        name = self.names[i]
        f = read_frame(self.stream, name, self.intr)
        pose = np.asarray(self.truth[name], dtype=np.float64) if name in self.truth else f.world_from_cam
        return f.color, f.depth, pose


def shade_scene(scene_dir: Path | str, seed: int, settings: ShadeParams = ShadeParams()) -> dict:
    """Write ``mesh/scene_lit.ply`` and ``mesh/scene_lit.json`` of a scene folder; returns the info and timings."""
    from aclkit.scene_format import SceneLayout

    layout = SceneLayout(scene_dir)
    start = time.perf_counter()
    vertices, triangles, colors = fileio.read_mesh_ply(layout.mesh)
    lights = read_area_lights(layout.mitsuba_scene)
    if not lights:
        raise FormatError(layout.mitsuba_scene, "no area emitters: nothing to light the scene with")
    intr, frames = None, ()
    if settings.calibrate:
        if not layout.scan_plan.is_file():
            raise FormatError(layout.scan_plan, "not found: calibration needs the rendered basis stream")
        frames = _StreamFrames(layout, fileio.read_json(layout.scan_plan))
        intr = frames.intr
        if not len(frames):
            raise FormatError(layout.scan_plan, "the basis stream has no frames to calibrate with")
    rng = np.random.default_rng([int(seed), settings.seed_stream])
    result = shade_mesh(vertices, triangles, colors, lights, settings, rng, intr, frames)
    result.info["seed"] = int(seed)
    fileio.write_mesh_ply(layout.lit_mesh, result.vertices, result.triangles, result.colors,
                          f"aclkit lit mesh of {layout.name}: display-referred sRGB radiance")
    fileio.write_json(layout.lit_mesh.with_suffix(".json"), result.info)
    log.info("%s: lit mesh, %d vertices, exposure %s, %s", layout.name, result.info["vertices"],
             result.info["exposure"], result.seconds)
    return {**result.info, "seconds": {**result.seconds, "total_s": round(time.perf_counter() - start, 2)}}


def stage_shade(spec: Any, recipe_file: Path, work: Path) -> str | None:
    """Dataset stage (after "render"): the lit mesh the fast renderer shows; None on success or the reason.

    Settings are the recipe's ``shade`` section; the random draws are seeded
    by the scene's seed, so a rebuild writes the same bytes.
    """
    from aclkit.recipe import load_recipe

    try:
        settings = validate_shade(load_recipe(recipe_file).shade, recipe_file)
        info = shade_scene(work, spec.seed, settings)
    except (FormatError, ValueError) as e:
        return str(e)
    return None if info["vertices"] > 0 else "the lit mesh has no vertices"
