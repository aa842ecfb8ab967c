"""Small analytic meshes with known geometry and appearance, for tests and benchmarks.

Not a scene generator (that is ``pipeline/``): these exist so that renderers,
fusion and relocalisation can be checked against exact answers without Blender.
"""

from __future__ import annotations

import numpy as np


def grid_quad(origin: np.ndarray, edge_u: np.ndarray, edge_v: np.ndarray, n_u: int, n_v: int,
              color_fn) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A planar quad split into an n_u x n_v grid of vertices (2 triangles per cell).

    ``color_fn(points (N, 3)) -> (N, 3) uint8`` gives the vertex colours.
    Returns vertices (N, 3) float64, triangles (M, 3) int32, colours (N, 3) uint8.
    Triangles wind counter-clockwise seen from the side ``edge_u x edge_v`` points to.
    """
    s = np.linspace(0.0, 1.0, n_u)
    t = np.linspace(0.0, 1.0, n_v)
    ss, tt = np.meshgrid(s, t, indexing="ij")
    verts = origin + ss.reshape(-1, 1) * edge_u + tt.reshape(-1, 1) * edge_v
    idx = np.arange(n_u * n_v).reshape(n_u, n_v)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    tris = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)]).astype(np.int32)
    return verts, tris, color_fn(verts)


def checker_color(period: float = 0.25):
    """Vertex colours of a 3D checkerboard with cells of ``period`` metres, plus a smooth ramp."""

    def fn(p: np.ndarray) -> np.ndarray:
        cell = np.floor(p / period).astype(np.int64).sum(axis=1) % 2
        base = np.where(cell[:, None] == 1, [200, 60, 40], [40, 90, 200]).astype(np.float64)
        ramp = 40.0 * np.sin(p[:, :1] * 2.1 + p[:, 1:2] * 1.3 + p[:, 2:3] * 0.7)
        return np.clip(base + ramp, 0, 255).astype(np.uint8)

    return fn


def noise_color(seed: int = 0, n_waves: int = 24, min_period: float = 0.15, max_period: float = 1.5):
    """Vertex colours of smooth random colour noise: a sum of random 3D waves, nowhere repeating.

    Unlike a checker, every patch differs from every other, so a relocaliser
    can tell places apart by colour alone.
    """
    rng = np.random.default_rng(seed)
    dirs = rng.normal(size=(n_waves, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    freq = 2 * np.pi / rng.uniform(min_period, max_period, n_waves)
    phase = rng.uniform(0, 2 * np.pi, n_waves)
    weights = rng.normal(size=(n_waves, 3))

    def fn(p: np.ndarray) -> np.ndarray:
        waves = np.sin((p @ dirs.T) * freq + phase)  # (N, n_waves)
        c = waves @ weights / np.sqrt(n_waves / 2)  # about unit variance per channel
        return np.clip(128 + 70 * c, 0, 255).astype(np.uint8)

    return fn


def box_room(size: tuple[float, float, float] = (4.0, 3.0, 2.5), spacing: float = 0.05,
             color_fn=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A closed box room [0, sx] x [0, sy] x [0, sz] (z up), densely tessellated.

    Its triangles' geometric normals point out of the room (the ray casters
    here ignore facing; code that shades must flip them).

    Returns vertices (N, 3) float64 metres, triangles (M, 3) int32, colours (N, 3) uint8.
    """
    color_fn = color_fn or checker_color()
    sx, sy, sz = size
    faces = [  # origin, edge_u, edge_v; edge_u x edge_v points out of the room
        ((0, 0, 0), (0, sy, 0), (sx, 0, 0)),  # floor
        ((0, 0, sz), (sx, 0, 0), (0, sy, 0)),  # ceiling
        ((0, 0, 0), (sx, 0, 0), (0, 0, sz)),  # wall y = 0
        ((0, sy, 0), (0, 0, sz), (sx, 0, 0)),  # wall y = sy
        ((0, 0, 0), (0, 0, sz), (0, sy, 0)),  # wall x = 0
        ((sx, 0, 0), (0, sy, 0), (0, 0, sz)),  # wall x = sx
    ]
    verts, tris, cols = [], [], []
    offset = 0
    for o, u, v in faces:
        o, u, v = (np.asarray(x, dtype=np.float64) for x in (o, u, v))
        n_u = max(2, int(round(np.linalg.norm(u) / spacing)) + 1)
        n_v = max(2, int(round(np.linalg.norm(v) / spacing)) + 1)
        vv, tt, cc = grid_quad(o, u, v, n_u, n_v, color_fn)
        verts.append(vv)
        tris.append(tt + offset)
        cols.append(cc)
        offset += len(vv)
    return np.concatenate(verts), np.concatenate(tris), np.concatenate(cols)
