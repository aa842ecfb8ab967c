"""The shortest action sequence to a correct stop, searched with the true pose over a scene's pose lattice.

Privileged: the search is *given* what no policy has -- the true pose and the
scene's pose lattice, i.e. where the cached perception gives which estimate
and where the stop rule fires. Two users, neither of them a method: the
oracle ceiling of the evaluation (``eval.oracle``: what fraction of the test
starts any policy could solve) and the imitation teacher of training
(``policy.agent.teacher``: the next action of this plan from the agent's
current true pose, a label the student learns from its own observation). It
lives here, below both, so that both use this one search (``eval`` may
import ``policy``, never the reverse).

The search is a breadth-first search over the poses the actions reach from
the start with **nominal, noise-free motion** (the motion model's mean). A
forward step is blocked exactly as the environment blocks it
(``policy.agent.motion.path_is_free`` along the step, the agent stays put),
turns never collide. Poses closer than ``key_m`` in x and y with the same
heading count as one (the first one reached is kept and its exact pose is
the one expanded), which keeps the search finite; the lattice answers in
25 cm cells, so a 2.5 cm key loses practically nothing. A pose where the stop
rule fires on a *wrong* estimate ends the episode there (the environment
terminates it), so the search never passes through one. Perception at a pose
is the cached mode's (``policy.agent.env.perceive_cached``: the nearest
lattice node and heading, its first finite hypothesis with its error carried
to the pose, the stop rule's verdict from the lattice), computed for whole
search levels at once (``LatticeVerdicts``; ``tests/test_oracle.py`` checks it
against the environment pose for pose). Children are generated in the order
forward, left, right, so among equally short plans the one found first is
always the same (the teacher's labels are deterministic). Only per-frame stop
rules are planned ("paper", "checked", "ambiguity"); "ambiguity-motion"
judges pairs of frames.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from aclkit.conventions import PlanarPose, world_from_cam_planar
from policy.agent.env import FRAME_RULES, EnvConfig, lattice_pose, lattice_stop, scene_lattice
from policy.agent.motion import FORWARD, TURN_LEFT, TURN_RIGHT

_CHUNK = 2 ** 22  # node x pose distances computed at once in the nearest-node search
# Squared distances (m^2) closer than this count as a tie between two lattice nodes: those poses take the
# environment's own argmin (rounding in the k-d tree cannot flip an order wider than this).
_TIE_M2 = 1e-9
_SMALL = 2 ** 16  # below this many pose x node distances, no tree
# A search state's key packs (x key, y key, heading key) into one int64: 20 + 20 + 23 bits.
_KEY_OFFSET = 1 << 19


@dataclass(frozen=True)
class OracleConfig:
    """The search's settings. Metres."""

    key_m: float = 0.025  # poses closer than this in x and y with the same heading are one search state
    max_states: int = 2_000_000  # a search that visits more gives up (reported as not reached)
    verify: bool = True  # replay every plan in the noise-free environment and count what the replay gives

    def __post_init__(self) -> None:
        if not self.key_m > 0 or self.max_states < 1:
            raise ValueError("OracleConfig: key_m must be positive and max_states >= 1")


@dataclass
class OraclePlan:
    """The oracle's answer for one start."""

    start: PlanarPose
    reached: bool  # a correct stop within the step limit
    actions: list[int] = field(default_factory=list)  # the shortest sequence (empty: the start itself stops)
    states: int = 0  # search states visited
    ended_by: str = ""  # "correct-stop", "wrong-stop-at-start", "no-path" (within the limit), "state-limit"
    replay_agrees: bool | None = None  # the noise-free environment's replay reached the same (None: not replayed)

    @property
    def steps(self) -> int | None:
        return len(self.actions) if self.reached else None


# ------------------------------------------------------------------ perception


class LatticeVerdicts:
    """The cached perception's verdict at many true poses at once: does the stop rule fire, and is the estimate
    correct (``perceive_cached`` and ``ActiveLocalizationEnv._info``, vectorised)."""

    def __init__(self, scene_dir: str | Path, config: EnvConfig):
        if FRAME_RULES[config.stop_rule] != config.stop_rule:
            raise ValueError(f"the oracle plans per-frame stop rules only, not {config.stop_rule!r}")
        root = str(Path(scene_dir).resolve())
        self.config = config
        self.lattice = lat = scene_lattice(root)
        n, k = lat.n_nodes, lat.n_headings
        # The estimate is the first finite hypothesis of the frame (perceive_cached drops non-finite ones).
        finite = np.all(np.isfinite(lat.hypotheses.reshape(n, k, lat.hypotheses.shape[2], 16)), axis=-1)
        finite &= np.arange(lat.hypotheses.shape[2])[None, None] < lat.n_hypotheses[..., None]
        self.has = finite.any(axis=-1)
        first = np.argmax(finite, axis=-1)
        # E = H T_lattice^-1: the estimate at a true pose T is E T (the lattice's error carried to T).
        self.carry = np.full((n, k, 4, 4), np.nan)
        self.stop = np.zeros((n, k), bool)
        for i, j in zip(*np.nonzero(self.has)):
            h = np.asarray(lat.hypotheses[i, j, first[i, j]], np.float64)
            self.carry[i, j] = h @ np.linalg.inv(lattice_pose(lat, int(i), int(j)))
            self.stop[i, j] = lattice_stop(lat, int(i), int(j), config)
        r = self.carry[..., :3, :3]
        cos = (np.trace(r, axis1=-2, axis2=-1) - 1.0) / 2.0
        self.rot_err_deg = np.degrees(np.arccos(np.clip(np.nan_to_num(cos, nan=-1.0), -1.0, 1.0)))
        self._tree = None  # built on the first query

    def nearest(self, x: np.ndarray, y: np.ndarray, yaw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(node, heading) indices as ``PoseLattice.nearest`` gives them, for arrays of poses.

        The node comes from a k-d tree (a search level holds up to ~10^5 poses, the lattice ~10^3 nodes); where
        the two nearest nodes are within ``_TIE_M2`` of a tie, from ``PoseLattice.nearest``'s own formula
        (``argmin``: the first of equal distances), so the answer is exactly the environment's.
        """
        pos = self.lattice.positions
        if len(x) * len(pos) <= _SMALL:  # a small level: the distances at once cost less than the tree
            d2 = (pos[None, :, 0] - x[:, None]) ** 2 + (pos[None, :, 1] - y[:, None]) ** 2
            nodes = np.argmin(d2, axis=1)
        else:
            if self._tree is None:
                from scipy.spatial import cKDTree

                self._tree = cKDTree(pos)
            d, nodes = self._tree.query(np.stack([x, y], axis=1), k=2)
            nodes = nodes[:, 0].astype(np.int64)
            tie = np.nonzero(d[:, 1] ** 2 - d[:, 0] ** 2 <= _TIE_M2)[0]
            step = max(1, _CHUNK // max(1, len(pos)))
            for a in range(0, len(tie), step):
                t = tie[a:a + step]
                d2 = (pos[None, :, 0] - x[t, None]) ** 2 + (pos[None, :, 1] - y[t, None]) ** 2
                nodes[t] = np.argmin(d2, axis=1)
        k = self.lattice.n_headings
        headings = np.round(_wrap(yaw) / (2.0 * math.pi / k)).astype(np.int64) % k
        return nodes, headings

    def verdicts(self, x: np.ndarray, y: np.ndarray, yaw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(stops, correct): the stop rule fires (the env's ``confident``), the estimate is within success_cm /
        success_deg of the true pose (its ``success``); both (M,) bool."""
        node, heading = self.nearest(x, y, yaw)
        stops = self.has[node, heading] & self.stop[node, heading]
        c = self.config
        e = self.carry[node, heading]  # (M, 4, 4)
        truth = _world_from_cam(x, y, yaw)
        est_t = np.einsum("mij,mj->mi", e[:, :3, :3], truth[:, :3, 3]) + e[:, :3, 3]
        cm = 100.0 * np.linalg.norm(est_t - truth[:, :3, 3], axis=1)
        deg = self.rot_err_deg[node, heading]
        correct = self.has[node, heading] & (np.nan_to_num(deg, nan=np.inf) < c.success_deg) & \
            (np.nan_to_num(cm, nan=np.inf) < c.success_cm)
        return stops, correct


def _wrap(yaw: np.ndarray) -> np.ndarray:
    w = np.fmod(yaw, 2.0 * math.pi)
    w = np.where(w < 0.0, w + 2.0 * math.pi, w)
    return np.where(w >= 2.0 * math.pi, 0.0, w)


def _world_from_cam(x: np.ndarray, y: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """``world_from_cam_planar`` for arrays of poses, (M, 4, 4)."""
    base = world_from_cam_planar(PlanarPose(0.0, 0.0, 0.0))
    out = np.repeat(base[None], len(x), axis=0)
    c, s = np.cos(yaw), np.sin(yaw)
    rz = np.zeros((len(x), 3, 3))
    rz[:, 0, 0], rz[:, 0, 1], rz[:, 1, 0], rz[:, 1, 1], rz[:, 2, 2] = c, -s, s, c, 1.0
    out[:, :3, :3] = rz @ base[:3, :3]
    out[:, 0, 3], out[:, 1, 3] = x, y
    return out


# ------------------------------------------------------------------ the search


def _segments_free(tmap, x0, y0, x1, y1, step_m: float | None) -> np.ndarray:
    """``path_is_free`` for arrays of straight segments."""
    step = step_m or tmap.resolution
    length = np.hypot(x1 - x0, y1 - y0)
    out = np.ones(len(x0), bool)
    n_all = np.maximum(1, np.ceil(length / step).astype(np.int64))
    for n in np.unique(n_all):
        sel = np.nonzero(n_all == n)[0]
        t = np.linspace(0.0, 1.0, int(n) + 1)
        px = x0[sel, None] + t[None] * (x1[sel] - x0[sel])[:, None]
        py = y0[sel, None] + t[None] * (y1[sel] - y0[sel])[:, None]
        free = tmap.is_free(np.stack([px.ravel(), py.ravel()], axis=1)).reshape(len(sel), -1)
        out[sel] = free.all(axis=1)
    return out


def _state_keys(x: np.ndarray, y: np.ndarray, yaw: np.ndarray, key_m: float) -> np.ndarray:
    """One int64 per pose: x and y in ``key_m`` steps, the heading in micro-radians (poses with equal keys are
    one search state)."""
    kx = np.round(x / key_m).astype(np.int64) + _KEY_OFFSET
    ky = np.round(y / key_m).astype(np.int64) + _KEY_OFFSET
    kh = np.round(_wrap(yaw) * 1e6).astype(np.int64)  # < 2 pi 1e6 < 2^23
    if len(kx) and (min(kx.min(), ky.min()) < 0 or max(kx.max(), ky.max()) >= 2 * _KEY_OFFSET):
        raise ValueError(f"a pose lies beyond {_KEY_OFFSET * key_m:.0f} m of the origin: too far for the search's keys")
    return (kx << 43) | (ky << 23) | kh


def plan(verdicts: LatticeVerdicts, tmap, start: PlanarPose, config: EnvConfig,
         oracle: OracleConfig = OracleConfig()) -> OraclePlan:
    """The shortest nominal action sequence from ``start`` to a correct stop within ``config.max_steps``."""
    motion = config.motion
    turn = math.radians(motion.turn_deg)
    xs, ys, yaws = [np.array([start.x])], [np.array([start.y])], [np.array([start.yaw])]
    parents, actions = [np.array([-1])], [np.array([-1])]
    stops, correct = verdicts.verdicts(xs[0], ys[0], yaws[0])
    if stops[0]:
        return OraclePlan(start, bool(correct[0]), [], 1, "correct-stop" if correct[0] else "wrong-stop-at-start")

    seen = set(_state_keys(xs[0], ys[0], yaws[0], oracle.key_m).tolist())
    frontier = np.array([0])
    total = 1
    X, Y, YAW = xs[0], ys[0], yaws[0]
    for _depth in range(1, config.max_steps + 1):
        fx, fy, fyaw = X[frontier], Y[frontier], YAW[frontier]
        nx = fx - motion.forward_m * np.sin(fyaw)
        ny = fy + motion.forward_m * np.cos(fyaw)
        free = _segments_free(tmap, fx, fy, nx, ny, motion.collision_step_m)
        # Children in the order (parent, action): forward (when free), left, right.
        cx = np.stack([nx, fx, fx], 1)
        cy = np.stack([ny, fy, fy], 1)
        cyaw = np.stack([fyaw, _wrap(fyaw + turn), _wrap(fyaw - turn)], 1)
        ca = np.broadcast_to(np.array([FORWARD, TURN_LEFT, TURN_RIGHT]), cx.shape)
        cp = np.broadcast_to(frontier[:, None], cx.shape)
        ok = np.stack([free, np.ones_like(free), np.ones_like(free)], 1)
        cx, cy, cyaw, ca, cp = cx[ok], cy[ok], cyaw[ok], ca[ok], cp[ok]
        # The children whose key is new, each key's first child in (parent, action) order.
        ck = _state_keys(cx, cy, cyaw, oracle.key_m)
        first = np.sort(np.unique(ck, return_index=True)[1])
        keys = ck.tolist()
        new = [i for i in first.tolist() if keys[i] not in seen]
        seen.update(keys[i] for i in new)
        if not new:
            return OraclePlan(start, False, [], total, "no-path")
        new = np.asarray(new)
        cx, cy, cyaw, ca, cp = cx[new], cy[new], cyaw[new], ca[new], cp[new]
        idx = total + np.arange(len(new))
        total += len(new)
        X, Y, YAW = np.concatenate([X, cx]), np.concatenate([Y, cy]), np.concatenate([YAW, cyaw])
        parents.append(cp)
        actions.append(ca)
        stops, correct = verdicts.verdicts(cx, cy, cyaw)
        goal = np.nonzero(stops & correct)[0]
        if len(goal):
            par, act = np.concatenate(parents), np.concatenate(actions)
            seq, s = [], int(idx[goal[0]])
            while par[s] >= 0:
                seq.append(int(act[s]))
                s = int(par[s])
            return OraclePlan(start, True, seq[::-1], total, "correct-stop")
        if total > oracle.max_states:
            return OraclePlan(start, False, [], total, "state-limit")
        frontier = idx[~stops]  # a stop on a wrong estimate ends the episode: never expanded
        if not len(frontier):
            return OraclePlan(start, False, [], total, "no-path")
    return OraclePlan(start, False, [], total, "no-path")


def noise_free(config: EnvConfig) -> EnvConfig:
    """``config`` in cached mode with its motion noise set to zero (the oracle's nominal motion)."""
    return dataclasses.replace(config, mode="cached",
                               motion=dataclasses.replace(config.motion, sigma_position_m=0.0, sigma_yaw_deg=0.0))
