"""A handheld-operator-like scan through a scene's free space, room by room, and its keyframes (no bpy).

The operator scans the scene one room (region) at a time and enters every one
of them. The traversable map is split into regions: the scene's rooms when
they are known (``region_labels_from_rooms``; a room is any union of
rectangles: an L, an open-plan room, a corridor), otherwise places of open space
separated by doorway-like narrows (``region_labels_from_map``, the general
case of a bring-your-own mesh). Inside each region the operator visits
viewpoints that reach all of its free space: its most open cell (its *core*),
then, while some cell of the region is farther than ``viewpoint_spacing_m``
(geodesic) from every viewpoint, the most open cell near the farthest one. The
viewpoints of a region are visited in a greedy nearest-next order along
geodesic distances before the operator goes on to the nearest region not yet
scanned; the walk follows shortest paths that keep clear of obstacles on a
planning grid that is refined where coarsening would close a narrow door.

A hand-held scan does not see everything: a seed-drawn share
(``skip_probability``) of each region's viewpoints other than its core are
skipped (corners not walked into), as long as the walked path still reaches
all but about half of ``far_area_max_share`` of the traversable area within
``far_radius_m``. The frame budget acts on the same places: a scan with fewer
than ``min_keyframes`` keyframes is planned again with closer viewpoints, one
with more than ``max_keyframes`` skips further viewpoints (never a core), then
the turns at viewpoints other than the cores (surfaces not looked at).
Incompleteness thus lives inside rooms, never at the end of the tour.

The walked path is smoothed; the gaze follows the walking direction with a slow
left-right sweep and a turn at the viewpoints (surfaces behind the operator
stay unseen); height and pitch wobble slightly. Keyframes are taken from the
continuous trajectory whenever the camera has moved ``keyframe_translation_m``
or turned ``keyframe_rotation_deg`` since the last one, as a SLAM keyframe
selector does (the released data's ``seq-50cm-60deg``).

Frames and units: world z up, metres, radians inside; yaw follows
``aclkit.conventions`` (0 looks along +y). All randomness comes from the
passed ``numpy.random.Generator``; the same generator state gives the same scan.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from aclkit.conventions import AGENT_CAMERA_HEIGHT, rotation_error_deg, world_from_cam_look
from aclkit.recipe import ScanParams
from aclkit.scene_format import TraversableMap

STANDING_CAMERA_HEIGHT = 1.5  # metres: a handheld camera at chest/eye level
EIGHT = np.ones((3, 3), dtype=bool)  # 8-connectivity for ndimage.label
CUT_OFF_SHARE = 0.02  # the planning grid is refined when coarsening cuts off more than this share of the free space
FAR_PLANNING_MARGIN = 0.5
MIN_DENSIFY_STEPS, MIN_DENSIFY_FACTOR = 6, 0.85  # closer viewpoints while a scan has fewer than min_keyframes  # skipping stops once the planner's estimate of the far share reaches this x the bound


@dataclass
class Trajectory:
    """A continuous camera path sampled every ``sample_step_m`` of walking.

    positions (N, 3) metres; yaw (N,) and pitch (N,) radians; ``viewpoints``
    (K, 2) the visited places in order.
    """

    positions: np.ndarray
    yaw: np.ndarray
    pitch: np.ndarray
    viewpoints: np.ndarray

    def pose(self, i: int) -> np.ndarray:
        return world_from_cam_look(self.positions[i], float(self.yaw[i]), float(self.pitch[i]))

    def poses(self, indices) -> list[np.ndarray]:
        return [self.pose(int(i)) for i in indices]

    @property
    def length_m(self) -> float:
        return float(np.linalg.norm(np.diff(self.positions[:, :2], axis=0), axis=1).sum())


# ------------------------------------------------------------------ grids and geodesics


def grid_graph(free: np.ndarray, cost: np.ndarray | None = None, step: float = 1.0):
    """8-connected graph over the free cells of ``free`` (H, W); edge weight = step length x ``step`` x mean
    cell cost. Returns the symmetric CSR graph and ``index`` (H, W): node number of each free cell (row-major
    order, as ``np.argwhere(free)``), -1 elsewhere."""
    h, w = free.shape
    cost = np.ones(free.shape) if cost is None else cost
    index = -np.ones((h, w), dtype=np.int64)
    index[free] = np.arange(free.sum())
    rows, cols, weights = [], [], []
    r0, c0 = np.nonzero(free)
    for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
        r1, c1 = r0 + dr, c0 + dc
        ok = (r1 < h) & (c1 >= 0) & (c1 < w)
        ok[ok] = free[r1[ok], c1[ok]]
        a, b = (r0[ok], c0[ok]), (r1[ok], c1[ok])
        rows.append(index[a])
        cols.append(index[b])
        weights.append(math.hypot(dr, dc) * step * 0.5 * (cost[a] + cost[b]))
    n = int(free.sum())
    g = coo_matrix((np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)).tocsr()
    return g + g.T, index


def geodesic_from(free: np.ndarray, sources_rc: np.ndarray, step: float, graph=None, index=None) -> np.ndarray:
    """(H, W) geodesic distance (8-connected, ``step`` metres per cell) from the nearest source cell (rows of
    ``sources_rc`` (S, 2) on free cells); inf where unreachable or not free."""
    if graph is None:
        graph, index = grid_graph(free, step=step)
    out = np.full(free.shape, np.inf)
    src = index[sources_rc[:, 0], sources_rc[:, 1]] if len(sources_rc) else np.zeros(0, np.int64)
    src = np.unique(src[src >= 0])
    if len(src):
        out[free] = dijkstra(graph, indices=src, min_only=True)
    return out


def snap_to_free(tmap: TraversableMap, xy: np.ndarray) -> np.ndarray:
    """(N, 2) map cells (row, col) of world points (N, 2), each moved to the nearest free cell if it is not on one."""
    rc = tmap.world_to_cell(np.asarray(xy, dtype=np.float64).reshape(-1, 2))
    h, w = tmap.shape
    rc[:, 0] = np.clip(rc[:, 0], 0, h - 1)
    rc[:, 1] = np.clip(rc[:, 1], 0, w - 1)
    _, (ir, ic) = ndimage.distance_transform_edt(~tmap.free, return_indices=True)
    return np.stack([ir[rc[:, 0], rc[:, 1]], ic[rc[:, 0], rc[:, 1]]], axis=1)


# ------------------------------------------------------------------ regions of the traversable map


def region_labels_from_rooms(tmap: TraversableMap, rooms: list[list[tuple[float, float, float, float]]]) -> np.ndarray:
    """(H, W) int: for each free cell the room (index into ``rooms``, each a list of rectangles (x0, y0, x1, y1)
    metres whose union is its floor: one for a rectangular room, more for an L or open-plan room) whose floor
    holds its centre, or the nearest one (cells in a doorway's wall); -1 off the free space."""
    labels = -np.ones(tmap.shape, dtype=np.int32)
    rc = np.argwhere(tmap.free)
    if not len(rooms) or not len(rc):
        return labels
    xy = tmap.cell_to_world(rc)
    dist = np.full((len(xy), len(rooms)), np.inf)
    for k, rects in enumerate(rooms):
        r = np.asarray(rects, dtype=np.float64).reshape(-1, 4)
        dx = np.maximum(np.maximum(r[None, :, 0] - xy[:, None, 0], xy[:, None, 0] - r[None, :, 2]), 0.0)
        dy = np.maximum(np.maximum(r[None, :, 1] - xy[:, None, 1], xy[:, None, 1] - r[None, :, 3]), 0.0)
        dist[:, k] = np.hypot(dx, dy).min(axis=1)
    labels[rc[:, 0], rc[:, 1]] = np.argmin(dist, axis=1)
    return labels


def region_labels_from_map(tmap: TraversableMap, core_clearance_m: float, min_region_m2: float) -> np.ndarray:
    """(H, W) int: a partition of the free space into regions separated by doorway-like narrows; -1 elsewhere.

    Cores are the connected parts of the free space at least ``core_clearance_m`` from any obstacle (a
    doorway, narrower than twice that, separates them); every free cell joins the geodesically nearest core;
    regions smaller than ``min_region_m2`` join their nearest neighbours. Regions are numbered by their
    top-left-most cell, so the partition depends only on the map.
    """
    free = tmap.free
    labels = -np.ones(free.shape, dtype=np.int32)
    if not free.any():
        return labels
    res = tmap.resolution
    clearance = ndimage.distance_transform_edt(free) * res
    cores, n = ndimage.label(clearance >= core_clearance_m, structure=EIGHT)
    graph, index = grid_graph(free, step=res)
    cells = np.argwhere(free)
    if n == 0:  # nothing is open enough: the whole free space is one region
        labels[free] = 0
        return labels
    keep = list(range(1, n + 1))
    while True:
        owner = -np.ones(len(cells), dtype=np.int64)  # node -> index into keep of the core it lies in
        for i, c in enumerate(keep):
            owner[index[cores == c]] = i
        sources = np.nonzero(owner >= 0)[0]
        _, _, nearest = dijkstra(graph, indices=sources, min_only=True, return_predecessors=True)
        region = np.where(nearest >= 0, owner[np.maximum(nearest, 0)], -1)
        area = np.bincount(region[region >= 0], minlength=len(keep)) * res * res
        small = area < min_region_m2
        if not small.any() or len(keep) == 1:
            break
        if small.all():
            small[int(np.argmax(area))] = False
        keep = [c for c, s in zip(keep, small) if not s]  # their cells go to the nearest other core next pass
    # Cells are row-major: number the regions by their first cell.
    present, first = np.unique(region[region >= 0], return_index=True)
    renumber = -np.ones(len(keep), dtype=np.int64)
    renumber[present[np.argsort(first)]] = np.arange(len(present))
    labels[cells[:, 0], cells[:, 1]] = np.where(region >= 0, renumber[np.maximum(region, 0)], -1)
    return labels


# ------------------------------------------------------------------ planning grid


@dataclass
class PlanningGrid:
    """The coarse grid the tour is planned on: a cell is free only if every map cell in it is free."""

    free: np.ndarray  # (h, w) bool
    labels: np.ndarray  # (h, w) int region of each free cell (of its centre map cell), -1 elsewhere
    k: int  # map cells per coarse cell along each axis
    res: float  # metres per coarse cell
    clearance: np.ndarray  # (h, w) metres to the nearest non-free coarse cell
    graph: object  # CSR graph of ``grid_graph`` with clearance costs
    index: np.ndarray  # (h, w) node of each free cell, -1 elsewhere
    origin: tuple[float, float]
    map_height_m: float

    def to_world(self, rc: np.ndarray) -> np.ndarray:
        rc = np.atleast_2d(rc)
        x = self.origin[0] + (rc[:, 1] + 0.5) * self.res
        y = self.origin[1] + self.map_height_m - (rc[:, 0] + 0.5) * self.res
        return np.stack([x, y], axis=1)


def _coarse(free: np.ndarray, k: int) -> np.ndarray:
    h, w = free.shape
    hh, ww = -(-h // k), -(-w // k)
    padded = np.zeros((hh * k, ww * k), dtype=bool)
    padded[:h, :w] = free
    return padded.reshape(hh, k, ww, k).all(axis=(1, 3))


def planning_grid(tmap: TraversableMap, params: ScanParams, labels: np.ndarray) -> PlanningGrid:
    """The coarsest grid (from ``planning_resolution_m`` down to the map's own) on which no region loses its
    free space and coarsening cuts off (it can close a narrow door) no part of ``min_region_m2`` and no more
    than ``CUT_OFF_SHARE`` of the free space in all; smaller cut-off slivers are dropped."""
    k = max(1, int(round(params.planning_resolution_m / tmap.resolution)))
    h, w = tmap.shape
    regions = set(np.unique(labels[labels >= 0]).tolist())
    while True:
        free = _coarse(tmap.free, k)
        hh, ww = free.shape
        centre = np.minimum(np.arange(hh) * k + k // 2, h - 1)[:, None], np.minimum(np.arange(ww) * k + k // 2,
                                                                                     w - 1)[None, :]
        coarse_labels = np.where(free, labels[centre], -1)
        free &= coarse_labels >= 0
        comp, n = ndimage.label(free, structure=EIGHT)
        sizes = np.bincount(comp.ravel())[1:] * (k * tmap.resolution) ** 2
        main = int(np.argmax(sizes)) + 1 if n else 0
        rest = sizes.sum() - sizes.max() if n else 0.0
        cut_off = n > 1 and (np.sort(sizes)[-2] >= params.min_region_m2 or rest > CUT_OFF_SHARE * sizes.sum())
        kept = comp == main
        lost = regions - set(np.unique(coarse_labels[kept]).tolist())
        if k == 1 or not (cut_off or lost):
            break
        k = max(1, k // 2)
    free = kept
    coarse_labels = np.where(free, coarse_labels, -1)
    res = k * tmap.resolution
    clearance = ndimage.distance_transform_edt(free) * res
    # Prefer cells with the requested clearance; in tight places accept what there is.
    cost = 1.0 + 4.0 * np.clip(params.clearance_m - clearance, 0.0, None) / max(params.clearance_m, 1e-6)
    graph, index = grid_graph(free, cost)
    return PlanningGrid(free, coarse_labels, k, res, clearance, graph, index, tmap.origin, h * tmap.resolution)


# ------------------------------------------------------------------ the tour


def _viewpoints_in_region(grid: PlanningGrid, unit_graph, in_region: np.ndarray, spacing_m: float) -> list[int]:
    """Nodes of a region's viewpoints: its most open cell, then, while some cell of the region is farther
    than ``spacing_m`` (geodesic) from every viewpoint, the most open cell within half the spacing of the
    farthest one (the operator walks into the corner, but keeps clear of the furniture)."""
    nodes = grid.index[in_region]
    clear = grid.clearance[in_region]
    first = int(nodes[int(np.argmax(clear))])
    chosen = [first]
    d = dijkstra(unit_graph, indices=first)
    d_region = d[nodes]
    while d_region.max() > spacing_m:
        far = int(nodes[int(np.argmax(d_region))])
        near = dijkstra(unit_graph, indices=far, limit=0.5 * spacing_m)[nodes]
        ok = np.isfinite(near)
        score = np.where(ok, clear - 1e-3 * near, -np.inf)  # most open; ties: closest to the far cell
        pick = int(nodes[int(np.argmax(score))])
        chosen.append(pick)
        d = np.minimum(d, dijkstra(unit_graph, indices=pick))
        d_region = d[nodes]
    return chosen


@dataclass
class TourPlan:
    """Candidate viewpoints of every region and the clearance-weighted geodesics between them (planning grid)."""

    grid: PlanningGrid
    cells: np.ndarray  # (K, 2) coarse (row, col) of the viewpoints
    region: np.ndarray  # (K,) region of each
    core: np.ndarray  # (K,) bool: the region's most open cell (never skipped)
    dist: np.ndarray  # (K, nodes) geodesic cost from each viewpoint
    pred: np.ndarray  # (K, nodes) shortest-path predecessors
    regions: list[int]  # every region of the map
    unplanned: list[int]  # regions without a cell on the planning grid (cannot be entered)

    @property
    def nodes(self) -> np.ndarray:
        return self.grid.index[self.cells[:, 0], self.cells[:, 1]]


def candidate_viewpoints(tmap: TraversableMap, labels: np.ndarray, params: ScanParams) -> TourPlan:
    """Viewpoints per region (``_viewpoints_in_region``) and the clearance-weighted geodesics between them."""
    grid = planning_grid(tmap, params, labels)
    unit_graph, _ = grid_graph(grid.free, step=grid.res)
    regions = sorted(np.unique(labels[labels >= 0]).tolist())
    picks, region, core, unplanned = [], [], [], []
    for r in regions:
        in_r = grid.labels == r
        if not in_r.any():
            unplanned.append(r)
            continue
        chosen = _viewpoints_in_region(grid, unit_graph, in_r, params.viewpoint_spacing_m)
        picks += chosen
        region += [r] * len(chosen)
        core += [True] + [False] * (len(chosen) - 1)
    flat_cells = np.argwhere(grid.free)
    cells = flat_cells[np.array(picks, np.int64)] if picks else np.zeros((0, 2), np.int64)
    nodes = np.array(picks, np.int64)
    dist, pred = dijkstra(grid.graph, indices=nodes, return_predecessors=True)
    return TourPlan(grid, cells, np.array(region, np.int64), np.array(core, bool), dist, pred, regions, unplanned)


def order_tour(plan: TourPlan, kept: np.ndarray, start: int) -> list[int]:
    """Visiting order of the kept viewpoints: from ``start``, the nearest (geodesic) kept viewpoint of the
    current region until it is done, then the nearest viewpoint of a region not yet scanned."""
    nodes = plan.nodes
    left = set(np.nonzero(kept)[0].tolist()) - {start}
    order = [start]
    while left:
        here = order[-1]
        same = [j for j in left if plan.region[j] == plan.region[here]]
        pool = same or left
        nxt = min(pool, key=lambda j: (plan.dist[here, nodes[j]], j))
        order.append(nxt)
        left.remove(nxt)
    return order


def tour_path(plan: TourPlan, order: list[int]) -> np.ndarray:
    """Coarse (row, col) cells (M, 2) of the walked polyline through the viewpoints in ``order``."""
    nodes = plan.nodes
    flat_cells = np.argwhere(plan.grid.free)  # row-major, matches index numbering
    path = [int(nodes[order[0]])]
    for a, b in zip(order[:-1], order[1:]):
        seg = []
        node = int(nodes[b])
        while node != nodes[a]:
            seg.append(node)
            node = int(plan.pred[a, node])
            if node < 0:
                raise ValueError("viewpoints are not connected on the planning grid")
        path.extend(reversed(seg))
    return flat_cells[np.array(path)]


def far_share_estimate(plan: TourPlan, path_rc: np.ndarray, radius_m: float) -> float:
    """Share of the planning grid's free cells farther than ``radius_m`` (geodesic) from the walked cells."""
    g = plan.grid
    d = geodesic_from(g.free, path_rc, g.res)
    return float((d[g.free] > radius_m).mean())


# ----------------------------------------------------------------- the walk itself


def _resample(polyline: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Points every ``step`` metres along a polyline (M, 2), and their arc lengths."""
    seg = np.linalg.norm(np.diff(polyline, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-9])
    polyline = polyline[keep]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(polyline, axis=0), axis=1))])
    if s[-1] < step:
        return polyline[:1].copy(), np.zeros(1)
    t = np.arange(0.0, s[-1], step)
    return np.stack([np.interp(t, s, polyline[:, 0]), np.interp(t, s, polyline[:, 1])], axis=1), t


def walk(tmap: TraversableMap, params: ScanParams, polyline: np.ndarray, viewpoints: np.ndarray,
         rng: np.random.Generator, looks: np.ndarray | None = None) -> Trajectory:
    """The continuous scan along a polyline (M, 2) through viewpoints (K, 2): smoothing, gaze sweep, turns at
    viewpoints (where ``looks`` (K,) bool, default all), height/pitch wobble."""
    xy, s = _resample(polyline, params.sample_step_m)
    if params.smoothing_m > 0 and len(xy) > 3:
        sigma = params.smoothing_m / params.sample_step_m
        smooth = ndimage.gaussian_filter1d(xy, sigma, axis=0, mode="nearest")
        ok = tmap.is_free(smooth)
        xy = np.where(ok[:, None], smooth, xy)  # never smooth a point into an obstacle

    # Walking direction (yaw convention: forward = (-sin yaw, cos yaw)).
    if len(xy) < 2:  # a single viewpoint and no walk (a very small room): the operator only looks around
        walk_yaw = np.full(1, rng.uniform(-math.pi, math.pi))
    else:
        d = np.gradient(xy, axis=0)
        walk_yaw = np.unwrap(np.arctan2(-d[:, 0], d[:, 1] + 1e-12))
        walk_yaw = ndimage.gaussian_filter1d(walk_yaw, max(1.0, 0.2 / params.sample_step_m), mode="nearest")
    phase = rng.uniform(0, 2 * math.pi)
    sweep = math.radians(params.sweep_amplitude_deg) * np.sin(2 * math.pi * s / params.sweep_period_m + phase)

    # Turn at viewpoints: insert in-place rotation samples (the operator looks around).
    step_rot = params.sample_step_m / 0.3  # radians per sample: about 1 rad per 0.3 m of walking time
    positions, yaw = [], []
    looks = np.ones(len(viewpoints), bool) if looks is None else np.asarray(looks, bool)
    vp_near: dict[int, bool] = {}  # sample index -> does the operator look around there
    for v, look in zip(viewpoints, looks):
        i = int(np.argmin(np.linalg.norm(xy - v, axis=1)))
        vp_near[i] = vp_near.get(i, False) or bool(look)
    extra = 0.0
    for i in range(len(xy)):
        base = walk_yaw[i] + sweep[i] + extra
        positions.append(xy[i])
        yaw.append(base)
        if i not in vp_near:
            continue
        side = 1 if rng.random() < 0.5 else -1  # drawn at every viewpoint: skipping a turn changes no other
        if vp_near[i] and params.look_around_deg > 0:
            turn = math.radians(params.look_around_deg) * side
            n = max(1, int(abs(turn) / step_rot))
            for k in range(1, n + 1):
                positions.append(xy[i])
                yaw.append(base + turn * k / n)
            extra += turn
    positions = np.array(positions)
    yaw = np.array(yaw)
    n = len(positions)
    t = np.arange(n) * params.sample_step_m
    base_h = AGENT_CAMERA_HEIGHT if params.camera_height == "agent" else STANDING_CAMERA_HEIGHT
    ph = rng.uniform(0, 2 * math.pi, 2)
    height = base_h + params.height_jitter_m * np.sin(2 * math.pi * t / 1.7 + ph[0])
    pitch = math.radians(params.pitch_jitter_deg) * np.sin(2 * math.pi * t / 2.3 + ph[1])
    return Trajectory(np.column_stack([positions, height]), np.mod(yaw, 2 * math.pi), pitch, viewpoints)


def select_keyframes(traj: Trajectory, translation_m: float, rotation_deg: float) -> np.ndarray:
    """Indices into the trajectory: the first sample, then every sample that has moved
    ``translation_m`` or turned ``rotation_deg`` (full 3D rotation angle) since the last keyframe."""
    keep = [0]
    last = traj.pose(0)
    for i in range(1, len(traj.positions)):
        pose = traj.pose(i)
        moved = np.linalg.norm(pose[:3, 3] - last[:3, 3])
        turned = rotation_error_deg(pose[:3, :3], last[:3, :3])
        if moved >= translation_m or turned >= rotation_deg:
            keep.append(i)
            last = pose
    return np.array(keep)


def sparse_keyframes(keyframes: np.ndarray) -> np.ndarray:
    """The supplement's sparse variant: every other keyframe."""
    return keyframes[::2]


# ----------------------------------------------------------------- the whole scan walk


@dataclass
class ScanWalk:
    """A planned scan: the trajectory, its keyframes and what the planner decided."""

    trajectory: Trajectory
    keyframes: np.ndarray  # indices into the trajectory
    plan: TourPlan
    kept: np.ndarray  # (K,) bool: candidate viewpoints walked to
    looks: np.ndarray  # (K,) bool: where the operator turns around (at kept viewpoints)
    order: list[int]  # visiting order (indices of candidates)
    far_share_estimate: float  # on the planning grid, from the walked cells
    budget_met: bool  # at most max_keyframes (the minimum is met by denser viewpoints where it can be)
    spacing_m: float  # the viewpoint spacing planned with
    events: list[str] = field(default_factory=list)  # what the planner had to do (restored skips, ...)

    @property
    def skipped(self) -> np.ndarray:
        return ~self.kept


def _synthesise(tmap, params, plan, kept, looks, start, walk_seed):
    order = order_tour(plan, kept, start)
    path_rc = tour_path(plan, order)
    traj = walk(tmap, params, plan.grid.to_world(path_rc), plan.grid.to_world(plan.cells[order]),
                np.random.default_rng(walk_seed), looks[order])
    keys = select_keyframes(traj, params.keyframe_translation_m, params.keyframe_rotation_deg)
    return order, path_rc, traj, keys


def plan_scan_walk(tmap: TraversableMap, labels: np.ndarray, params: ScanParams, rng: np.random.Generator,
                   keep: np.ndarray | None = None, look: np.ndarray | None = None) -> ScanWalk:
    """Plan the scan over the regions ``labels`` (H, W) of the map (see the module docstring).

    The frame budget: below ``min_keyframes`` the tour is planned again with closer viewpoints (up to
    ``MIN_DENSIFY_STEPS`` times); above ``max_keyframes`` further viewpoints are skipped, then the turns at
    viewpoints other than the cores. ``keep`` and ``look`` (K,) bool force candidate viewpoints (of a plan at
    ``params.viewpoint_spacing_m``) to be walked to and turned at: a rescan restoring what was skipped, with
    no densification. Deterministic in ``rng``'s state.
    """
    seed = int(rng.integers(2 ** 63))
    walk = _plan_at(tmap, labels, params, seed, keep, look)
    spacing = params.viewpoint_spacing_m
    for _ in range(MIN_DENSIFY_STEPS if keep is None and look is None and params.min_keyframes else 0):
        if len(walk.keyframes) >= params.min_keyframes:
            break
        spacing *= MIN_DENSIFY_FACTOR
        fewer = len(walk.keyframes)
        walk = _plan_at(tmap, labels, dataclasses.replace(params, viewpoint_spacing_m=spacing), seed, None, None)
        walk.events.insert(0, f"frame budget: {fewer} keyframes < {params.min_keyframes}, viewpoints every "
                              f"{spacing:.2f} m: {len(walk.keyframes)} keyframes")
    return walk


def _plan_at(tmap: TraversableMap, labels: np.ndarray, params: ScanParams, seed: int,
             keep: np.ndarray | None, look: np.ndarray | None) -> ScanWalk:
    """One plan at ``params.viewpoint_spacing_m``: drawn skips, then the ``max_keyframes`` budget."""
    rng = np.random.default_rng(seed)
    plan = candidate_viewpoints(tmap, labels, params)
    k = len(plan.cells)
    if k == 0:
        raise ValueError("the traversable map has no free space at the planning resolution")
    # Every draw up front, so that a rescan (other ``keep``) replays the same randomness.
    start_region = plan.region[plan.core][int(rng.integers(int(plan.core.sum())))]
    start = int(np.nonzero(plan.core & (plan.region == start_region))[0][0])
    candidates = rng.permutation(np.nonzero(~plan.core)[0])
    wants_skip = rng.random(len(candidates)) < params.skip_probability
    walk_seed = int(rng.integers(2 ** 63))
    forced = np.zeros(k, bool) if keep is None else np.asarray(keep, bool)
    forced_look = np.zeros(k, bool) if look is None else np.asarray(look, bool)
    if len(forced) != k or len(forced_look) != k:
        raise ValueError(f"keep / look have {len(forced)} / {len(forced_look)} entries for {k} candidate viewpoints")
    forced = forced | forced_look  # a turn is made where the operator stands
    bound = FAR_PLANNING_MARGIN * params.far_area_max_share
    radius = max(params.far_radius_m - 0.5 * params.keyframe_translation_m, 0.0)

    kept = np.ones(k, bool)
    looks = np.ones(k, bool)
    estimate = far_share_estimate(plan, tour_path(plan, order_tour(plan, kept, start)), radius)

    def try_skip(j) -> bool:
        nonlocal estimate
        if forced[j]:
            return False
        kept[j] = False
        e = far_share_estimate(plan, tour_path(plan, order_tour(plan, kept, start)), radius)
        if e <= max(bound, estimate):
            estimate = e
            return True
        kept[j] = True
        return False

    for j, skip in zip(candidates, wants_skip):
        if skip:
            try_skip(j)
    order, path_rc, traj, keys = _synthesise(tmap, params, plan, kept, looks, start, walk_seed)
    events: list[str] = []
    budget = params.max_keyframes
    budget_met = not budget or len(keys) <= budget
    if not budget_met:  # the frame budget: skip further corners, then turns, in the same drawn order
        for j in candidates:
            if kept[j] and try_skip(j):
                order, path_rc, traj, keys = _synthesise(tmap, params, plan, kept, looks, start, walk_seed)
                if len(keys) <= budget:
                    budget_met = True
                    break
        for j in candidates if not budget_met else ():
            if kept[j] and not forced_look[j]:
                looks[j] = False
                order, path_rc, traj, keys = _synthesise(tmap, params, plan, kept, looks, start, walk_seed)
                if len(keys) <= budget:
                    budget_met = True
                    break
        events.append(f"frame budget: at most {budget} keyframes, {int((~kept).sum())} viewpoints skipped, "
                      f"{int((kept & ~looks).sum())} turns left out, {len(keys)} keyframes"
                      + ("" if budget_met else " (not met: every room kept and turned around in)"))
    looks &= kept
    return ScanWalk(traj, keys, plan, kept, looks, order, estimate, budget_met, params.viewpoint_spacing_m, events)


def plan_trajectory(tmap: TraversableMap, params: ScanParams, rng: np.random.Generator,
                    labels: np.ndarray | None = None) -> Trajectory:
    """The continuous scan over the map's regions (default: ``region_labels_from_map``)."""
    if labels is None:
        labels = region_labels_from_map(tmap, params.region_core_clearance_m, params.min_region_m2)
    return plan_scan_walk(tmap, labels, params, rng).trajectory
