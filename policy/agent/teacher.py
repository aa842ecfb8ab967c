"""The privileged teacher of imitation learning: the oracle's next action from the agent's current true pose.

Training only. The teacher reads what the environment knows and the policy
never sees -- the episode's scene, the agent's **true** pose (``info["scene"]``,
``info["pose"]``) and the scene's pose lattice -- and answers with the first
action of the shortest noise-free action sequence from that pose to a pose
where the stop rule fires on a correct estimate (``policy.agent.lattice_search.plan``,
the search of the oracle ceiling, ``eval.oracle``). It re-plans at every step
from wherever the agent truly is, so it stays right under noisy motion and
in states off its own plan (the student's, in DAgger). The student
(``policy.agent.imitation``) learns to map its *observation* to this label;
at test time nothing privileged is read.

Labels do not depend on the step count: the plan's horizon is the episode
limit ``max_steps`` whatever the current step, because the observation has no
clock, and a label that changed with the steps left would differ between
states the student cannot tell apart. Breadth-first search
finds the shortest plan first, so whenever a plan fits the remaining steps it
is the one a budget-limited search would have found; a plan that is longer
than what remains is still followed (the shortest route is the best any
action can do) and counted as ``over_budget``.

Fallback, when no plan exists within the horizon (every route passes through
a wrong stop, or the search exceeds ``max_states``; also at a start where the
stop rule already fires, which the environment does not end): ``TURN_LEFT``. A turn
never collides, changes what the camera sees most (the next view may localise),
and is what Turn-around does; ``fallback`` counts how often it is answered.

Cost: one search per step (a few milliseconds to a few hundred, growing with
the plan's length: 0.16 s for 30 steps in a 10 x 6 m room at the default
5 cm search key, 0.60 s at the ceiling's 2.5 cm, on a loaded 2-core machine);
answers are cached per snapped pose (``cache_key_m`` in x
and y, ``cache_key_deg`` in yaw), so a blocked forward step or a revisited pose
costs nothing. A cached answer may come from a pose up to half a key away,
much less than the lattice's 25 cm / 30 deg cells; ``cache_size=0`` plans every
query exactly, and ``reset`` (at every imitation rollout) empties the cache.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from aclkit.conventions import PlanarPose
from policy.agent.env import FRAME_RULES, EnvConfig, scene_data
from policy.agent.lattice_search import LatticeVerdicts, OracleConfig, plan
from policy.agent.motion import TURN_LEFT

FALLBACK_ACTION = TURN_LEFT


@dataclass(frozen=True)
class TeacherAnswer:
    """The teacher's label for one state."""

    action: int
    kind: str  # "plan" (the first action of a shortest plan) or "fallback" (no plan within the horizon)
    plan_steps: int | None  # the plan's length (None: fallback)


@dataclass
class TeacherStats:
    """What the teacher answered so far (the imitation logs these per phase)."""

    queries: int = 0
    fallback: int = 0  # no plan within the horizon: FALLBACK_ACTION
    over_budget: int = 0  # a plan exists but is longer than the episode's remaining steps
    cache_hits: int = 0
    seconds: float = 0.0  # spent answering

    def as_dict(self) -> dict[str, float]:
        q = max(1, self.queries)
        return {"teacher_queries": float(self.queries), "teacher_fallback_rate": self.fallback / q,
                "teacher_over_budget_rate": self.over_budget / q, "teacher_cache_hit_rate": self.cache_hits / q,
                "teacher_steps_per_s": self.queries / self.seconds if self.seconds > 0 else float("nan")}


class OracleTeacher:
    """The oracle's next action for the true state of an ``ActiveLocalizationEnv`` over ``scenes``.

    ``config``: the environment's settings (stop rule, success thresholds, motion, ``max_steps``: the horizon
    unless ``horizon`` is given). ``max_states``: the search's cap per query (beyond it: the fallback).
    ``key_m``: the search's state key. Coarser than the oracle ceiling's 2.5 cm because the teacher plans at
    every step: at 5 cm a 30-step search visits a quarter of the states, and on the fixtures its plans are
    exactly as long (a forward step's own noise is 5 cm a axis).
    """

    def __init__(self, scenes: Sequence[str | Path], config: EnvConfig, horizon: int = 0,
                 max_states: int = 200_000, key_m: float = 0.05, cache_size: int = 100_000,
                 cache_key_m: float = 0.01, cache_key_deg: float = 0.5):
        if FRAME_RULES[config.stop_rule] != config.stop_rule:
            raise ValueError(f"the teacher plans per-frame stop rules only, not {config.stop_rule!r}")
        if horizon < 0 or cache_size < 0 or not (cache_key_m > 0 and cache_key_deg > 0):
            raise ValueError("OracleTeacher: horizon and cache_size must be >= 0, the cache keys positive")
        # Plans use the motion model's mean and the cached perception (the lattice), as the oracle ceiling does.
        self.config = dataclasses.replace(config, max_steps=horizon or config.max_steps)
        self.episode_steps = config.max_steps  # the episode's limit, for the over-budget count
        self.search = OracleConfig(key_m=key_m, max_states=max_states, verify=False)
        self.dirs = {Path(s).resolve().name: str(Path(s).resolve()) for s in scenes}
        if len(self.dirs) != len(scenes):
            raise ValueError("OracleTeacher: two scene folders share a scene id")
        self.cache_size, self.key_m, self.key_rad = cache_size, cache_key_m, math.radians(cache_key_deg)
        self._verdicts: dict[str, LatticeVerdicts] = {}
        self._cache: OrderedDict[tuple, TeacherAnswer] = OrderedDict()
        self.stats = TeacherStats()

    def reset(self) -> None:
        """Forget the cached answers and the statistics (the scenes' verdicts stay)."""
        self._cache.clear()
        self.stats = TeacherStats()

    def _scene(self, scene_id: str) -> tuple[LatticeVerdicts, Any]:
        if scene_id not in self.dirs:
            raise KeyError(f"the teacher was not given scene {scene_id!r}")
        root, c = self.dirs[scene_id], self.config
        if scene_id not in self._verdicts:
            self._verdicts[scene_id] = LatticeVerdicts(root, c)
        return self._verdicts[scene_id], scene_data(root, c.hard_start_distance_m, c.hard_start_ucd).tmap

    def answer_at(self, scene_id: str, pose: PlanarPose) -> TeacherAnswer:
        """The label at the true ``pose`` of scene ``scene_id`` (cached per snapped pose)."""
        key = (scene_id, round(pose.x / self.key_m), round(pose.y / self.key_m), round(pose.yaw / self.key_rad))
        if self.cache_size and key in self._cache:
            self._cache.move_to_end(key)
            self.stats.cache_hits += 1
            return self._cache[key]
        verdicts, tmap = self._scene(scene_id)
        p = plan(verdicts, tmap, pose, self.config, self.search)
        if p.reached and p.actions:
            answer = TeacherAnswer(int(p.actions[0]), "plan", len(p.actions))
        else:  # no plan within the horizon (or the pose already stops: no action to label; never asked then)
            answer = TeacherAnswer(FALLBACK_ACTION, "fallback", None)
        if self.cache_size:
            self._cache[key] = answer
            if len(self._cache) > self.cache_size:
                self._cache.popitem(last=False)
        return answer

    def answer(self, info: dict[str, Any]) -> TeacherAnswer:
        """The label for the environment's current state, from its ``info`` dict (privileged: the true pose)."""
        t0 = time.perf_counter()
        pose = PlanarPose(*(float(v) for v in np.asarray(info["pose"]).reshape(3)))
        a = self.answer_at(str(info["scene"]), pose)
        self.stats.queries += 1
        if a.kind == "fallback":
            self.stats.fallback += 1
        elif a.plan_steps is not None and a.plan_steps > self.episode_steps - int(info["step"]):
            self.stats.over_budget += 1
        self.stats.seconds += time.perf_counter() - t0
        return a

    def act(self, info: dict[str, Any]) -> int:
        return self.answer(info).action
