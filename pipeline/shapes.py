"""Curved and bevelled solids as parametric grid patches, in plain numpy.

A ``Patch`` is a grid of points (R, C, 3) with texture coordinates (R, C, 2)
in metres; its cells are quads split into two triangles whose visible side
faces ``d(column) x d(row)`` (as ``pipeline.geometry.Panel``'s u x v). When
the scene is meshed (``pipeline.meshing``) every cell interval is refined
bilinearly until no cell edge is longer than the material's vertex spacing,
so vertex colours keep the pattern's detail; the coarse grid alone decides
the shape. Triangles of zero area (the poles of a lathe, the sharp corners of
a box built as a sweep) are dropped.

A ``Solid`` is a closed surface made of patches. It *is* its axis-aligned
bounding box (a ``pipeline.geometry.Box`` subclass), so placement and the
intersection checks, which reason about boxes, treat it conservatively.
Its patches hold points in the local frame of the template that built it
(``baked``) and a rigid placement matrix (``placed``): copies of one template
share the local points and so mesh to identical triangles and colours.

Shapes, all closed and outward-facing:

* ``sweep``: a rounded-rectangle outline (a circle when the inner rectangle
  is empty) offset along its normals by a profile of (offset, z) points, with
  flat or domed caps. Bevelled and rounded boxes, cushions, table tops,
  cylinders, tapered legs and every surface of revolution (``lathe``) are
  sweeps;
* ``ribbon``: a thick band along a polyline in the xy plane, extruded in z
  (curtain folds, curved chair backs).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np

from pipeline.geometry import Box, Panel, box_panels, quarter_turn_box

DEGENERATE_AREA_M2 = 1e-11  # triangles smaller than this are dropped
MAX_REFINE = 512  # cap on the subdivisions of one cell interval


def _identity() -> np.ndarray:
    return np.eye(4)


# ------------------------------------------------------------------ transforms


def translation(dx: float, dy: float, dz: float = 0.0) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = (dx, dy, dz)
    return m


def rot_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    m = np.eye(4)
    m[:2, :2] = ((c, -s), (s, c))
    return m


def rot_x(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    m = np.eye(4)
    m[1:3, 1:3] = ((c, -s), (s, c))
    return m


def rot_y(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    m = np.eye(4)
    m[0, 0], m[0, 2], m[2, 0], m[2, 2] = c, s, -s, c
    return m


def scaling(sx: float, sy: float, sz: float) -> np.ndarray:
    return np.diag([sx, sy, sz, 1.0])


def about(m: np.ndarray, x: float, y: float, z: float = 0.0) -> np.ndarray:
    """``m`` applied about the point (x, y, z) instead of the origin."""
    return translation(x, y, z) @ m @ translation(-x, -y, -z)


def _apply(m: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return pts @ m[:3, :3].T + m[:3, 3]


# ------------------------------------------------------------------ patches


def _intervals(points: np.ndarray, axis: int, spacing: float) -> np.ndarray:
    """Subdivisions of each cell interval along ``axis`` (1: columns, 0: rows) so edges are <= spacing."""
    d = np.diff(points, axis=axis)
    length = np.linalg.norm(d, axis=2).max(axis=1 - axis)
    return np.clip(np.ceil(length / spacing - 1e-9), 1, MAX_REFINE).astype(np.int64)


def _fractional(k: np.ndarray) -> np.ndarray:
    """Fractional grid indices of a refinement with k[i] steps in interval i (ends included)."""
    idx = np.repeat(np.arange(len(k)), k)
    start = np.repeat(np.cumsum(k) - k, k)
    frac = (np.arange(int(k.sum())) - start) / np.repeat(k, k)
    return np.append(idx + frac, float(len(k)))


def _bilinear(grid: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    j = np.minimum(np.floor(rows).astype(np.int64), grid.shape[0] - 2)
    i = np.minimum(np.floor(cols).astype(np.int64), grid.shape[1] - 2)
    b = (rows - j)[:, None, None]
    a = (cols - i)[None, :, None]
    jj, ii = j[:, None], i[None, :]
    return ((1 - b) * ((1 - a) * grid[jj, ii] + a * grid[jj, ii + 1])
            + b * ((1 - a) * grid[jj + 1, ii] + a * grid[jj + 1, ii + 1]))


def grid_faces(rows: int, cols: int) -> np.ndarray:
    """Triangles (v00, v10, v11), (v00, v11, v01) of a rows x cols vertex grid, row-major."""
    j, i = np.meshgrid(np.arange(rows - 1), np.arange(cols - 1), indexing="ij")
    v00 = (j * cols + i).ravel()
    v10, v01 = v00 + 1, v00 + cols
    return np.concatenate([np.stack([v00, v10, v10 + cols], 1), np.stack([v00, v10 + cols, v01], 1)])


def triangle_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    t = vertices[faces]
    return 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)


@dataclass(frozen=True, eq=False)
class Patch:
    """A grid of local points and texture coordinates (metres), placed by a rigid 4x4 ``matrix``.

    ``floor_cap`` marks a bottom cap: left out of the scene mesh when it rests on the floor.
    """

    points: np.ndarray  # (R, C, 3)
    uv: np.ndarray  # (R, C, 2)
    material: str = ""
    matrix: np.ndarray = field(default_factory=_identity)
    floor_cap: bool = False

    def placed(self, m: np.ndarray) -> "Patch":
        return Patch(self.points, self.uv, self.material, m @ self.matrix, self.floor_cap)

    def world_points(self) -> np.ndarray:
        return _apply(self.matrix, self.points)

    def mesh(self, spacing: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World vertices (N, 3), texture coordinates (N, 2), faces (M, 3); cell edges <= ``spacing``."""
        rows = _fractional(_intervals(self.points, 0, spacing))
        cols = _fractional(_intervals(self.points, 1, spacing))
        pts = _bilinear(self.points, rows, cols)
        uv = _bilinear(self.uv, rows, cols)
        r, c = pts.shape[:2]
        pts, uv = pts.reshape(-1, 3), uv.reshape(-1, 2)
        faces = grid_faces(r, c)
        faces = faces[triangle_areas(pts, faces) > DEGENERATE_AREA_M2]
        used, inverse = np.unique(faces, return_inverse=True)
        return _apply(self.matrix, pts[used]), uv[used], inverse.reshape(-1, 3)

    @cached_property
    def area(self) -> float:
        pts = self.points.reshape(-1, 3)
        return float(triangle_areas(pts, grid_faces(*self.points.shape[:2])).sum())


def _axis_aligned(m: np.ndarray) -> bool:
    """The linear part maps axes onto axes (translations, quarter turns): boxes stay boxes."""
    r = np.abs(m[:3, :3]).ravel().tolist()
    return all(x == 0.0 or x == 1.0 for x in r) and sum(r) == 3.0


def _corners(lo, hi) -> np.ndarray:
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])], dtype=np.float64)


class Shape:
    """The local geometry of solids: patches made on first use (then shared by every copy) and a bounding box.

    Planning needs only the box; the patches are made when the scene is meshed.
    """

    __slots__ = ("_make", "_patches", "lo", "hi")

    def __init__(self, make, lo: np.ndarray, hi: np.ndarray) -> None:
        self._make = make
        self._patches: tuple[Patch, ...] | None = None
        self.lo, self.hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)

    @staticmethod
    def of_patches(patches: list[Patch] | tuple[Patch, ...]) -> "Shape":
        pts = np.concatenate([p.world_points().reshape(-1, 3) for p in patches])
        shape = Shape(None, pts.min(0), pts.max(0))
        shape._patches = tuple(patches)
        return shape

    @property
    def patches(self) -> tuple[Patch, ...]:
        if self._patches is None:
            self._patches = tuple(self._make())
        return self._patches

    def bounds_after(self, m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bounding box of the shape moved by ``m``: exact for translations and quarter turns, else a little large."""
        c = _apply(m, _corners(self.lo, self.hi))
        return c.min(0), c.max(0)

    def baked(self, m: np.ndarray) -> "Shape":
        lo, hi = self.bounds_after(m)
        return Shape(lambda: [Patch(_apply(m @ p.matrix, p.points), p.uv, p.material, np.eye(4), p.floor_cap)
                              for p in self.patches], lo, hi)


def _box_of(lo, hi) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    return tuple(np.asarray(lo, np.float64).tolist()), tuple(np.asarray(hi, np.float64).tolist())  # type: ignore[return-value]


def _solid(lo: tuple, hi: tuple, shape: "Shape", matrix: np.ndarray) -> "Solid":
    """A Solid without the dataclass checks (placement makes many; a shape's box always has volume)."""
    s = object.__new__(Solid)
    for name, value in (("lo", lo), ("hi", hi), ("shape", shape), ("matrix", matrix)):
        object.__setattr__(s, name, value)
    return s


@dataclass(frozen=True, eq=False)
class Solid(Box):
    """A closed surface (a ``Shape``) moved by a rigid ``matrix``; ``lo`` / ``hi`` bound it in the world.

    For a solid turned by other than quarter turns the bounds are those of its turned local box (a little large).
    """

    shape: Shape | None = None
    matrix: np.ndarray = field(default_factory=_identity)

    @staticmethod
    def of(patches: list[Patch] | tuple[Patch, ...], matrix: np.ndarray | None = None) -> "Solid":
        """A solid of ready patches, with exact bounds."""
        m = np.eye(4) if matrix is None else matrix
        shape = Shape.of_patches(patches)
        pts = np.concatenate([_apply(m @ p.matrix, p.points).reshape(-1, 3) for p in patches])
        return Solid(*_box_of(pts.min(0), pts.max(0)), shape, m)

    @staticmethod
    def lazy(make, lo, hi) -> "Solid":
        """A solid whose patches ``make()`` builds on first use, inside the local box [lo, hi]."""
        return Solid(*_box_of(lo, hi), Shape(make, lo, hi), np.eye(4))

    @property
    def patches(self) -> tuple[Patch, ...]:
        """The patches in the shape's frame (see ``world_patches``)."""
        return self.shape.patches

    def placed(self, m: np.ndarray) -> "Solid":
        """The solid moved rigidly by ``m`` (copies keep identical local points)."""
        matrix = m @ self.matrix
        if _axis_aligned(m):
            c = _apply(m, _corners(self.lo, self.hi))
            lo, hi = c.min(0), c.max(0)
        else:
            lo, hi = self.shape.bounds_after(matrix)
        return _solid(*_box_of(lo, hi), self.shape, matrix)

    def baked(self, m: np.ndarray) -> "Solid":
        """``m`` applied to the points themselves (for building templates: scaling, tilting parts)."""
        if np.linalg.det(m[:3, :3]) <= 0:
            raise ValueError("a solid's transform must keep its orientation (positive determinant)")
        shape = self.shape.baked(m @ self.matrix)
        return Solid(*_box_of(shape.lo, shape.hi), shape, np.eye(4))

    def translated(self, dx: float, dy: float, dz: float = 0.0) -> "Solid":
        m = self.matrix.copy()
        m[:3, 3] += (dx, dy, dz)
        (x0, y0, z0), (x1, y1, z1) = self.lo, self.hi
        return _solid((x0 + dx, y0 + dy, z0 + dz), (x1 + dx, y1 + dy, z1 + dz), self.shape, m)

    def world_patches(self) -> list[Patch]:
        return [p.placed(self.matrix) for p in self.patches]

    def surfaces(self, material: str) -> list[Patch]:
        """The patches to mesh, in ``material`` unless a patch names its own (see ``merge``); bottom caps resting
        on the floor are left out."""
        out = []
        for p in self.world_patches():
            if p.floor_cap and p.world_points()[..., 2].max() <= 1e-9:
                continue
            out.append(p if p.material else replace(p, material=material))
        return out

    def materials(self) -> set[str]:
        """Materials named by the patches themselves (a merged solid's)."""
        return {p.material for p in self.patches if p.material}


def merge(parts: list[tuple[Box, str]]) -> Solid:
    """Several solids (or boxes) as one part, each keeping its material: a row of books is one part, not fifty."""
    solids = [(as_solid(p), m) for p, m in parts]
    lo = np.min([s.lo for s, _ in solids], axis=0)
    hi = np.max([s.hi for s, _ in solids], axis=0)

    def make() -> list[Patch]:
        return [replace(p, material=p.material or m) for s, m in solids for p in s.world_patches()]

    return Solid.lazy(make, lo, hi)


Part = Box  # a Box or a Solid


def as_solid(box: Box) -> Solid:
    """A plain box as a (sharp-edged) solid, so it can be rotated."""
    if isinstance(box, Solid):
        return box
    (x0, y0, z0), (sx, sy, sz) = box.lo, box.size
    # Built at the origin and moved: boxes of one size share local points (and so triangles and colours).
    return rounded_box(0.0, 0.0, 0.0, sx, sy, sz, 0.0).placed(translation(x0, y0, z0))


def turn_matrix(k: int, width: float, depth: float) -> np.ndarray:
    """``pipeline.geometry.quarter_turn_box``'s map of the footprint [0, w] x [0, d] as a matrix."""
    k %= 4
    shift = ((0.0, 0.0), (depth, 0.0), (width, depth), (0.0, width))[k]
    return translation(*shift) @ rot_z(k * math.pi / 2) if k else np.eye(4)


def turn_part(part: Box, k: int, width: float, depth: float) -> Box:
    """Quarter-turn a box or solid about the footprint [0, w] x [0, d] (see ``quarter_turn_box``)."""
    if isinstance(part, Solid):
        return part.placed(_exact_turn(turn_matrix(k, width, depth))) if k % 4 else part
    return quarter_turn_box(part, k, width, depth)


def _exact_turn(m: np.ndarray) -> np.ndarray:
    m = m.copy()
    m[:2, :2] = np.rint(m[:2, :2])  # cos(pi/2) is not exactly 0 in floating point
    return m


def rotate_part(part: Box, angle: float, cx: float, cy: float) -> Solid:
    """A part turned by ``angle`` (radians, counter-clockwise from above) about (cx, cy)."""
    return as_solid(part).placed(about(rot_z(angle), cx, cy))


def part_surfaces(part: Box, material: str) -> list[Panel | Patch]:
    """What the mesher draws of one part: a box's faces (not the bottom on the floor) or a solid's patches."""
    if isinstance(part, Solid):
        return list(part.surfaces(material))
    return box_panels(part, material, skip_bottom=part.lo[2] <= 1e-9)


# ------------------------------------------------------------------ outlines


@dataclass(frozen=True)
class Outline:
    """A closed counter-clockwise loop of points (N, 2) with outward unit normals (N, 2).

    The loop is an inner rectangle with a fan of normals at each corner; a
    sweep offsets it along the normals, which rounds the corners. ``split``
    holds the indices of the four corner-fan midpoints (SE, NE, NW, SW), where
    a cap's grid has its corners.
    """

    points: np.ndarray
    normals: np.ndarray
    split: tuple[int, int, int, int]


def rect_outline(cx: float, cy: float, w: float, d: float, arc: int = 4, edge: tuple[int, int] = (1, 1)) -> Outline:
    """Inner rectangle of size w x d (either may be 0) centred at (cx, cy), ``arc`` steps per corner.

    ``edge`` = (segments along x, segments along y) of the straight sides.
    """
    if arc < 1:
        raise ValueError(f"corner steps must be >= 1, got {arc}")
    half, along, normals, split = _outline_template(arc, tuple(edge))
    return Outline(np.array([cx, cy]) + (half + along) * np.array([w, d]), normals, split)


@functools.lru_cache(maxsize=64)
def _outline_template(arc: int, edge: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple]:
    """For ``rect_outline``: each point's corner (+-1/2, +-1/2) and step along a straight side, both in units of
    the inner rectangle's (w, d); the normals; the split indices."""
    corners = ((1.0, -1.0, -90.0), (1.0, 1.0, 0.0), (-1.0, 1.0, 90.0), (-1.0, -1.0, 180.0))  # SE, NE, NW, SW
    signs, steps_xy, nrm, split = [], [], [], []
    for c, (x, y, a0) in enumerate(corners):
        for j in range(arc + 1):
            a = math.radians(a0 + 90.0 * j / arc)
            signs.append((x, y))
            steps_xy.append((0.0, 0.0))
            nrm.append((math.cos(a), math.sin(a)))
            if j == arc // 2:
                split.append(len(signs) - 1)
        nx, ny, _ = corners[(c + 1) % 4]
        steps = edge[1] if c % 2 == 0 else edge[0]  # SE->NE runs along y, NE->NW along x, ...
        a = math.radians(a0 + 90.0)
        for j in range(1, steps):
            t = j / steps
            signs.append((x, y))
            steps_xy.append(((nx - x) / 2 * t, (ny - y) / 2 * t))
            nrm.append((math.cos(a), math.sin(a)))
    out = (np.asarray(signs) / 2, np.asarray(steps_xy), np.asarray(nrm))
    for a in out:
        a.flags.writeable = False  # shared by every outline of this layout
    return (*out, tuple(split))


def _chord_params(chain: np.ndarray) -> np.ndarray:
    seg = np.linalg.norm(np.diff(chain, axis=0), axis=1)
    total = seg.sum()
    if total < 1e-12:
        return np.linspace(0.0, 1.0, len(chain))
    return np.concatenate([[0.0], np.cumsum(seg)]) / total


def _loop_chain(loop: np.ndarray, a: int, b: int) -> np.ndarray:
    n = len(loop)
    idx = [(a + k) % n for k in range(((b - a) % n) + 1)]
    return loop[idx]


def coons_cap(ring: np.ndarray, split: tuple[int, int, int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A grid filling a closed planar loop (N, 3) whose corners are at ``split``; faces +z when the loop is CCW.

    Returns points (T, S, 3) and the grid parameters s (S,), t (T,) in [0, 1].
    """
    se, ne, nw, sw = split
    bottom = _loop_chain(ring, sw, se)
    right = _loop_chain(ring, se, ne)
    top = _loop_chain(ring, ne, nw)[::-1]
    left = _loop_chain(ring, nw, sw)[::-1]
    if len(bottom) != len(top) or len(left) != len(right):
        raise ValueError("a cap needs opposite sides with equal point counts")
    s = (_chord_params(bottom) + _chord_params(top)) / 2
    t = (_chord_params(left) + _chord_params(right)) / 2
    S, T = s[None, :, None], t[:, None, None]
    p00, p10, p01, p11 = bottom[0], bottom[-1], top[0], top[-1]
    grid = ((1 - T) * bottom[None] + T * top[None] + (1 - S) * left[:, None] + S * right[:, None]
            - ((1 - S) * (1 - T) * p00 + S * (1 - T) * p10 + (1 - S) * T * p01 + S * T * p11))
    grid[0], grid[-1], grid[:, 0], grid[:, -1] = bottom, top, left, right  # exact boundary
    return grid, s, t


# ------------------------------------------------------------------ sweeps


def sweep(outline: Outline, profile: list[tuple[float, float]], caps: bool = True, dome_top: float = 0.0,
          dome_bottom: float = 0.0, uv_offset: tuple[float, float] = (0.0, 0.0), closed_profile: bool = False) -> Solid:
    """The outline offset along its normals by ``profile`` [(offset, z), ...] from bottom to top.

    Caps close the first (facing down) and last (facing up) rings; ``dome_*``
    lifts a cap's centre by that many metres (a cushion). A ``closed_profile``
    (last point == first) needs no caps: a shell such as a lampshade.
    """
    prof = np.asarray(profile, dtype=np.float64)
    pts2, nrm = outline.points, outline.normals
    loop = np.concatenate([np.arange(len(pts2)), [0]])  # the seam column repeats the first
    xy = pts2[loop][None, :, :] + prof[:, 0, None, None] * nrm[loop][None, :, :]
    lo = np.array([*xy.reshape(-1, 2).min(0), prof[:, 1].min() - max(dome_bottom, 0.0)])
    hi = np.array([*xy.reshape(-1, 2).max(0), prof[:, 1].max() + max(dome_top, 0.0)])
    return Solid.lazy(lambda: _sweep_patches(outline, prof, xy, caps, dome_top, dome_bottom, uv_offset, closed_profile),
                      lo, hi)


def _sweep_patches(outline: Outline, prof: np.ndarray, xy: np.ndarray, caps: bool, dome_top: float, dome_bottom: float,
                   uv_offset: tuple[float, float], closed_profile: bool) -> list[Patch]:
    z = np.broadcast_to(prof[:, 1, None, None], xy.shape[:2] + (1,))
    side = np.concatenate([xy, z], axis=2)
    widest = int(np.argmax(np.abs(prof[:, 0])))
    u = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(side[widest], axis=0), axis=1))])
    v = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(prof, axis=0), axis=1))])
    uv = np.stack(np.broadcast_arrays(u[None, :] + uv_offset[0], v[:, None] + uv_offset[1]), axis=2)
    patches = [Patch(side, uv)]
    if caps and not closed_profile:
        for ring, up, dome in ((side[-1, :-1], True, dome_top), (side[0, :-1], False, dome_bottom)):
            if np.ptp(ring[:, :2], axis=0).max() < 1e-9:
                continue  # a pole: the sweep closes itself
            grid, s, t = coons_cap(ring, outline.split)
            if dome:
                grid, s, t = _refined_cap_grid(grid, s, t, 4)  # enough nodes for a smooth dome
                bump = 16.0 * (s * (1 - s))[None, :] * (t * (1 - t))[:, None]
                grid[..., 2] += (dome if up else -dome) * bump
            if not up:
                grid = grid[:, ::-1]  # mirror the columns: faces down
            cap_uv = grid[..., :2] + np.asarray(uv_offset)
            patches.append(Patch(grid, cap_uv, floor_cap=not up))
    return patches


def _refined_cap_grid(grid: np.ndarray, s: np.ndarray, t: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rows = np.linspace(0, len(t) - 1, n * (len(t) - 1) + 1)
    cols = np.linspace(0, len(s) - 1, n * (len(s) - 1) + 1)
    return _bilinear(grid, rows, cols), np.interp(cols, np.arange(len(s)), s), np.interp(rows, np.arange(len(t)), t)


def quarter_arc(r: float, steps: int, start_deg: float, end_deg: float) -> list[tuple[float, float]]:
    return [(r * math.cos(math.radians(a)), r * math.sin(math.radians(a)))
            for a in np.linspace(start_deg, end_deg, steps + 1)]


def edge_profile(z0: float, z1: float, outer: float, r_bottom: float, r_top: float, steps: int = 3) -> list[tuple[float, float]]:
    """A side profile from z0 to z1 at offset ``outer`` with rounded bottom and top edges of the given radii."""
    prof: list[tuple[float, float]] = []
    if r_bottom > 0:
        prof += [(outer - r_bottom + dx, z0 + r_bottom + dz) for dx, dz in quarter_arc(r_bottom, steps, -90, 0)]
    else:
        prof.append((outer, z0))
    if r_top > 0:
        prof += [(outer - r_top + dx, z1 - r_top + dz) for dx, dz in quarter_arc(r_top, steps, 0, 90)]
    else:
        prof.append((outer, z1))
    return prof


def rounded_box(x0: float, y0: float, z0: float, sx: float, sy: float, sz: float, r: float,
                corner: float | None = None, steps: int = 3, dome_top: float = 0.0, dome_bottom: float = 0.0,
                r_bottom: float | None = None, uv_offset: tuple[float, float] = (0.0, 0.0), edge: tuple[int, int] = (1, 1)) -> Solid:
    """A box [x0, x0 + sx] x [y0, y0 + sy] x [z0, z0 + sz] with edges rounded by ``r``.

    ``corner`` (>= r) rounds the vertical edges more (a table top's corners);
    ``r_bottom`` the bottom edges differently; r = 0 gives a sharp box.
    """
    rb = r if r_bottom is None else r_bottom
    rc = max(r, rb) if corner is None else max(corner, r, rb)
    if min(sx, sy) < 2 * rc - 1e-12 or sz < r + rb - 1e-12:
        raise ValueError(f"rounding {r}, {rc} too large for a box of {sx} x {sy} x {sz}")
    arc = 2 * max(1, steps // 2) if rc > 0 else 2
    outline = rect_outline(x0 + sx / 2, y0 + sy / 2, max(sx - 2 * rc, 0.0), max(sy - 2 * rc, 0.0), arc, edge)
    prof = edge_profile(z0, z0 + sz, rc, rb, r, steps)
    return sweep(outline, prof, dome_top=dome_top, dome_bottom=dome_bottom, uv_offset=uv_offset)


def lathe(cx: float, cy: float, profile: list[tuple[float, float]], segments: int = 16, closed_profile: bool = False,
          uv_offset: tuple[float, float] = (0.0, 0.0)) -> Solid:
    """Surface of revolution about the vertical axis through (cx, cy); ``profile`` [(radius, z), ...] bottom to top.

    ``segments`` (a multiple of 4) around; a profile that starts or ends at radius 0 closes on the axis.
    """
    if segments % 4 or segments < 8:
        raise ValueError(f"lathe segments must be a multiple of 4 and >= 8, got {segments}")
    return sweep(rect_outline(cx, cy, 0.0, 0.0, segments // 4), profile, closed_profile=closed_profile, uv_offset=uv_offset)


def cylinder(cx: float, cy: float, z0: float, radius: float, height: float, segments: int = 16,
             r_top: float | None = None) -> Solid:
    """A vertical cylinder (a frustum when ``r_top`` differs), closed at both ends."""
    return lathe(cx, cy, [(radius, z0), (radius if r_top is None else r_top, z0 + height)], segments)


def rod(p0: tuple[float, float, float], p1: tuple[float, float, float], radius: float, segments: int = 8,
        r1: float | None = None) -> Solid:
    """A cylinder from p0 to p1 (any direction), radius tapering to ``r1``."""
    a, b = np.asarray(p0, float), np.asarray(p1, float)
    d = b - a
    length = float(np.linalg.norm(d))
    base = cylinder(0.0, 0.0, 0.0, radius, length, segments, r1)
    return base.baked(_frame_to(d / length, a))


def _frame_to(direction: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """A rotation taking +z to ``direction`` (unit), then a move to ``origin``."""
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(z, direction)
    s, c = float(np.linalg.norm(axis)), float(direction @ z)
    m = np.eye(4)
    if s > 1e-12:
        k = axis / s
        K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        m[:3, :3] = np.eye(3) + s * K + (1 - c) * (K @ K)
    elif c < 0:
        m[:3, :3] = np.diag([1.0, -1.0, -1.0])
    m[:3, 3] = origin
    return m


def ellipsoid(cx: float, cy: float, cz: float, rx: float, ry: float, rz: float, segments: int = 16, rings: int = 8) -> Solid:
    """An ellipsoid centred at (cx, cy, cz) with semi-axes rx, ry, rz."""
    prof = [(math.sin(a), -math.cos(a)) for a in np.linspace(0, math.pi, rings + 1)]
    prof[0], prof[-1] = (0.0, -1.0), (0.0, 1.0)
    unit = lathe(0.0, 0.0, prof, segments)
    return unit.baked(translation(cx, cy, cz) @ scaling(rx, ry, rz))


def ribbon(polyline: np.ndarray, thickness: float, z0: float, z1: float, uv_offset: tuple[float, float] = (0.0, 0.0)) -> Solid:
    """A band of ``thickness`` centred on a polyline (N, 2) in the xy plane, from z0 to z1, closed at its ends."""
    p = np.asarray(polyline, dtype=np.float64)
    seg = np.diff(p, axis=0)
    seg /= np.linalg.norm(seg, axis=1, keepdims=True)
    tang = np.concatenate([seg[:1], seg[:-1] + seg[1:], seg[-1:]])
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    right = np.stack([tang[:, 1], -tang[:, 0]], axis=1)  # right of the walking direction: the front
    h = thickness / 2
    front, back = p + h * right, p - h * right
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])

    def wall(line: np.ndarray, ss: np.ndarray) -> Patch:
        pts = np.stack([np.concatenate([line, np.full((len(line), 1), z)], axis=1) for z in (z0, z1)])
        uv = np.stack([np.stack([ss + uv_offset[0], np.full(len(ss), z - z0 + uv_offset[1])], 1) for z in (z0, z1)])
        return Patch(pts, uv)

    def strip(a: np.ndarray, b: np.ndarray, z: float) -> Patch:  # rows a then b, at height z
        pts = np.stack([np.concatenate([line, np.full((len(line), 1), z)], axis=1) for line in (a, b)])
        uv = pts[..., :2] + np.asarray(uv_offset)
        return Patch(pts, uv)

    patches = [wall(front, s), wall(back[::-1], s[-1] - s[::-1]),
               strip(front, back, z1), strip(back, front, z0),
               wall(np.stack([back[0], front[0]]), np.array([0.0, thickness])),
               wall(np.stack([front[-1], back[-1]]), np.array([0.0, thickness]))]
    return Solid.of(patches)


# ------------------------------------------------------------------ measures


def mesh_of(solid: Solid, spacing: float = 1e9) -> tuple[np.ndarray, np.ndarray]:
    """All patches of a solid as one triangle soup (vertices, faces), at ``spacing``."""
    verts, faces, n = [], [], 0
    for p in solid.world_patches():
        v, _, f = p.mesh(spacing)
        verts.append(v)
        faces.append(f + n)
        n += len(v)
    return np.concatenate(verts), np.concatenate(faces)


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Volume enclosed by a closed triangle surface: positive when it faces outwards."""
    t = vertices[faces]
    return float(np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() / 6.0)


def off_axis_area_fraction(vertices: np.ndarray, faces: np.ndarray, degrees: float = 10.0) -> float:
    """Area share of the triangles whose normal is more than ``degrees`` from every world axis (either sign)."""
    v = np.asarray(vertices, dtype=np.float64)
    t = v[np.asarray(faces)]
    n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    double_area = np.linalg.norm(n, axis=1)
    ok = double_area > 0
    cosines = np.abs(n[ok]) / double_area[ok, None]
    off = cosines.max(axis=1) < math.cos(math.radians(degrees))
    total = double_area.sum()
    return float(double_area[ok][off].sum() / total) if total > 0 else 0.0
