"""A handheld-operator-like scan through a scene's free space, and its keyframes (no bpy).

The operator visits viewpoints spread over the traversable map (farthest-point
sampling), in a greedy nearest-next order along geodesic distances, walking
shortest paths that keep clear of obstacles. The walked path is smoothed; the
gaze follows the walking direction with a slow left-right sweep and a turn at
every viewpoint; height and pitch wobble slightly. Keyframes are taken from
the continuous trajectory whenever the camera has moved ``keyframe_translation_m``
or turned ``keyframe_rotation_deg`` since the last one (the released data's
``seq-50cm-60deg``).

Frames and units: world z up, metres, radians inside; yaw follows
``aclkit.conventions`` (0 looks along +y). All randomness comes from the
passed ``numpy.random.Generator``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from aclkit.conventions import AGENT_CAMERA_HEIGHT, rotation_error_deg, world_from_cam_look
from aclkit.recipe import ScanParams
from aclkit.scene_format import TraversableMap

STANDING_CAMERA_HEIGHT = 1.5  # metres: a handheld camera at chest/eye level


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


# ------------------------------------------------------------------ planning grid


def _planning_grid(tmap: TraversableMap, resolution: float) -> tuple[np.ndarray, int]:
    """Coarse free grid: a coarse cell is free only if every fine cell in it is free."""
    k = max(1, int(round(resolution / tmap.resolution)))
    h, w = tmap.free.shape
    hh, ww = -(-h // k), -(-w // k)
    padded = np.zeros((hh * k, ww * k), dtype=bool)
    padded[:h, :w] = tmap.free
    return padded.reshape(hh, k, ww, k).all(axis=(1, 3)), k


def _grid_graph(free: np.ndarray, cost: np.ndarray):
    """8-connected graph over free cells; edge weight = step length x mean cell cost."""
    h, w = free.shape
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
        weights.append(math.hypot(dr, dc) * 0.5 * (cost[a] + cost[b]))
    n = int(free.sum())
    g = coo_matrix((np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)).tocsr()
    return g + g.T, index


def _farthest_points(cells: np.ndarray, spacing_cells: float, rng: np.random.Generator) -> np.ndarray:
    """Indices into ``cells`` (N, 2) of a farthest-point sample until every cell is within ``spacing_cells``."""
    chosen = [int(rng.integers(len(cells)))]
    d = np.linalg.norm(cells - cells[chosen[0]], axis=1)
    while d.max() > spacing_cells:
        nxt = int(np.argmax(d))
        chosen.append(nxt)
        d = np.minimum(d, np.linalg.norm(cells - cells[nxt], axis=1))
    return np.array(chosen)


def plan_tour(tmap: TraversableMap, params: ScanParams, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """World (x, y) of the walked polyline (M, 2) through viewpoints (K, 2), in visiting order."""
    free, _ = _planning_grid(tmap, params.planning_resolution_m)
    if not free.any():
        raise ValueError("the traversable map has no free space at the planning resolution")
    # Keep to the largest connected part at planning resolution (coarsening can split narrow doors).
    labels, n = ndimage.label(free, structure=np.ones((3, 3)))
    if n > 1:
        free = labels == (np.argmax(np.bincount(labels.ravel())[1:]) + 1)
    res = tmap.shape[0] / free.shape[0] * tmap.resolution  # actual coarse cell size
    clearance = ndimage.distance_transform_edt(free) * res
    # Prefer cells with the requested clearance; in tight places accept what there is.
    cost = 1.0 + 4.0 * np.clip(params.clearance_m - clearance, 0.0, None) / max(params.clearance_m, 1e-6)
    graph, index = _grid_graph(free, cost)

    wanted = clearance >= min(params.clearance_m, 0.8 * clearance.max())
    cells = np.argwhere(wanted).astype(np.float64)
    picks = cells[_farthest_points(cells, params.viewpoint_spacing_m / res, rng)].astype(np.int64)
    nodes = index[picks[:, 0], picks[:, 1]]
    dist, pred = dijkstra(graph, indices=nodes, return_predecessors=True)

    order = [0]
    left = set(range(1, len(nodes)))
    while left:
        here = order[-1]
        nxt = min(left, key=lambda j: dist[here, nodes[j]])
        order.append(nxt)
        left.remove(nxt)

    flat_cells = np.argwhere(free)  # row-major, matches index numbering
    path = [int(nodes[order[0]])]
    for a, b in zip(order[:-1], order[1:]):
        seg = []
        node = int(nodes[b])
        while node != nodes[a]:
            seg.append(node)
            node = int(pred[a, node])
            if node < 0:
                raise ValueError("viewpoints are not connected on the planning grid")
        path.extend(reversed(seg))
    rc = flat_cells[np.array(path)]

    def to_world(rc_coarse: np.ndarray) -> np.ndarray:
        x = tmap.origin[0] + (rc_coarse[:, 1] + 0.5) * res
        y = tmap.origin[1] + tmap.shape[0] * tmap.resolution - (rc_coarse[:, 0] + 0.5) * res
        return np.stack([x, y], axis=1)

    return to_world(rc), to_world(picks[np.array(order)])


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


def plan_trajectory(tmap: TraversableMap, params: ScanParams, rng: np.random.Generator) -> Trajectory:
    """The continuous scan: smoothed tour, gaze sweep, turns at viewpoints, height/pitch wobble."""
    polyline, viewpoints = plan_tour(tmap, params, rng)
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
    vp_near = set()
    for v in viewpoints:
        vp_near.add(int(np.argmin(np.linalg.norm(xy - v, axis=1))))
    extra = 0.0
    for i in range(len(xy)):
        base = walk_yaw[i] + sweep[i] + extra
        positions.append(xy[i])
        yaw.append(base)
        if i in vp_near and params.look_around_deg > 0:
            turn = math.radians(params.look_around_deg) * (1 if rng.random() < 0.5 else -1)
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
