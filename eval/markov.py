"""Markov localisation and active Markov localisation on a discrete (x, y, yaw) belief.

The classic baselines the paper compares at the coarse 20 cm / 90 deg scale
(Fox et al. 1998, passive with random actions; Fox et al. 1998 "active",
greedy expected-entropy reduction). They do not use the relocaliser at all:

* **States**: the cells of a ``cell_m`` (20 cm) grid over the traversable map
  that hold a free map cell (represented by the free map cell nearest the
  cell centre) x ``yaw_bins`` headings. The paper's ANL used 90 deg cells with
  90 deg turns; our agent turns by 30 deg, so the heading bins must divide
  the turn (24 bins of 15 deg by default: a turn is two bins, and a depth scan
  15 deg off is still recognisable). Accuracy is judged at 20 cm / 90 deg
  like the paper's coarse table (and at 5 cm / 5 deg for completeness).
* **Observation**: a horizontal depth scan, ``scan_width`` pixels of the
  image row through the principal point, rendered at the true pose (the
  agent's depth sensor). Its likelihood under a state compares it with the
  scan ray-cast from that state into the *scene model* (``model/mesh.ply``,
  what the agent knows of the scene): per ray a Gaussian (sigma grows with
  range) mixed with a uniform outlier term, the log-likelihoods summed and
  tempered (rays of one frame are far from independent). The scene model
  has holes where the basis stream never looked (about 10 % of the scan's
  rays at random poses of acl-synthetic-val-00); a ray that meets no model
  surface is scored by ``MarkovConfig.unknown`` (``UnknownRays``): by
  default, the surface lies somewhere beyond the point where the ray leaves
  the traversable map, at a distance distributed as it is over the rays the
  model does know. Chosen on the val split (docs/markov.md).
* **Motion**: turns shift the heading by the turn's bins with the execution
  noise spread over neighbouring bins; a forward step moves each state's
  mass 20 cm along its heading (bilinear over the target cells). The bump
  signal (``info["collided"]``) conditions it: after a bump, states whose
  step would be blocked keep their mass in place and the rest are
  down-weighted, and the other way round after a free step.
* **Actions**: random (``active=False``), or the action with the smallest
  expected entropy of the belief after it (``active=True``), the expectation
  over the ``samples`` most likely predicted states and the scans they would
  see.
* **Stop**: these methods know nothing of the relocaliser's camera
  uncertainty; like the paper (100 steps in its table) they run to the step
  limit, and the answer is the state of highest belief.
"""

from __future__ import annotations

import enum
import functools
import math
from dataclasses import dataclass

import numpy as np

from aclkit.conventions import Intrinsics, PlanarPose, world_from_cam_planar
from aclkit.recipe import coerce_option
from aclkit.scene_format import SceneLayout, TraversableMap
from eval.baselines import ACTIONS, Policy, current_scene, pick, true_pose
from policy.agent.motion import FORWARD, TURN_LEFT, MotionConfig


class UnknownRays(enum.StrEnum):
    """How a ray that leaves the scene model through a hole (the ray-cast meets nothing) scores a reading."""

    MAX_RANGE = "max-range"  # the no-hit reads as max_range_m: a wall seen through the hole is an outlier
    UNIFORM = "uniform"  # any reading is equally likely over the sensor's range (unexplored space)
    IGNORE = "ignore"  # log-likelihood 0, about what a matching ray scores: the hole counts neither way
    FREE_SPACE = "free-space"  # the surface lies beyond where the ray leaves the traversable map (_free_space)


class BumpModel(enum.StrEnum):
    """P(bump | state) of a forward step."""

    REPRESENTATIVE = "representative"  # the state's representative point decides, yes or no
    SAMPLED = "sampled"  # the share of steps that collide, drawn over the poses of the state's cell and bin


@dataclass(frozen=True)
class MarkovConfig:
    """Discretisation, sensor model and action choice. Metres, degrees."""

    active: bool = False
    cell_m: float = 0.20
    yaw_bins: int = 24
    scan_width: int = 32  # depth samples across the image's centre row
    sigma_m: float = 0.15  # per-ray depth noise at 0 m ...
    sigma_per_m: float = 0.05  # ... growing by this per metre of range
    outlier: float = 0.2  # weight of the uniform term (clutter, the model's holes)
    max_range_m: float = 8.0  # no hit / no depth reads as this
    temperature: float = 0.25  # exponent of the scan likelihood (correlated rays)
    unknown: UnknownRays = UnknownRays.FREE_SPACE  # rays through holes in the scene model (val: docs/markov.md)
    bump_model: BumpModel = BumpModel.REPRESENTATIVE  # P(bump | state)
    bump_samples: int = 24  # BumpModel.SAMPLED: steps drawn per state
    inconsistent_weight: float = 0.05  # a bump where the state says free (or the reverse) keeps this much mass
    samples: int = 6  # active: predicted states whose scans form the expectation
    support: float = 1e-4  # active: states below this fraction of the top mass are left out of the expectation

    def __post_init__(self) -> None:
        if self.yaw_bins < 4:
            raise ValueError(f"MarkovConfig.yaw_bins must be >= 4, got {self.yaw_bins}")
        # YAML and the command line give strings: stored as the enums (a typo is an error here, not a silent default)
        coerce_option(self, "unknown", UnknownRays)
        coerce_option(self, "bump_model", BumpModel)
        if self.bump_samples < 1:
            raise ValueError(f"MarkovConfig.bump_samples must be >= 1, got {self.bump_samples}")
        if not self.cell_m > 0 or self.scan_width < 2 or self.samples < 1:
            raise ValueError("MarkovConfig: cell_m must be positive, scan_width >= 2, samples >= 1")


# ------------------------------------------------------------------ the state space


@dataclass
class StateSpace:
    """States, their expected scans and the motion model of one scene."""

    positions: np.ndarray  # (C, 2) world x, y of the cells' representative points
    yaws: np.ndarray  # (K,) radians
    expected: np.ndarray  # (C * K, R) float32 expected depth scans, state index = c * K + k
    scan_intr: Intrinsics  # the small frame the scans are read from
    scan_row: int
    scan_cols: np.ndarray  # (R,) pixel columns of the scan
    forward_free: object  # scipy.sparse (S, S): transition of a forward step without a bump
    forward_bump: object  # with a bump
    turn_left: object
    turn_right: object
    blocked: np.ndarray  # (S,) bool: a forward step from the state is blocked
    known: np.ndarray | None = None  # (S, R) bool: the ray hits the map (False: a hole in the scene model)
    free_depth: np.ndarray | None = None  # (S, R) float32 depth at which the ray leaves the traversable map
    beyond_free: tuple[np.ndarray, np.ndarray] | None = None  # bin edges, log density of (surface - free_depth)

    @property
    def n_states(self) -> int:
        return len(self.expected)

    def pose(self, state: int) -> PlanarPose:
        c, k = divmod(int(state), len(self.yaws))
        return PlanarPose(float(self.positions[c, 0]), float(self.positions[c, 1]), float(self.yaws[k]))


def state_cells(tmap: TraversableMap, cell_m: float) -> np.ndarray:
    """(C, 2) representative points: per ``cell_m`` cell holding free map cells, the free cell nearest its centre."""
    rows, cols = np.nonzero(tmap.free)
    xy = tmap.cell_to_world(np.stack([rows, cols], 1))
    ox, oy = tmap.origin
    ij = np.floor((xy - [ox, oy]) / cell_m).astype(np.int64)
    centre = (ij + 0.5) * cell_m + [ox, oy]
    d2 = ((xy - centre) ** 2).sum(1)
    key = ij[:, 0] * 1_000_003 + ij[:, 1]
    order = np.lexsort((d2, key))  # by cell, nearest first
    first = np.r_[True, key[order][1:] != key[order][:-1]]
    return xy[order[first]]


def _yaw_kernel(turn_bins: float, sigma_bins: float, clip_bins: float) -> dict[int, float]:
    """Bin offsets and probabilities of a turn of ``turn_bins`` bins with Gaussian noise."""

    def cdf(x: float) -> float:
        return 0.5 * (1.0 + math.erf(x / math.sqrt(2.0)))

    lo, hi = math.floor(turn_bins - clip_bins - 1), math.ceil(turn_bins + clip_bins + 1)
    out = {}
    for j in range(lo, hi + 1):
        if sigma_bins > 0:
            a, b = (j - 0.5 - turn_bins) / sigma_bins, (j + 0.5 - turn_bins) / sigma_bins
            c = clip_bins / sigma_bins if clip_bins > 0 else math.inf
            p = cdf(min(max(b, -c), c)) - cdf(min(max(a, -c), c))
        else:
            p = 1.0 if j - 0.5 <= turn_bins < j + 0.5 else 0.0
        if p > 1e-6:
            out[j] = p
    total = sum(out.values())
    return {j: p / total for j, p in out.items()}


def build_state_space(scene_dir: str, tmap: TraversableMap, intr: Intrinsics, motion: MotionConfig,
                      config: MarkovConfig, mesh_path: str | None = None) -> StateSpace:
    """The states of a scene, their expected scans ray-cast into ``mesh_path`` (default: the scene model, what
    the agent knows; ``eval.markov_diagnosis`` passes the world mesh for its oracle-map ablation) and the motion."""
    import open3d as o3d
    from scipy.sparse import coo_matrix, identity

    from policy.agent.env import hit_intrinsics
    from policy.scene.model import MESH_NAME, read_mesh

    positions = state_cells(tmap, config.cell_m)
    n_c, n_k = len(positions), config.yaw_bins
    yaws = 2 * math.pi * np.arange(n_k) / n_k
    # The scan: the row through the principal point of a frame scan_width pixels wide.
    small = hit_intrinsics(intr, config.scan_width)
    row = int(min(small.height - 1, max(0, math.floor(small.cy))))
    cols = np.arange(small.width)
    rays_cam = small.pixel_rays()[row, cols]  # (R, 3), z = 1: ray-cast t is planar depth
    # Expected scans from every state, ray-cast into the scene model.
    mesh = read_mesh(mesh_path or SceneLayout(scene_dir).scene_model / MESH_NAME)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    expected = np.empty((n_c, n_k, len(cols)), np.float32)
    known = np.empty((n_c, n_k, len(cols)), bool)
    for k, yaw in enumerate(yaws):
        pose = world_from_cam_planar(PlanarPose(0.0, 0.0, float(yaw)))
        dirs = rays_cam @ pose[:3, :3].T  # (R, 3)
        origins = np.c_[positions, np.full(n_c, pose[2, 3])]
        rays = np.concatenate([np.repeat(origins[:, None], len(cols), 1),
                               np.broadcast_to(dirs, (n_c, len(cols), 3))], axis=-1).astype(np.float32)
        t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        known[:, k] = np.isfinite(t)
        expected[:, k] = np.where(known[:, k], np.minimum(t, config.max_range_m), config.max_range_m)
    expected = expected.reshape(n_c * n_k, -1)
    known = known.reshape(n_c * n_k, -1)
    free_depth, beyond = _free_space(tmap, positions, yaws, rays_cam, expected, known, config)
    s = n_c * n_k
    # Turns.
    bin_deg = 360.0 / n_k
    kern = _yaw_kernel(motion.turn_deg / bin_deg, motion.sigma_yaw_deg / bin_deg,
                       motion.clip_sigmas * motion.sigma_yaw_deg / bin_deg if motion.clip_sigmas > 0 else 0.0)
    state = np.arange(s)
    c_of, k_of = state // n_k, state % n_k

    def turn(sign: int):
        src, dst, w = [], [], []
        for j, p in kern.items():
            src.append(state)
            dst.append(c_of * n_k + (k_of + sign * j) % n_k)
            w.append(np.full(s, p))
        return coo_matrix((np.concatenate(w), (np.concatenate(src), np.concatenate(dst))), shape=(s, s)).tocsr()

    # Forward: bilinear over the cells around the target (cells indexed on the cell_m grid), vectorised
    # over states. Blocked: the straight segment leaves the free map (policy.agent.motion.path_is_free's test).
    ox, oy = tmap.origin
    cell_ij = np.floor((positions - [ox, oy]) / config.cell_m).astype(np.int64)
    lookup = {(int(i), int(j)): n for n, (i, j) in enumerate(cell_ij)}
    start_xy = positions[c_of]
    heading = np.stack([-np.sin(yaws[k_of]), np.cos(yaws[k_of])], axis=1)
    target = start_xy + motion.forward_m * heading
    step = motion.collision_step_m or tmap.resolution
    n_samp = max(1, int(math.ceil(motion.forward_m / step)))
    t = np.linspace(0.0, 1.0, n_samp + 1)
    seg = start_xy[:, None, :] + t[None, :, None] * (target - start_xy)[:, None, :]
    blocked = ~tmap.is_free(seg.reshape(-1, 2)).reshape(s, n_samp + 1).all(axis=1)
    u = (target[:, 0] - ox) / config.cell_m - 0.5
    v = (target[:, 1] - oy) / config.cell_m - 0.5
    i0, j0 = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    fu, fv = u - i0, v - j0
    corners = [(0, 0, (1 - fu) * (1 - fv)), (1, 0, fu * (1 - fv)), (0, 1, (1 - fu) * fv), (1, 1, fu * fv)]
    dst_cell = np.full((s, 4), -1, np.int64)
    wts = np.zeros((s, 4))
    for q, (di, dj, ww) in enumerate(corners):
        dst_cell[:, q] = [lookup.get((int(a), int(b)), -1) for a, b in zip(i0 + di, j0 + dj)]
        wts[:, q] = np.where(dst_cell[:, q] >= 0, ww, 0.0)
    # No corner cell is a state (rare, at the map's edge): the target's own cell, which holds its free point.
    own = np.array([lookup.get((int(a), int(b)), -1) for a, b in zip(np.floor(u + 0.5), np.floor(v + 0.5))])
    empty = wts.sum(axis=1) <= 0
    dst_cell[empty, 0] = np.where(own[empty] >= 0, own[empty], c_of[empty])
    wts[empty, 0] = 1.0
    wts /= wts.sum(axis=1, keepdims=True)
    eps = config.inconsistent_weight
    if config.bump_model is BumpModel.REPRESENTATIVE:
        keep = (~blocked)[:, None] & (wts > 0)
        src = np.repeat(state[:, None], 4, axis=1)[keep]
        dst = (dst_cell * n_k + k_of[:, None])[keep]
        move = coo_matrix((wts[keep], (src, dst)), shape=(s, s)).tocsr()
        stay_blocked = identity(s, format="csr").multiply(blocked[:, None]).tocsr()
        stay_free = identity(s, format="csr").multiply(~blocked[:, None]).tocsr()
        forward_free = (move + eps * stay_blocked).tocsr()
        forward_bump = (stay_blocked + eps * stay_free).tocsr()
    else:  # BumpModel.SAMPLED
        p_block = eps + (1 - 2 * eps) * _bump_probability(tmap, positions, yaws, motion, config)
        keep = wts > 0
        src = np.repeat(state[:, None], 4, axis=1)[keep]
        dst = (dst_cell * n_k + k_of[:, None])[keep]
        move = coo_matrix((wts[keep], (src, dst)), shape=(s, s)).tocsr()
        forward_free = move.multiply((1 - p_block)[:, None]).tocsr()
        forward_bump = identity(s, format="csr").multiply(p_block[:, None]).tocsr()
        blocked = p_block > 0.5
    return StateSpace(positions, yaws, expected, small, row, cols, forward_free, forward_bump, turn(+1), turn(-1),
                      blocked, known, free_depth, beyond)


def _free_space(tmap: TraversableMap, positions: np.ndarray, yaws: np.ndarray, rays_cam: np.ndarray,
                expected: np.ndarray, known: np.ndarray, config: MarkovConfig):
    """Where each state's ray leaves the traversable map, and how far beyond that the scene model's surfaces lie.

    The traversable map covers the whole scene, the scene model only what the basis stream saw. A ray through a
    hole in the model still crosses free floor up to the map's boundary, and the surface it meets lies beyond
    that: (S, R) ``free_depth`` (depth units, as ``expected``; sphere-traced on the map's distance field) and the
    density of (surface depth - free depth) over the rays the model does know, as (bin edges, log density),
    smoothed by the sensor's noise. Both come from what the agent knows (map and model), never the world.
    """
    from scipy.ndimage import distance_transform_edt, gaussian_filter1d

    n_c, n_k, n_r = len(positions), len(yaws), len(rays_cam)
    clearance = distance_transform_edt(tmap.free) * tmap.resolution
    h, w = tmap.free.shape
    free_depth = np.empty((n_c, n_k, n_r), np.float32)
    for k, yaw in enumerate(yaws):
        dirs = (rays_cam @ world_from_cam_planar(PlanarPose(0.0, 0.0, float(yaw)))[:3, :3].T)[:, :2]  # (R, 2)
        per_depth = np.linalg.norm(dirs, axis=1)  # planar range per unit of depth
        unit = dirs / per_depth[:, None]
        o = np.repeat(positions[:, None, :], n_r, 1).reshape(-1, 2)
        u = np.broadcast_to(unit, (n_c, n_r, 2)).reshape(-1, 2)
        t = np.zeros(len(o))
        live = np.ones(len(o), bool)
        for _ in range(256):  # sphere tracing: step by the clearance until within a cell of the boundary
            if not live.any():
                break
            rc = tmap.world_to_cell(o[live] + t[live, None] * u[live])
            inside = (rc[:, 0] >= 0) & (rc[:, 0] < h) & (rc[:, 1] >= 0) & (rc[:, 1] < w)
            d = np.zeros(len(rc))
            d[inside] = clearance[rc[inside, 0], rc[inside, 1]]
            idx = np.flatnonzero(live)
            done = (d <= tmap.resolution) | (t[idx] >= config.max_range_m)
            t[idx[~done]] += np.maximum(d[~done] - 0.5 * tmap.resolution, 0.5 * tmap.resolution)
            live[idx[done]] = False
        r = np.minimum(t, config.max_range_m).reshape(n_c, n_r)
        free_depth[:, k] = r / per_depth[None, :]
    free_depth = free_depth.reshape(n_c * n_k, n_r)
    edges = np.arange(-1.0, config.max_range_m + 0.05, 0.05)
    gap = (expected - free_depth)[known]
    hist = np.histogram(gap, edges)[0].astype(float) if gap.size else np.ones(len(edges) - 1)
    hist = gaussian_filter1d(hist, config.sigma_m / 0.05, mode="constant")
    density = hist / max(hist.sum(), 1e-12) / 0.05
    return free_depth, (edges, np.log(np.maximum(density, 1e-4)))


def _bump_probability(tmap: TraversableMap, positions: np.ndarray, yaws: np.ndarray, motion: MotionConfig,
                      config: MarkovConfig) -> np.ndarray:
    """(S,) probability that a forward step from a state collides (``policy.agent.motion.execute``'s test).

    A state stands for every pose in its cell and heading bin: a step is drawn ``bump_samples`` times from a
    free map cell of the cell (jittered within it), a heading uniform in the bin and the action's position
    noise, with a fixed seed (the state space is deterministic). Deciding from the representative point
    alone (``BumpModel.REPRESENTATIVE``) gets the bump wrong on 11 % of the forward steps on acl-synthetic-val-00, each
    costing the truth a factor ``inconsistent_weight`` (docs/markov.md).
    """
    rng = np.random.default_rng(0)
    n_c, n_k, n = len(positions), len(yaws), config.bump_samples
    rows, cols = np.nonzero(tmap.free)
    xy = tmap.cell_to_world(np.stack([rows, cols], 1))
    ox, oy = tmap.origin
    ij = np.floor((xy - [ox, oy]) / config.cell_m).astype(np.int64)
    cell_ij = np.floor((positions - [ox, oy]) / config.cell_m).astype(np.int64)
    lookup = {(int(i), int(j)): c for c, (i, j) in enumerate(cell_ij)}
    owner = np.array([lookup.get((int(i), int(j)), -1) for i, j in ij])
    order = np.argsort(owner, kind="stable")
    owner, xy = owner[order], xy[order]
    first = np.searchsorted(owner, np.arange(n_c))
    count = np.searchsorted(owner, np.arange(n_c), side="right") - first
    count = np.maximum(count, 1)  # every state cell holds its representative free cell
    step = motion.collision_step_m or tmap.resolution
    longest = motion.forward_m + 2 * (motion.clip_sigmas or 3.0) * motion.sigma_position_m
    t = np.linspace(0.0, 1.0, max(1, int(math.ceil(longest / step))) + 1)
    out = np.empty((n_c, n_k))
    for k in range(n_k):  # one heading bin at a time: bounded memory on large scenes
        pick = first[:, None] + (rng.random((n_c, n)) * count[:, None]).astype(np.int64)
        start = xy[np.minimum(pick, len(xy) - 1)] + (rng.random((n_c, n, 2)) - 0.5) * tmap.resolution
        yaw = yaws[k] + (rng.random((n_c, n)) - 0.5) * (2 * math.pi / n_k)
        noise = rng.normal(0.0, 1.0, (n_c, n, 2))
        if motion.clip_sigmas > 0:
            noise = np.clip(noise, -motion.clip_sigmas, motion.clip_sigmas)
        target = start + motion.forward_m * np.stack([-np.sin(yaw), np.cos(yaw)], -1) + noise * motion.sigma_position_m
        seg = start[..., None, :] + t[:, None] * (target - start)[..., None, :]
        free = tmap.is_free(seg.reshape(-1, 2)).reshape(n_c, n, len(t)).all(axis=-1)
        out[:, k] = 1.0 - free.mean(axis=-1)
    return out.reshape(-1)


@functools.lru_cache(maxsize=8)
def scene_state_space(scene_dir: str, intr: Intrinsics, motion: MotionConfig, config: MarkovConfig) -> StateSpace:
    """The state space of a scene, built once per process (a few seconds: one ray cast per state and pixel)."""
    from aclkit.scene_format import read_traversable_map

    return build_state_space(scene_dir, read_traversable_map(SceneLayout(scene_dir).traversable_map), intr, motion,
                             config)


# ---------------------------------------------------------------------- the filter


def scan_log_likelihood(expected: np.ndarray, scan: np.ndarray, config: MarkovConfig,
                        known: np.ndarray | None = None, use: np.ndarray | None = None,
                        free_depth: np.ndarray | None = None,
                        beyond_free: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """(S,) tempered log-likelihood of the observed ``scan`` (R,) under each state's ``expected`` (S, R).

    ``known`` (S, R): where the state's ray hits the map; elsewhere (a hole in the scene model) the ray's
    likelihood follows ``config.unknown`` (``UnknownRays.FREE_SPACE`` needs ``free_depth`` (S, R) and
    ``beyond_free`` from ``_free_space``). ``use`` (R,): only these rays count (the others are unpredictable).
    """
    sigma = config.sigma_m + config.sigma_per_m * expected
    z = (expected - scan[None, :]) / sigma
    gauss = np.exp(-0.5 * z * z) / (sigma * math.sqrt(2 * math.pi))
    per_ray = np.log((1 - config.outlier) * gauss + config.outlier / config.max_range_m)
    holes = known is not None and not known.all()
    if holes and config.unknown is UnknownRays.FREE_SPACE:
        if free_depth is None or beyond_free is None:
            raise ValueError("UnknownRays.FREE_SPACE needs the state space's free_depth and beyond_free")
        edges, log_density = beyond_free
        rows, cols = np.nonzero(~known)
        g = scan[cols] - free_depth[rows, cols]
        b = np.clip(np.searchsorted(edges, g) - 1, 0, len(log_density) - 1)
        inside = (g >= edges[0]) & (g < edges[-1])
        dens = np.where(inside, np.exp(log_density[b]), 0.0)
        per_ray = per_ray.copy()
        per_ray[rows, cols] = np.log((1 - config.outlier) * dens + config.outlier / config.max_range_m)
    elif holes and config.unknown is UnknownRays.UNIFORM:
        per_ray = np.where(known, per_ray, -math.log(config.max_range_m))
    elif holes and config.unknown is UnknownRays.IGNORE:
        per_ray = np.where(known, per_ray, 0.0)
    if use is not None:
        per_ray = per_ray[:, use]
    return config.temperature * per_ray.sum(axis=1)


def entropy(belief: np.ndarray) -> float:
    p = belief[belief > 0]
    return float(-(p * np.log(p)).sum())


def posterior(prior: np.ndarray, loglik: np.ndarray) -> np.ndarray:
    """Bayes' rule on the states: ``prior`` (S,) times exp(``loglik``) (S,), normalised (the prior if nothing is left)."""
    lp = np.log(np.maximum(prior, 1e-300)) + loglik
    lp -= lp.max()
    post = np.exp(lp) * (prior > 0)
    total = post.sum()
    return post / total if total > 0 else prior


# The filter's steps as functions of the state space, shared by the methods here and the learned policy acting on
# the same belief (eval.anl).


def render_scan(scene_root: str, space: StateSpace, pose: PlanarPose, config: MarkovConfig) -> np.ndarray:
    """The depth scan (R,) the sensor reads at the true ``pose``: a small frame rendered by the scene's fast
    renderer, its row through the principal point; no depth (or beyond ``max_range_m``) reads as the maximum."""
    from policy.agent.env import fast_renderer

    frame = fast_renderer(str(scene_root), space.scan_intr).render(world_from_cam_planar(pose))
    d = frame.depth[space.scan_row, space.scan_cols].astype(np.float64)
    return np.where(d > 0, np.minimum(d, config.max_range_m), config.max_range_m)


def state_log_likelihood(space: StateSpace, scan: np.ndarray, config: MarkovConfig) -> np.ndarray:
    """(S,) tempered log-likelihood of ``scan`` under every state of ``space`` (``scan_log_likelihood``)."""
    return scan_log_likelihood(space.expected, scan, config, space.known, None, space.free_depth, space.beyond_free)


def predict_belief(space: StateSpace, belief: np.ndarray, action: int, bumped: bool) -> np.ndarray:
    """The belief (S,) after ``action``, before its scan: the motion model, conditioned on the bump signal."""
    if action == FORWARD:
        m = space.forward_bump if bumped else space.forward_free
    else:
        m = space.turn_left if action == TURN_LEFT else space.turn_right
    out = m.T @ belief
    total = out.sum()
    if total <= 0:  # nothing consistent: keep the motion without the bump evidence
        out = (space.forward_free + space.forward_bump).T @ belief
        total = out.sum()
    return out / total


class MarkovLocalisation(Policy):
    """Markov localisation (random actions) or active Markov localisation (greedy expected entropy)."""

    def __init__(self, config: MarkovConfig = MarkovConfig(), name: str | None = None):
        super().__init__()
        self.config = config
        self.name = name or ("active-markov" if config.active else "markov")
        self.space: StateSpace | None = None
        self.belief: np.ndarray | None = None
        self.loglik: np.ndarray | None = None  # of the last scan, per state
        self.scan: np.ndarray | None = None  # the last scan (R,)
        self._last_action: int | None = None
        self.uses_stop_rule = False  # the protocol runs these to the step limit

    # The depth sensor: a small frame rendered at the true pose, its centre row.
    def _scan(self, info) -> np.ndarray:
        return render_scan(str(self._scene.root), self.space, true_pose(info), self.config)

    def _state_space(self, data, motion: MotionConfig) -> StateSpace:
        return scene_state_space(str(data.root), data.intr, motion, self.config)

    def _initial_prior(self, info) -> np.ndarray:
        """Uniform: the start pose is unknown (``eval.markov_diagnosis`` starts it at the truth to test tracking)."""
        return np.full(self.space.n_states, 1.0 / self.space.n_states)

    def reset(self, env, obs, info):
        super().reset(env, obs, info)
        self._scene = data = current_scene(env, info)
        self.space = self._state_space(data, env.config.motion)
        self.scan = self._scan(info)
        self.loglik = self._loglik(self.scan)
        self.belief = posterior(self._initial_prior(info), self.loglik)
        self._last_action = None

    def _loglik(self, scan: np.ndarray) -> np.ndarray:
        return state_log_likelihood(self.space, scan, self.config)

    def _predict(self, belief: np.ndarray, action: int, bumped: bool) -> np.ndarray:
        return predict_belief(self.space, belief, action, bumped)

    def observe(self, obs, info):
        assert self._last_action is not None and self.belief is not None
        prior = self._predict(self.belief, self._last_action, bool(info["collided"]))
        self.scan = self._scan(info)
        self.loglik = self._loglik(self.scan)
        self.belief = posterior(prior, self.loglik)

    def estimate(self, info):
        return world_from_cam_planar(self.space.pose(int(np.argmax(self.belief))))

    def act(self, obs, info):
        if not self.config.active:
            action = int(self.rng.integers(len(ACTIONS)))
        else:
            action = ACTIONS[pick([self._expected_entropy(a) for a in ACTIONS], self.rng)]
        self._last_action = action
        return action

    def _expected_entropy(self, action: int) -> float:
        """E over the most likely predicted states of the entropy after seeing what they would see."""
        sp, cfg = self.space, self.config
        free_pred = self._predict(self.belief, action, False)
        bump_pred = self._predict(self.belief, action, True) if action == FORWARD else free_pred
        top = np.argsort(-free_pred)[:cfg.samples]
        weights = free_pred[top]
        if weights.sum() <= 0:
            return entropy(free_pred)
        weights = weights / weights.sum()
        h = 0.0
        for s, wgt in zip(top, weights):
            bumped = action == FORWARD and bool(sp.blocked[s])
            prior = bump_pred if bumped else free_pred
            keep = prior >= cfg.support * prior.max()
            post = np.zeros_like(prior)
            known = None if sp.known is None else sp.known[keep]
            free = None if sp.free_depth is None else sp.free_depth[keep]
            use = None if sp.known is None or cfg.unknown is UnknownRays.MAX_RANGE else sp.known[s]
            post[keep] = posterior(prior[keep], scan_log_likelihood(sp.expected[keep], sp.expected[s], cfg, known,
                                                                     use, free, sp.beyond_free))
            h += wgt * entropy(post)
        return h
