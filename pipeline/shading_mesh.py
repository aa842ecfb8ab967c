"""The mesh as the shade stage lights it: subdivision of long edges, normals, connected surfaces, ray casting.

Lighting varies over tens of centimetres while plain walls are meshed at
0.5 m, so ``subdivide_long_edges`` refines the mesh (conforming, the surface
unmoved) before any vertex is lit. Facing comes from the winding. ``RayCaster``
is the Open3D (Embree) ray casting that the shadow rays, the indirect gather
and the calibration's pixel matching share.
"""

from __future__ import annotations

import numpy as np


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


class RayCaster:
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
