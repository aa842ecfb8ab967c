"""Light transport to the vertices: direct light with shadows, interreflection, and the radiance model.

``light_mesh`` subdivides the mesh (``pipeline.shading_mesh``) and computes
each vertex's irradiance: from the area lights (``direct_irradiance``: the
exact unoccluded value of ``pipeline.area_lights`` times the integrand-weighted
visibility of stratified shadow rays) and from ``settings.bounces`` diffuse
bounces (``build_indirect_gather``: gather rays from one representative point
per surface voxel, interpolated to the vertices). ``Exposure`` turns the
irradiance into radiance; its constants are fitted to the Cycles frames by
``pipeline.lighting_calibration`` (``PHYSICAL``: the uncalibrated model).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from aclkit.recipe import ShadeParams, validate_shade
from pipeline.area_lights import emitter_vertices, light_corners, light_normal, polygon_irradiance
from pipeline.mesh_export import AreaEmitter
from pipeline.shading_mesh import RayCaster, connected_surfaces, face_normals, subdivide_long_edges, vertex_normals
from pipeline.srgb import srgb_to_linear

_EPS_ORIGIN_M = 1e-3  # shadow and gather rays start this far off the surface (clear of its own triangles)
_EPS_ALONG_M = 2e-3  # ... and this far along the ray: a vertex on a contact line (a box standing on a
# shelf) would otherwise start inside the plane of the surface it touches and find it at t = 0
_EPS_LIGHT_M = 4e-3  # shadow rays stop this short of the light: fittings and window panes sit 1-2 mm behind it


def _stratified(s: int, rng: np.random.Generator) -> np.ndarray:
    """(s*s, 2) jittered stratified points in [0, 1)^2."""
    i, j = np.meshgrid(np.arange(s), np.arange(s), indexing="ij")
    return (np.stack([i.ravel(), j.ravel()], 1) + rng.uniform(size=(s * s, 2))) / s


def direct_irradiance(caster: RayCaster, points: np.ndarray, normals: np.ndarray, lights: Sequence[AreaEmitter],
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


def build_indirect_gather(caster: RayCaster, vertices: np.ndarray, triangles: np.ndarray, normals: np.ndarray,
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


@dataclass(frozen=True)
class Exposure:
    """How Cycles' Principled surface turns the modelled irradiance into radiance
    (fitted by ``pipeline.lighting_calibration``).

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
    caster: RayCaster  # ray casting of this mesh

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
    caster = RayCaster(v, t)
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
