"""The paper's heuristic baselines as policies over ``ActiveLocalization-v0``.

A policy sees what the environment returns (observation and info) and acts
through ``env.step``; ``act`` returns an action or ``None`` to stop. Every
episode also ends when the environment's stop rule fires (camera
uncertainty of the current estimate below 5 cm / 5 deg; also checked on the
start frame) or at the step limit. Randomness comes from the environment's
seeded generator (``env.np_random``), so a seeded episode replays exactly.

* **No-movement**: the relocaliser on the start frame only.
* **Turn-around**: 12 turns of 30 deg in place; the answer is the estimate of
  the pose with the smallest camera uncertainty among the 13 frames.
* **Camera-descent (t+1)**: try each action and take the one whose outcome
  has the smallest camera uncertainty.
* **Camera-descent (t+2)**: the same over two-action sequences, by beam
  search (the best ``beam_width`` first actions are expanded); the chosen
  sequence is executed (the stop rule may end it after its first action).
* **Scene-descent**: plan the geodesic shortest path on the traversable map
  from the estimated position to the nearest cell with U_cd <= 0.5 and
  follow it by dead reckoning from that estimate; stop at its end.
* **Random**: uniformly random actions.

"Trying an action" (the descent baselines) perceives at the pose the action
would reach from the agent's *true* pose, without noise and without moving:
the renderer (or the scene's pose lattice, in cached mode) is used as a
look-ahead, exactly as the paper's code does. A real robot could not do
this; the report says so. A blocked forward step is tried as "stay".
The camera uncertainty is scored as max(deg / stop_deg, cm / stop_cm), so
a score below 1 is an outcome where the stop rule fires; ties (common: no
estimate scores 100 / 100 everywhere in a plain room) are broken at random.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from aclkit.conventions import PlanarPose, planar_from_world_from_cam, wrap_yaw
from policy.agent.motion import FORWARD, TURN_LEFT, TURN_RIGHT, MotionConfig, path_is_free

ACTIONS = (FORWARD, TURN_LEFT, TURN_RIGHT)


# ----------------------------------------------------------------- policy base


class Policy(abc.ABC):
    """Base of every evaluated method. One instance runs many episodes, one after another."""

    name = "policy"

    def __init__(self) -> None:
        self.env = None
        self.lookahead_queries = 0

    def reset(self, env, obs: dict, info: dict) -> None:
        """A new episode: ``env`` is the unwrapped ``ActiveLocalizationEnv``, ``obs``/``info`` of its reset."""
        self.env = env
        self.lookahead_queries = 0

    @abc.abstractmethod
    def act(self, obs: dict, info: dict) -> int | None:
        """The next action (an index into ``ACTIONS``), or None to stop here."""

    def estimate(self, info: dict) -> np.ndarray | None:
        """The method's 4x4 world_from_cam estimate at this step: the relocaliser's hypothesis 0."""
        return info["estimate"]

    def reported(self, records: list) -> int:
        """Index of the step whose estimate is the answer if the episode ends now."""
        return len(records) - 1

    @property
    def rng(self) -> np.random.Generator:
        return self.env.np_random

    def extra(self) -> dict[str, Any]:
        """Per-episode facts worth keeping in the results file."""
        return {}


def score(cu_deg: float, cu_cm: float, has_estimate: bool, stop_deg: float, stop_cm: float) -> float:
    """Camera uncertainty as one number: < 1 exactly when the stop rule fires."""
    if not has_estimate:
        return math.inf
    return max(cu_deg / stop_deg, cu_cm / stop_cm)


def pick(scores: list[float], rng: np.random.Generator) -> int:
    """Index of the smallest score, ties broken uniformly at random."""
    best = min(scores)
    ties = [i for i, s in enumerate(scores) if s == best]
    return ties[0] if len(ties) == 1 else ties[int(rng.integers(len(ties)))]


# ------------------------------------------------------------------ look-ahead


def planned_pose(pose: PlanarPose, action: int, motion: MotionConfig, tmap) -> PlanarPose:
    """Where ``action`` takes the agent without noise; a blocked forward step stays put."""
    if action == FORWARD:
        target = pose.forward(motion.forward_m)
        return target if path_is_free(tmap, pose, target, motion.collision_step_m) else pose
    if action in (TURN_LEFT, TURN_RIGHT):
        return pose.turn(math.radians(motion.turn_deg if action == TURN_LEFT else -motion.turn_deg))
    raise ValueError(f"unknown action {action!r}")


def current_scene(env, info: dict):
    """The ``SceneData`` of the episode's scene (shared, cached by the environment module)."""
    from policy.agent.env import scene_data

    ids = [Path(d).name for d in env.scene_dirs]
    c = env.config
    return scene_data(env.scene_dirs[ids.index(info["scene"])], c.hard_start_distance_m, c.hard_start_ucd)


class LookAhead:
    """Perception at hypothetical true poses, without moving the agent (the paper's renderer look-ahead)."""

    def __init__(self, env, info: dict):
        self.env = env
        self.data = current_scene(env, info)
        c = env.config
        self.stop_deg, self.stop_cm = c.stop_deg, c.stop_cm
        self.motion = c.motion
        self.queries = 0

    def score_at(self, pose: PlanarPose) -> float:
        from aclkit.conventions import world_from_cam_planar
        from policy.agent.env import perceive_cached, perceive_live

        self.queries += 1
        c = self.env.config
        if c.mode == "live":
            p = perceive_live(self.data, c, world_from_cam_planar(pose), self.env.np_random)
        else:
            p = perceive_cached(self.data, c, pose)
        return score(p.cu_deg, p.cu_cm, p.estimate is not None, self.stop_deg, self.stop_cm)

    def after(self, pose: PlanarPose, action: int) -> PlanarPose:
        return planned_pose(pose, action, self.motion, self.data.tmap)


def true_pose(info: dict) -> PlanarPose:
    x, y, yaw = (float(v) for v in info["pose"])
    return PlanarPose(x, y, yaw)


# ------------------------------------------------------------------ baselines


class NoMovement(Policy):
    name = "no-movement"

    def act(self, obs, info):
        return None


class RandomPolicy(Policy):
    name = "random"

    def act(self, obs, info):
        return int(self.rng.integers(len(ACTIONS)))


@dataclass(frozen=True)
class TurnAroundConfig:
    turns: int = 12  # of the motion's turn angle (30 deg): a full circle


class TurnAround(Policy):
    name = "turn-around"

    def __init__(self, config: TurnAroundConfig = TurnAroundConfig()):
        super().__init__()
        self.config = config

    def act(self, obs, info):
        return TURN_LEFT if info["step"] < self.config.turns else None

    def reported(self, records):
        # The first frame with the smallest camera uncertainty so far (no estimate anywhere: the last frame).
        c = self.env.config if self.env is not None else None
        stop_deg, stop_cm = (c.stop_deg, c.stop_cm) if c is not None else (5.0, 5.0)
        s = [score(r.cu_deg, r.cu_cm, r.estimate is not None, stop_deg, stop_cm) for r in records]
        best = min(s)
        return len(records) - 1 if math.isinf(best) else s.index(best)


@dataclass(frozen=True)
class DescentConfig:
    horizon: int = 1  # 1: Camera-descent (t+1); 2: (t+2)
    beam_width: int = 2  # t+2: first actions expanded
    execute_sequence: bool = True  # t+2: execute both actions of the chosen sequence (False: only the first)


class CameraDescent(Policy):
    def __init__(self, config: DescentConfig = DescentConfig()):
        super().__init__()
        if config.horizon not in (1, 2):
            raise ValueError(f"DescentConfig.horizon must be 1 or 2, got {config.horizon}")
        if not 1 <= config.beam_width <= len(ACTIONS):
            raise ValueError(f"DescentConfig.beam_width must lie in 1..{len(ACTIONS)}, got {config.beam_width}")
        self.config = config
        self.name = f"camera-descent-t{config.horizon}"
        self._plan: list[int] = []
        self._look: LookAhead | None = None

    def reset(self, env, obs, info):
        super().reset(env, obs, info)
        self._plan = []
        self._look = LookAhead(env, info)

    def act(self, obs, info):
        if self._plan:
            return self._plan.pop(0)
        look = self._look
        here = true_pose(info)
        firsts = [look.after(here, a) for a in ACTIONS]
        first_scores = [look.score_at(p) for p in firsts]
        if self.config.horizon == 1:
            choice = ACTIONS[pick(first_scores, self.rng)]
        else:
            # Beam search: expand the best beam_width first actions (random order among ties).
            order = list(range(len(ACTIONS)))
            keys = self.rng.random(len(ACTIONS))
            order.sort(key=lambda i: (first_scores[i], keys[i]))
            sequences, seq_scores = [], []
            for i in order[:self.config.beam_width]:
                for a2 in ACTIONS:
                    s2 = look.score_at(look.after(firsts[i], a2))
                    sequences.append((ACTIONS[i], a2))
                    # The stop rule may already fire after the first action: a sequence is as good as its best pose.
                    seq_scores.append(min(first_scores[i], s2))
            best = sequences[pick(seq_scores, self.rng)]
            choice = best[0]
            if self.config.execute_sequence:
                self._plan = [best[1]]
        self.lookahead_queries = look.queries
        return choice


@dataclass(frozen=True)
class SceneDescentConfig:
    max_uncertainty: float = 0.5  # the goal region: cells with U_cd <= this
    lookahead_m: float = 0.25  # the path point the agent steers to, this far along the path
    arrive_m: float = 0.10  # the end is reached within this distance (half a forward step)
    max_collisions: int = 8  # bumps before giving up (the path is on the estimate's map)
    clearance_m: float = 0.25  # the planner keeps this margin from obstacles where it can (eval.planner)
    clearance_cost: float = 3.0
    search_turns: int = 12  # without an estimate at the start: turn in place up to this many times first


class SceneDescent(Policy):
    """Follow the geodesic path from the estimated position to the nearest region with U_cd <= 0.5.

    The path is planned once, from the first estimate (the paper: "it assumes
    the estimated camera pose is roughly correct"); the agent then tracks its
    believed pose by dead reckoning from that estimate with the nominal
    action sizes (a bump, ``info["collided"]``, leaves it in place), turns
    towards the path point ``lookahead_m`` ahead when it is more than half a
    turn off and steps forward otherwise, and stops at the path's end.
    """

    name = "scene-descent"

    def __init__(self, config: SceneDescentConfig = SceneDescentConfig()):
        super().__init__()
        self.config = config
        self._belief: PlanarPose | None = None
        self._path = np.zeros((0, 2))
        self._progress = 0
        self._bumps = 0
        self._last_action: int | None = None
        self._searched = 0
        self._recover = self._step_after_turn = False
        self._facts: dict[str, Any] = {}

    def reset(self, env, obs, info):
        super().reset(env, obs, info)
        self._belief, self._path, self._progress, self._bumps = None, np.zeros((0, 2)), 0, 0
        self._last_action, self._searched, self._recover, self._step_after_turn = None, 0, False, False
        self._facts = {}
        self._scene_root = current_scene(env, info).root
        self._maybe_plan(info)

    def _maybe_plan(self, info) -> None:
        if self._belief is not None or info["estimate"] is None:
            return
        est = planar_from_world_from_cam(info["estimate"])
        data = current_scene(self.env, info)
        field = _scene_field(str(data.root), self.config)
        self._belief = est
        self._path = field.path_from(np.array([est.x, est.y]))
        self._facts = {"planned_at_step": int(info["step"]), "path_m": _length(self._path),
                       "planned_from": [round(est.x, 4), round(est.y, 4)]}

    def extra(self):
        return {**self._facts, "bumps": self._bumps}

    def _room(self, side: int) -> float:
        """Free-space clearance (metres) of the point a step to the left (+1) or right (-1) of the belief."""
        field = _scene_field(str(self._scene_root), self.config)
        b = self._belief.turn(side * math.pi / 2).forward(self.env.config.motion.forward_m)
        return field.clearance_at(np.array([b.x, b.y]))

    def act(self, obs, info):
        c, motion = self.config, self.env.config.motion
        if self._belief is None:
            self._maybe_plan(info)
            if self._belief is None:  # no estimate yet: look around for one
                if self._searched >= c.search_turns:
                    return None
                self._searched += 1
                return TURN_LEFT
        # Dead reckoning of the last path-following action (the search turns happen before the plan).
        if self._last_action is not None:
            if self._last_action == FORWARD:
                if info["collided"]:
                    self._bumps += 1
                    self._recover = True
                else:
                    self._belief = self._belief.forward(motion.forward_m)
            else:
                sign = 1.0 if self._last_action == TURN_LEFT else -1.0
                self._belief = self._belief.turn(math.radians(sign * motion.turn_deg))
        if len(self._path) == 0 or self._bumps >= c.max_collisions:
            return None
        b = np.array([self._belief.x, self._belief.y])
        if np.hypot(*(self._path[-1] - b)) <= c.arrive_m:
            return None
        # Progress: the nearest path point at or after the current one.
        d = np.hypot(*(self._path[self._progress:] - b).T)
        self._progress += int(np.argmin(d))
        along = np.cumsum(np.r_[0.0, np.hypot(*np.diff(self._path[self._progress:], axis=0).T)])
        k = self._progress + int(np.searchsorted(along, c.lookahead_m))
        target = self._path[min(k, len(self._path) - 1)]
        dx, dy = target - b
        if math.hypot(dx, dy) < 1e-9:
            return None
        want = math.atan2(-dx, dy)  # yaw convention: forward is (-sin yaw, cos yaw)
        diff = (wrap_yaw(want - self._belief.yaw) + math.pi) % (2 * math.pi) - math.pi
        half_turn = math.radians(motion.turn_deg) / 2
        if self._recover:
            # After a bump the true heading is off the believed one (noise, a biased estimate): turn once
            # towards the side with more room and take one step there before steering back to the path.
            self._recover = False
            action = TURN_LEFT if self._room(+1) >= self._room(-1) else TURN_RIGHT
            self._step_after_turn = True
        elif self._step_after_turn:
            self._step_after_turn = False
            action = FORWARD
        elif abs(diff) > half_turn:
            action = TURN_LEFT if diff > 0 else TURN_RIGHT
        else:
            action = FORWARD
        self._last_action = action
        return action


def _length(path: np.ndarray) -> float:
    return float(np.hypot(*np.diff(path, axis=0).T).sum()) if len(path) > 1 else 0.0


_FIELDS: dict[tuple, Any] = {}


def _scene_field(root: str, config: SceneDescentConfig):
    """The geodesic field to the scene's U_cd <= max_uncertainty region, computed once per process."""
    from aclkit.uncertainty_format import read_camera_driven
    from eval.planner import geodesic_field

    key = (root, config.max_uncertainty, config.clearance_m, config.clearance_cost)
    if key not in _FIELDS:
        u_cd, tmap = read_camera_driven(root)
        _FIELDS[key] = geodesic_field(tmap, (u_cd >= 0) & (u_cd <= config.max_uncertainty), config.clearance_m,
                                      config.clearance_cost)
    return _FIELDS[key]
