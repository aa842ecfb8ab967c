"""The oracle ceiling: the shortest action sequence to a correct stop, planned with the true pose and the lattice.

Not a method, and never reported as one: it is *given* what no policy has --
the true start pose and the scene's pose lattice, i.e. where the cached
perception gives which estimate and where the stop rule fires -- and searches
for the shortest sequence of the environment's actions (forward 20 cm, turn
left / right 30 deg) after which the stop rule fires on a correct estimate
(within ``success_cm`` / ``success_deg``, 5 cm / 5 deg). What fraction of the
test starts it solves within the step limit, and in how many steps, is the
ceiling of any policy with this perception, stop rule and step limit: a
policy can only do worse (it does not know its pose, and its motion is
noisy). The report shows it per scene beside the methods (``eval.report``).

The search is a breadth-first search over the poses the actions reach from
the start with **nominal, noise-free motion** (the motion model's mean; the
real steps are noisy, so a real agent may need more or fewer steps; the
ceiling is the noise-free one). A forward step is blocked exactly as the
environment blocks it (``policy.agent.motion.path_is_free`` along the step,
the agent stays put), turns never collide. Poses closer than ``key_m`` in x
and y with the same heading count as one (the first one reached is kept and
its exact pose is the one expanded), which keeps the search finite; the
lattice answers in 25 cm cells, so a 2.5 cm key loses practically nothing. A
pose where the stop rule fires on a *wrong* estimate ends the episode there
(the environment terminates it), so the search never passes through one.
Perception at a pose is the cached mode's (``policy.agent.env.perceive_cached``:
the nearest lattice node and heading, its first finite hypothesis with its
error carried to the pose, the stop rule's verdict from the lattice), computed
for whole search levels at once (``LatticeVerdicts``; ``tests/test_oracle.py``
checks it against the environment pose for pose).

Every plan is then replayed in the environment itself with the motion noise
set to zero (``replay``): the ceiling counts what that replay gives (it agrees
with the search unless a pose lies on a rounding boundary of the lattice
snap; disagreements are counted in ``replay_disagreements``). Only per-frame
stop rules are planned ("paper", "checked", "ambiguity"); "ambiguity-motion"
judges pairs of frames and has no ceiling here.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from aclkit.conventions import PlanarPose, world_from_cam_planar
from policy.agent.env import FRAME_RULES, EnvConfig, lattice_pose, lattice_stop, scene_data, scene_lattice
from policy.agent.motion import FORWARD, TURN_LEFT, TURN_RIGHT

ORACLE_NAME = "oracle ceiling"  # how the report names it (never a method name of eval.methods)
_CHUNK = 2 ** 22  # node x pose distances computed at once in the nearest-node search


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

    def nearest(self, x: np.ndarray, y: np.ndarray, yaw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(node, heading) indices as ``PoseLattice.nearest`` gives them, for arrays of poses."""
        pos = self.lattice.positions
        nodes = np.empty(len(x), np.int64)
        step = max(1, _CHUNK // max(1, len(pos)))
        for a in range(0, len(x), step):
            d2 = (pos[None, :, 0] - x[a:a + step, None]) ** 2 + (pos[None, :, 1] - y[a:a + step, None]) ** 2
            nodes[a:a + step] = np.argmin(d2, axis=1)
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

    def keys(x, y, yaw):
        kx = np.round(x / oracle.key_m).astype(np.int64)
        ky = np.round(y / oracle.key_m).astype(np.int64)
        kh = np.round(_wrap(yaw) * 1e6).astype(np.int64)
        return list(zip(kx.tolist(), ky.tolist(), kh.tolist()))

    seen = set(keys(xs[0], ys[0], yaws[0]))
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
        new = []
        for i, key in enumerate(keys(cx, cy, cyaw)):
            if key not in seen:
                seen.add(key)
                new.append(i)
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


def replay(env, start: PlanarPose, actions: Sequence[int]) -> tuple[bool, int]:
    """Run ``actions`` from ``start`` in ``env`` (an ``ActiveLocalizationEnv`` with noise-free motion): (a correct
    stop right after the last action and not before, the steps taken)."""
    _, info = env.reset(seed=0, options={"start": start})
    if info["confident"]:
        return bool(info["success"]) and not actions, 0
    for i, a in enumerate(actions):
        _, _, terminated, truncated, info = env.step(int(a))
        if terminated or truncated:
            return bool(terminated and info["success"] and i == len(actions) - 1), i + 1
    return False, len(actions)


def scene_ceiling(scene_dir: str | Path, starts: Sequence[PlanarPose], config: EnvConfig,
                  oracle: OracleConfig = OracleConfig()) -> dict[str, Any]:
    """The oracle on every start of one scene: its success rate, the mean steps of its successes, per start."""
    from policy.agent.env import ActiveLocalizationEnv

    cfg = noise_free(config)
    verdicts = LatticeVerdicts(scene_dir, cfg)
    data = scene_data(str(Path(scene_dir).resolve()), cfg.hard_start_distance_m, cfg.hard_start_ucd)
    env = ActiveLocalizationEnv([scene_dir], dataclasses.replace(cfg, start="uniform")) if oracle.verify else None
    plans, disagree = [], 0
    for s in starts:
        p = plan(verdicts, data.tmap, s, cfg, oracle)
        if env is not None and (p.reached or p.ended_by == "wrong-stop-at-start"):
            ok, _ = replay(env, s, p.actions)
            p.replay_agrees = ok == p.reached
            if not p.replay_agrees:
                disagree += 1
                p.reached = ok
        plans.append(p)
    steps = [p.steps for p in plans if p.reached]
    return {"starts": len(plans), "reached": len(steps),
            "accuracy": 100.0 * len(steps) / len(plans) if plans else None,
            "steps": float(np.mean(steps)) if steps else None,
            "replay_disagreements": disagree, "max_steps": cfg.max_steps, "stop_rule": cfg.stop_rule,
            "per_start": [{"start": [p.start.x, p.start.y, p.start.yaw], "reached": p.reached, "steps": p.steps,
                           "ended_by": p.ended_by, "states": p.states} for p in plans]}


# ------------------------------------------------------------------ the report's ceiling


def results_env_config(header: dict[str, Any], stop_rule: str) -> EnvConfig:
    """The environment settings the evaluation ran with, from a results file's header (``eval.protocol``)."""
    from policy.agent.env import with_overrides

    proto = header.get("protocol", {}) or {}
    th = proto.get("thresholds", {}) or {}
    env = EnvConfig(mode="cached", max_steps=int(proto.get("max_steps", 100)), start="test", stop_rule=stop_rule,
                    success_cm=float(th.get("fine_cm", 5.0)), success_deg=float(th.get("fine_deg", 5.0)))
    overrides = dict((k, v) for k, v in (proto.get("env_overrides") or []))
    return with_overrides(env, overrides) if overrides else env


def results_ceilings(res, cache: Path | None = None, oracle: OracleConfig = OracleConfig()) -> dict[str, Any]:
    """The oracle ceiling of every scene of a loaded evaluation (``eval.report_results.Results``) on the starts
    its dense-stream episodes ran from: {"scenes": {scene: scene_ceiling(...) or {"unavailable": reason}},
    "overall": {starts, reached, accuracy, steps}}. ``cache``: a JSON file of earlier answers (keyed by the
    scene's lattice and starts and the settings), read and rewritten.
    """
    import hashlib
    import json

    from aclkit import fileio
    from aclkit.uncertainty_format import lattice_path

    rule = res.stop_rule
    starts: dict[str, dict[int, PlanarPose]] = {}
    for (stream, _method), eps in res.episodes.items():
        if stream != "dense":
            continue
        for e in eps:
            starts.setdefault(e.scene, {})[e.start_index] = PlanarPose(*e.steps[0].pose)
    known = fileio.read_json(cache) if cache is not None and Path(cache).is_file() else {}
    out: dict[str, Any] = {}
    for scene, by_index in sorted(starts.items()):
        d = res.scene_dirs.get(scene)
        if FRAME_RULES.get(rule) != rule:
            out[scene] = {"unavailable": f"stop rule {rule!r} judges pairs of frames: no ceiling planned"}
            continue
        if d is None or not lattice_path(d).is_file():
            out[scene] = {"unavailable": "scene folder or its pose lattice not found"}
            continue
        header = next((h for h in res.headers if h.get("scene") == scene), res.headers[0] if res.headers else {})
        config = results_env_config(header, rule)
        poses = [by_index[i] for i in sorted(by_index)]
        record = {"lattice": hashlib.sha256(lattice_path(d).read_bytes()).hexdigest(), "rule": rule,
                  "config": repr(config), "oracle": repr(oracle),
                  "starts": [[round(p.x, 6), round(p.y, 6), round(p.yaw, 6)] for p in poses]}
        key = hashlib.sha256(json.dumps(record, sort_keys=True).encode()).hexdigest()[:16]
        if known.get(scene, {}).get("key") != key:
            known[scene] = {"key": key, **scene_ceiling(d, poses, config, oracle)}
        out[scene] = {k: v for k, v in known[scene].items() if k != "key"}
    if cache is not None and out:
        fileio.write_json(cache, known)
    done = [v for v in out.values() if "unavailable" not in v]
    n, reached = sum(v["starts"] for v in done), sum(v["reached"] for v in done)
    steps = [s["steps"] for v in done for s in v["per_start"] if s["reached"]]
    return {"scenes": out, "overall": {"starts": n, "reached": reached,
                                       "accuracy": 100.0 * reached / n if n else None,
                                       "steps": float(np.mean(steps)) if steps else None}}


def ceiling_line(ceiling: dict[str, Any], max_steps: int) -> str:
    """The report's sentence under Table 1."""
    o = ceiling["overall"]
    if not o["starts"]:
        reasons = sorted({v["unavailable"] for v in ceiling["scenes"].values() if "unavailable" in v})
        return "Oracle ceiling: not available (" + "; ".join(reasons) + ")."
    steps = "-" if o["steps"] is None else f"{o['steps']:.1f}"
    return (f"Oracle ceiling (not a method): {o['accuracy']:.1f} % of the same {o['starts']} starts end with the stop "
            f"rule firing on a correct estimate (5 cm / 5°) within {max_steps} steps, in {steps} steps on average, "
            f"for a planner that is given the true pose and the pose lattice (where the relocaliser and the stop "
            f"rule succeed) and takes the shortest noise-free action sequence there (eval/oracle.py). No policy "
            f"with this perception, stop rule and step limit can do better than this; per scene in the per-scene "
            f"table.")
