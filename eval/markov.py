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
  tempered (rays of one frame are far from independent).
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

import functools
import math
from dataclasses import dataclass

import numpy as np

from aclkit.conventions import Intrinsics, PlanarPose, world_from_cam_planar
from aclkit.scene_format import SceneLayout, TraversableMap
from eval.baselines import ACTIONS, Policy, current_scene, pick, true_pose
from policy.agent.motion import FORWARD, TURN_LEFT, MotionConfig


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
    inconsistent_weight: float = 0.05  # a bump where the state says free (or the reverse) keeps this much mass
    samples: int = 6  # active: predicted states whose scans form the expectation
    support: float = 1e-4  # active: states below this fraction of the top mass are left out of the expectation

    def __post_init__(self) -> None:
        if self.yaw_bins < 4:
            raise ValueError(f"MarkovConfig.yaw_bins must be >= 4, got {self.yaw_bins}")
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
                      config: MarkovConfig) -> StateSpace:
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
    mesh = read_mesh(SceneLayout(scene_dir).scene_model / MESH_NAME)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    expected = np.empty((n_c, n_k, len(cols)), np.float32)
    for k, yaw in enumerate(yaws):
        pose = world_from_cam_planar(PlanarPose(0.0, 0.0, float(yaw)))
        dirs = rays_cam @ pose[:3, :3].T  # (R, 3)
        origins = np.c_[positions, np.full(n_c, pose[2, 3])]
        rays = np.concatenate([np.repeat(origins[:, None], len(cols), 1),
                               np.broadcast_to(dirs, (n_c, len(cols), 3))], axis=-1).astype(np.float32)
        t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        expected[:, k] = np.where(np.isfinite(t), np.minimum(t, config.max_range_m), config.max_range_m)
    expected = expected.reshape(n_c * n_k, -1)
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
    keep = (~blocked)[:, None] & (wts > 0)
    src = np.repeat(state[:, None], 4, axis=1)[keep]
    dst = (dst_cell * n_k + k_of[:, None])[keep]
    w = wts[keep]
    move = coo_matrix((w, (src, dst)), shape=(s, s)).tocsr()
    stay_blocked = identity(s, format="csr").multiply(blocked[:, None]).tocsr()
    stay_free = identity(s, format="csr").multiply(~blocked[:, None]).tocsr()
    eps = config.inconsistent_weight
    forward_free = (move + eps * stay_blocked).tocsr()
    forward_bump = (stay_blocked + eps * stay_free).tocsr()
    return StateSpace(positions, yaws, expected, small, row, cols, forward_free, forward_bump, turn(+1), turn(-1),
                      blocked)


@functools.lru_cache(maxsize=8)
def scene_state_space(scene_dir: str, intr: Intrinsics, motion: MotionConfig, config: MarkovConfig) -> StateSpace:
    """The state space of a scene, built once per process (a few seconds: one ray cast per state and pixel)."""
    from aclkit.scene_format import read_traversable_map

    return build_state_space(scene_dir, read_traversable_map(SceneLayout(scene_dir).traversable_map), intr, motion,
                             config)


# ---------------------------------------------------------------------- the filter


def scan_log_likelihood(expected: np.ndarray, scan: np.ndarray, config: MarkovConfig) -> np.ndarray:
    """(S,) tempered log-likelihood of the observed ``scan`` (R,) under each state's ``expected`` (S, R)."""
    sigma = config.sigma_m + config.sigma_per_m * expected
    z = (expected - scan[None, :]) / sigma
    gauss = np.exp(-0.5 * z * z) / (sigma * math.sqrt(2 * math.pi))
    per_ray = np.log((1 - config.outlier) * gauss + config.outlier / config.max_range_m)
    return config.temperature * per_ray.sum(axis=1)


def entropy(belief: np.ndarray) -> float:
    p = belief[belief > 0]
    return float(-(p * np.log(p)).sum())


def _posterior(prior: np.ndarray, loglik: np.ndarray) -> np.ndarray:
    lp = np.log(np.maximum(prior, 1e-300)) + loglik
    lp -= lp.max()
    post = np.exp(lp) * (prior > 0)
    total = post.sum()
    return post / total if total > 0 else prior


class MarkovLocalisation(Policy):
    """Markov localisation (random actions) or active Markov localisation (greedy expected entropy)."""

    def __init__(self, config: MarkovConfig = MarkovConfig(), name: str | None = None):
        super().__init__()
        self.config = config
        self.name = name or ("active-markov" if config.active else "markov")
        self.space: StateSpace | None = None
        self.belief: np.ndarray | None = None
        self._last_action: int | None = None
        self.uses_stop_rule = False  # the protocol runs these to the step limit

    # The depth sensor: a small frame rendered at the true pose, its centre row.
    def _scan(self, info) -> np.ndarray:
        from policy.agent.env import fast_renderer

        sp = self.space
        frame = fast_renderer(str(self._scene.root), sp.scan_intr).render(world_from_cam_planar(true_pose(info)))
        d = frame.depth[sp.scan_row, sp.scan_cols].astype(np.float64)
        return np.where(d > 0, np.minimum(d, self.config.max_range_m), self.config.max_range_m)

    def reset(self, env, obs, info):
        super().reset(env, obs, info)
        self._scene = data = current_scene(env, info)
        motion = env.config.motion
        self.space = scene_state_space(str(data.root), data.intr, motion, self.config)
        prior = np.full(self.space.n_states, 1.0 / self.space.n_states)
        self.belief = _posterior(prior, scan_log_likelihood(self.space.expected, self._scan(info), self.config))
        self._last_action = None

    def _predict(self, belief: np.ndarray, action: int, bumped: bool) -> np.ndarray:
        sp = self.space
        if action == FORWARD:
            m = sp.forward_bump if bumped else sp.forward_free
        else:
            m = sp.turn_left if action == TURN_LEFT else sp.turn_right
        out = m.T @ belief
        total = out.sum()
        if total <= 0:  # nothing consistent: keep the motion without the bump evidence
            out = (sp.forward_free + sp.forward_bump).T @ belief
            total = out.sum()
        return out / total

    def observe(self, obs, info):
        assert self._last_action is not None and self.belief is not None
        prior = self._predict(self.belief, self._last_action, bool(info["collided"]))
        self.belief = _posterior(prior, scan_log_likelihood(self.space.expected, self._scan(info), self.config))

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
            post[keep] = _posterior(prior[keep], scan_log_likelihood(sp.expected[keep], sp.expected[s], cfg))
            h += wgt * entropy(post)
        return h
