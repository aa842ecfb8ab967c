"""The paper's heuristic baselines as policies over ``ActiveLocalization-v0``.

A policy sees what the environment returns (observation and info) and acts
through ``env.step``; ``act`` returns an action or ``None`` to stop. Every
episode also ends when the environment's stop rule fires (camera
uncertainty of the current estimate below 5 cm / 5 deg; also checked on the
start frame) or at the step limit.

* **No-movement**: the relocaliser on the start frame only.
* **No-movement (SCR)** (``no-movement-scr``): the same with the learned scene-coordinate regressor
  (``policy.regressor``, docs/regressor.md) instead of the forest: the start frame, rendered at the
  agent's pose like any observation, is localised by the scene's regressor head (fitted on the scene's
  basis stream on first use and cached in ``<scene>/.regressor/``); its hypothesis 0 is the answer.
* **Turn-around**: 12 turns of 30 deg in place; the answer is the estimate of
  the pose with the smallest camera uncertainty among the 13 frames.
* **Camera-descent (t+1)**: try each action and take the one whose outcome
  has the smallest camera uncertainty.
* **Camera-descent (t+2)**: the same over two-action sequences, by beam
  search (the best ``beam_width`` first actions are expanded); the chosen
  sequence is executed (the stop rule may end it after its first action).
* **Scene-descent** (``scene-descent``, as the paper's released code runs it):
  at every step, plan the geodesic shortest path on the traversable map from
  the current estimate (hypothesis 0) to the nearest cell with U_cd <= 0.5
  and take the action that follows it; no end-of-path stop: the episode ends
  by the stop rule or the step limit.
* **Scene-descent, plan once** (``scene-descent-plan-once``, the paper's
  text): plan once from the first estimate, follow the path by dead
  reckoning, stop at its end.
* **Random**: uniformly random actions.

"Trying an action" (the Camera-descent baselines) perceives at the pose the
action would reach from the agent's *true* pose, without moving: a simulated
execution of the action with the environment's own motion model (its noise
and its collision test), then the renderer, relocaliser and ICP at that pose
(live mode) or the scene's pose lattice at it (cached mode), as the paper's
code does (``LookAhead``). This look-ahead is an oracle and, apart from
sensors simulated at the agent's pose (the Markov baselines' depth scan,
``eval.markov``), the only place where a method reads the true pose
(``info["pose"]``); a real robot could not do it, and the report says so.
A trial that the collision test blocks is never taken while another action
is free (turns never collide). The camera uncertainty is scored as
max(deg / stop_deg, cm / stop_cm), so a score below 1 is an outcome where
the stop rule fires; ties (common: no estimate scores 100 / 100 everywhere
in a plain room) are broken at random.

Randomness: the environment's seeded generator (``env.np_random``) serves
the environment and the policies that drew from it before (Random, the
Markov baselines). Camera-descent draws from a generator of its own,
seeded per episode from the environment's generator state at reset without
drawing from it (``episode_generator``): a seeded episode replays exactly,
and the look-ahead's many trial draws do not shift the motion-noise sequence
the environment gives every method (the protocol's common random numbers).
"""

from __future__ import annotations

import abc
import hashlib
import json
import math
import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from aclkit.conventions import PlanarPose, planar_from_world_from_cam, wrap_yaw
from policy.agent.motion import FORWARD, TURN_LEFT, TURN_RIGHT, MotionConfig, execute, path_is_free
from policy.regressor.settings import HeadFitConfig, LocaliserConfig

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


def episode_generator(env, salt: str) -> np.random.Generator:
    """A policy's own generator for the episode ``env`` was just reset for.

    Seeded from the environment generator's *state* (a hash of it and ``salt``), so the same seeded episode
    gets the same generator, and nothing is drawn from ``env.np_random``: the environment's motion noise and
    RANSAC draws stay what they are for every other method.
    """
    state = json.dumps(env.np_random.bit_generator.state, sort_keys=True,
                       default=lambda v: v.tolist() if hasattr(v, "tolist") else str(v))  # (MT19937 holds arrays)
    digest = hashlib.sha256(f"{salt}\0{state}".encode()).digest()
    return np.random.default_rng(int.from_bytes(digest[:16], "little"))


def score(cu_deg: float, cu_cm: float, has_estimate: bool, stop_deg: float, stop_cm: float) -> float:
    """Camera uncertainty as one number: < 1 exactly when the stop rule fires."""
    if not has_estimate:
        return math.inf
    return max(cu_deg / stop_deg, cu_cm / stop_cm)


def pick(scores: list[float], rng: np.random.Generator, allowed: list[bool] | None = None) -> int:
    """Index of the smallest score among the ``allowed`` ones (all when none is), ties broken uniformly at random."""
    idx = [i for i in range(len(scores)) if allowed is None or allowed[i]] or list(range(len(scores)))
    best = min(scores[i] for i in idx)
    ties = [i for i in idx if scores[i] == best]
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


class Trial(NamedTuple):
    """One tried action: the pose it reached, whether the collision test blocked it, its score (inf if blocked)."""

    pose: PlanarPose
    blocked: bool
    score: float


class LookAhead:
    """Perception at hypothetical true poses, without moving the agent: the paper's oracle look-ahead.

    ``trial(pose, action)`` is what trying ``action`` from the true ``pose`` gives in the paper's code:
    the action is executed in simulation with the environment's motion model (``policy.agent.motion.execute``:
    the configured noise, by default sigma 5 cm per axis on a forward step and 6 deg on a turn, both clipped at
    2 sigma, and the collision test the environment applies), then the frame at the reached pose is perceived
    as a real step would perceive it: live mode renders, localises (RANSAC from ``rng``) and runs ICP there;
    cached mode reads the lattice entry the environment would serve at that pose (the lattice is
    deterministic per entry: its only randomness is which entry the noisy pose snaps to), and with
    ``--revisits live`` perceives an entry already read this episode, by a step or a trial, live as the
    environment's own step would (``ActiveLocalizationEnv.perceive_at``). The paper's code
    perturbs each trial pose by effectively +-0.1 m (forward) or +-0.1 rad (turns), the size of its action
    noise (a corrected fork: sigma 5 cm clipped at 10 cm, 0.1 rad clipped at 0.2 rad); drawing the trial
    from the environment's own noise model is that perturbation at the size our motion uses (6 deg = 0.105
    rad), and it stays consistent when the motion noise is configured differently (0 noise: noise-free
    trials). A trial the collision test blocks is not perceived: the agent would not move, and the method
    never takes such an action while another is free (``CameraDescent``).

    ``noisy=False`` gives the nominal, noise-free trial (a blocked step then reaches the starting pose).
    ``queries`` counts the trials, blocked ones included (each is one question to the look-ahead).
    """

    def __init__(self, env, info: dict, rng: np.random.Generator | None = None, noisy: bool = True):
        self.env = env
        self.data = current_scene(env, info)
        c = env.config
        self.stop_deg, self.stop_cm = c.stop_deg, c.stop_cm
        self.motion = c.motion
        self.rng = rng if rng is not None else env.np_random
        self.noisy = noisy
        self.queries = 0

    def score_at(self, pose: PlanarPose) -> float:
        """The score of the frame perceived at the true ``pose`` (one query)."""
        self.queries += 1
        return self._perceive(pose)

    def _perceive(self, pose: PlanarPose) -> float:
        p = self.env.perceive_at(pose, self.rng)
        return score(p.cu_deg, p.cu_cm, p.estimate is not None, self.stop_deg, self.stop_cm)

    def trial(self, pose: PlanarPose, action: int) -> Trial:
        """Try ``action`` from the true ``pose`` (see the class docstring); one query."""
        self.queries += 1
        if self.noisy:
            reached, blocked = execute(pose, action, self.data.tmap, self.motion, self.rng)
        else:
            reached = planned_pose(pose, action, self.motion, self.data.tmap)
            blocked = action == FORWARD and reached == pose
        return Trial(reached, blocked, math.inf if blocked else self._perceive(reached))

    def after(self, pose: PlanarPose, action: int) -> PlanarPose:
        """The nominal (noise-free) pose ``action`` reaches; a blocked step stays put."""
        return planned_pose(pose, action, self.motion, self.data.tmap)


def true_pose(info: dict) -> PlanarPose:
    """The agent's true pose from ``info``: ground truth, for the oracle look-ahead and sensors rendered at it."""
    x, y, yaw = (float(v) for v in info["pose"])
    return PlanarPose(x, y, yaw)


# ------------------------------------------------------------------ baselines


class NoMovement(Policy):
    name = "no-movement"

    def act(self, obs, info):
        return None


@dataclass(frozen=True)
class NoMovementSCRConfig:
    """The regressor No-movement runs with: the encoder file (and its SHA-256, filled in at construction so
    results made with another encoder get another settings key), the head fit and the query settings."""

    encoder: str = ""  # "" = policy.regressor.localiser.DEFAULT_ENCODER
    encoder_sha256: str = ""
    fit: HeadFitConfig = field(default_factory=HeadFitConfig)
    localiser: LocaliserConfig = field(default_factory=LocaliserConfig)


class NoMovementSCR(Policy):
    """No-movement with the learned scene-coordinate regressor (module docstring)."""

    name = "no-movement-scr"

    def __init__(self, config: NoMovementSCRConfig = NoMovementSCRConfig()):
        super().__init__()
        from aclkit import fileio
        from aclkit.fileio import FormatError
        from policy.regressor.localiser import DEFAULT_ENCODER

        encoder = Path(config.encoder) if config.encoder else DEFAULT_ENCODER
        if not encoder.is_file():
            raise FormatError(encoder, "regressor encoder not found (train it: `make regressor-encoder`)")
        self._encoder_path = encoder
        # The path stays as given ("" for the shipped one): the checksum, not where the file lies, is the setting.
        self.config = dataclasses.replace(config, encoder_sha256=fileio.sha256_file(encoder))
        self._estimate: np.ndarray | None = None
        self._n_hypotheses = 0

    def reset(self, env, obs, info):
        from aclkit.conventions import world_from_cam_planar
        from policy.agent.env import fast_renderer
        from policy.regressor.localiser import scene_localiser

        super().reset(env, obs, info)
        data = current_scene(env, info)
        c = self.config
        loc = scene_localiser(data.root, self._encoder_path, c.fit, c.localiser)
        # The camera's own frame at its (true) pose, as every observation is rendered.
        frame = fast_renderer(str(data.root), data.intr).render(world_from_cam_planar(true_pose(info)))
        hyps = loc.localise(frame.color, frame.depth, data.intr, episode_generator(env, self.name))
        self._estimate = np.asarray(hyps[0].world_from_cam, np.float64) if hyps else None
        self._n_hypotheses = len(hyps)

    def act(self, obs, info):
        return None

    def estimate(self, info):
        return None if self._estimate is None else self._estimate.copy()

    def extra(self):
        return {"scr_hypotheses": self._n_hypotheses}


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
        # The frame the stop rule fired on, when it fired: the rule vetted that one, and a frame of smaller U_cu
        # it refused (a twin room's estimate, under the ambiguity rule) must not replace it. Under the paper's
        # rule (U_cu alone) that frame is also the least uncertain, so this is the paper's choice there.
        if records[-1].confident:
            return len(records) - 1
        # Else the first frame with the smallest camera uncertainty so far (no estimate anywhere: the last frame).
        c = self.env.config if self.env is not None else None
        stop_deg, stop_cm = (c.stop_deg, c.stop_cm) if c is not None else (5.0, 5.0)
        s = [score(r.cu_deg, r.cu_cm, r.estimate is not None, stop_deg, stop_cm) for r in records]
        best = min(s)
        return len(records) - 1 if math.isinf(best) else s.index(best)


@dataclass(frozen=True)
class DescentConfig:
    horizon: int = 1  # 1: Camera-descent (t+1); 2: (t+2)
    beam_width: int = 2  # t+2: first actions expanded (free ones first)
    execute_sequence: bool = True  # t+2: execute both actions of the chosen sequence (False: only the first)
    # Trials drawn from the motion model's noise, perceived as a real step would be (LookAhead); False: nominal,
    # noise-free trials. Blocked trials are never taken while another action is free, either way.
    noisy_trials: bool = True


class CameraDescent(Policy):
    """Camera-descent (t+1 / t+2): take the action (sequence) whose tried outcome has the smallest camera
    uncertainty.

    Each action is tried by the oracle look-ahead (``LookAhead``) from the agent's **true** pose,
    ``info["pose"]``, as the paper's method does: this and the sensors simulated at the true pose (the Markov
    baselines' depth scan) are the only reads of ground truth by a method. Trials are noisy
    (``DescentConfig.noisy_trials``) and draw from the policy's own per-episode generator
    (``episode_generator``), which also breaks ties.

    A trial that the collision test blocks (a forward step into an obstacle) is excluded from the choice
    unless every action is blocked (never for t+1: turns do not collide); for t+2 a sequence with a blocked
    action is excluded the same way. Why not score it: a blocked step leaves the camera where it was, so its
    outcome is the current frame. Scored as "stay", it wins whenever the current view beats both turns, and
    the agent then pushes into the wall until the step limit (the wall loop). The paper's code renders the
    step against the wall (its out-of-bounds test is a bounding box only), a close-up that practically never
    beats a turn; excluding the blocked action makes that decision explicit, independent of how a wall
    happens to look, and costs no perception. Excluding rather than scoring it as the worst (inf) matters
    where the turns score inf too (no estimate): a random tie-break would otherwise still pick the wall.
    """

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
        self._rng: np.random.Generator | None = None
        self._blocked_trials = 0

    def reset(self, env, obs, info):
        super().reset(env, obs, info)
        self._plan = []
        self._rng = episode_generator(env, self.name)
        self._look = LookAhead(env, info, self._rng, noisy=self.config.noisy_trials)
        self._blocked_trials = 0

    def extra(self):
        return {"blocked_trials": self._blocked_trials}

    def act(self, obs, info):
        if self._plan:
            return self._plan.pop(0)
        look, rng = self._look, self._rng
        here = true_pose(info)  # the oracle look-ahead (class docstring)
        firsts = [look.trial(here, a) for a in ACTIONS]
        free1 = [not t.blocked for t in firsts]
        scores1 = [t.score for t in firsts]
        self._blocked_trials += free1.count(False)
        if self.config.horizon == 1:
            choice = ACTIONS[pick(scores1, rng, free1)]
        else:
            # Beam search: expand the best beam_width free first actions (random order among ties).
            keys = rng.random(len(ACTIONS))
            order = sorted(range(len(ACTIONS)), key=lambda i: (not free1[i], scores1[i], keys[i]))
            expand = [i for i in order if free1[i]][:self.config.beam_width] or order[:self.config.beam_width]
            sequences, seq_scores, seq_free = [], [], []
            for i in expand:
                for a2 in ACTIONS:
                    t2 = look.trial(firsts[i].pose, a2)
                    self._blocked_trials += t2.blocked
                    sequences.append((ACTIONS[i], a2))
                    # The stop rule may already fire after the first action: a sequence is as good as its best pose.
                    seq_scores.append(min(scores1[i], t2.score))
                    seq_free.append(free1[i] and not t2.blocked)
            best = sequences[pick(seq_scores, rng, seq_free)]
            choice = best[0]
            if self.config.execute_sequence:
                self._plan = [best[1]]
        self.lookahead_queries = look.queries
        return choice


@dataclass(frozen=True)
class SceneDescentConfig:
    # True: re-plan from the current estimate at every step, no end-of-path stop (the paper's released code,
    # `scene-descent`); False: plan once from the first estimate and dead-reckon (`scene-descent-plan-once`).
    replan: bool = True
    max_uncertainty: float = 0.5  # the goal region: cells with U_cd <= this
    lookahead_m: float = 0.25  # the path point the agent steers to, this far along the path
    arrive_m: float = 0.10  # the end is reached within this distance (half a forward step)
    max_collisions: int = 8  # plan once: bumps before giving up (the path is on the estimate's map)
    clearance_m: float = 0.25  # the planner keeps this margin from obstacles where it can (eval.planner)
    clearance_cost: float = 3.0
    # Without an estimate: turn in place; plan once gives up after this many turns, re-planning steps forward
    # once after this many in a row (a full circle found nothing here) and looks again.
    search_turns: int = 12


class SceneDescent(Policy):
    """Follow the geodesic path from the estimated position to the nearest region with U_cd <= 0.5.

    **Re-planning** (``replan=True``, ``scene-descent``; the paper's released code): every step plans the
    path afresh from the current estimate (hypothesis 0, projected on the plane) and takes one action along
    it: turn towards the path point ``lookahead_m`` ahead when the estimate's heading is more than half a
    turn off, else step forward. There is no end-of-path stop; the episode ends by the environment's stop
    rule or the step limit. Where the estimate lies in the goal region (the path is a single cell, or ends
    within ``arrive_m``) or no goal is reachable from it, the agent turns left in place: the goal region is
    where frames localise well, so looking around there is what lets the stop rule fire, and a wrong
    estimate (a twin place) is replaced by the next frame's. Without an estimate (none, or one looking
    straight up or down) it turns left in place too, and after ``search_turns`` such turns in a row (a full
    circle) steps forward once to look from elsewhere. After a bump (``info["collided"]``) it turns once
    towards the side with more room (on the estimate's map) and steps there before steering back.

    **Plan once** (``replan=False``, ``scene-descent-plan-once``; the paper's text): the path is planned
    once, from the first estimate ("it assumes the estimated camera pose is roughly correct"); the agent then
    tracks its believed pose by dead reckoning from that estimate with the nominal action sizes (a bump
    leaves it in place), steers as above, and stops at the path's end (or after ``max_collisions`` bumps, or
    after ``search_turns`` turns without any estimate).

    Neither reads the true pose.
    """

    def __init__(self, config: SceneDescentConfig = SceneDescentConfig()):
        super().__init__()
        self.config = config
        self.name = "scene-descent" if config.replan else "scene-descent-plan-once"
        self._belief: PlanarPose | None = None
        self._path = np.zeros((0, 2))
        self._progress = 0
        self._bumps = 0
        self._last_action: int | None = None
        self._searched = 0
        self._recover = self._step_after_turn = False
        self._replans = 0
        self._facts: dict[str, Any] = {}

    def reset(self, env, obs, info):
        super().reset(env, obs, info)
        self._belief, self._path, self._progress, self._bumps = None, np.zeros((0, 2)), 0, 0
        self._last_action, self._searched, self._recover, self._step_after_turn = None, 0, False, False
        self._replans = 0
        self._facts = {}
        self._scene_root = current_scene(env, info).root
        if not self.config.replan:
            self._maybe_plan(info)

    def _field(self):
        return _scene_field(str(self._scene_root), self.config)

    def _plan_from(self, est: PlanarPose, info) -> np.ndarray:
        """The path from ``est``; the first plan's facts go to ``extra``."""
        path = self._field().path_from(np.array([est.x, est.y]))
        if not self._facts:
            self._facts = {"planned_at_step": int(info["step"]), "path_m": _length(path),
                           "planned_from": [round(est.x, 4), round(est.y, 4)]}
        return path

    def _maybe_plan(self, info) -> None:
        if self._belief is not None or info["estimate"] is None:
            return
        est = planar_from_world_from_cam(info["estimate"])
        self._belief = est
        self._path = self._plan_from(est, info)

    def extra(self):
        out = {**self._facts, "bumps": self._bumps}
        if self.config.replan:
            out["replans"] = self._replans
        return out

    def _room(self, side: int) -> float:
        """Free-space clearance (metres) of the point a step to the left (+1) or right (-1) of the belief."""
        b = self._belief.turn(side * math.pi / 2).forward(self.env.config.motion.forward_m)
        return self._field().clearance_at(np.array([b.x, b.y]))

    def _steer(self, start: int) -> int | None:
        """The action towards the path point ``lookahead_m`` beyond path index ``start`` (None: on that point)."""
        c, motion = self.config, self.env.config.motion
        b = np.array([self._belief.x, self._belief.y])
        along = np.cumsum(np.r_[0.0, np.hypot(*np.diff(self._path[start:], axis=0).T)])
        k = start + int(np.searchsorted(along, c.lookahead_m))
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
            self._step_after_turn = True
            return TURN_LEFT if self._room(+1) >= self._room(-1) else TURN_RIGHT
        if self._step_after_turn:
            self._step_after_turn = False
            return FORWARD
        if abs(diff) > half_turn:
            return TURN_LEFT if diff > 0 else TURN_RIGHT
        return FORWARD

    def act(self, obs, info):
        action = self._act_replan(info) if self.config.replan else self._act_plan_once(info)
        self._last_action = action
        return action

    def _act_replan(self, info) -> int:
        c = self.config
        bumped = self._last_action == FORWARD and bool(info["collided"])
        if bumped:
            self._bumps += 1
        est = None
        if info["estimate"] is not None:
            try:
                est = planar_from_world_from_cam(info["estimate"])
            except ValueError:  # looking straight up or down: no heading to steer with
                est = None
        if est is None:
            # No estimate: look around; after a full circle of turns here, step on and look again.
            self._searched += 1
            if self._searched > c.search_turns:
                self._searched = 0
                return FORWARD
            return TURN_LEFT
        self._searched = 0
        if bumped:
            self._recover = True
        self._belief = est
        self._path = self._plan_from(est, info)
        self._replans += 1
        b = np.array([est.x, est.y])
        if len(self._path) <= 1 or np.hypot(*(self._path[-1] - b)) <= c.arrive_m:
            # In the goal region by the estimate (or no goal reachable from it): look around there.
            self._recover = self._step_after_turn = False
            return TURN_LEFT
        action = self._steer(0)
        return TURN_LEFT if action is None else action

    def _act_plan_once(self, info) -> int | None:
        c, motion = self.config, self.env.config.motion
        if self._belief is None:
            self._maybe_plan(info)
            if self._belief is None:  # no estimate yet: look around for one
                if self._searched >= c.search_turns:
                    return None
                self._searched += 1
                return TURN_LEFT
            self._last_action = None  # the search turns happened before the plan: nothing to dead-reckon
        # Dead reckoning of the last path-following action.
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
        return self._steer(self._progress)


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
