"""The training environment of ANL (``eval.anl``): the agent's motion, its depth scan and the Markov filter.

One episode: a start drawn uniformly over the free cells of a scene's traversable map with a uniform heading
(the train scenes' ``maps/``; no test start is ever read), a uniform belief updated by the first scan, then
``max_steps`` actions. Each step moves the true pose exactly as ``ActiveLocalization-v0`` does
(``policy.agent.motion.execute`` on the scene's traversable map, drawing from the environment's seeded
generator after the same one draw at reset, so the same seed, start and actions give the same true
trajectory: ``tests/test_anl.py``), renders the scan at the true pose and updates the belief with
``eval.markov``'s motion and scan models (the functions Markov localisation itself runs). The observation is
``eval.anl.BeliefObserver``'s; the reward (``eval.anl.Reward``, ground truth, training only) is the belief at
the true state after the update, Chaplot et al.'s. ``info["success"]`` says whether the belief's most likely
state is within 20 cm / 90 deg of the truth (the coarse table's test; what SB3's logging callbacks count).

Why not ``ActiveLocalization-v0`` itself: its constructor loads every scene's uncertainty stage (the pose
lattice, U_cd, the world-driven points), which ANL never reads and the train scenes are not built with (those
stages need the relocaliser; docs/anl.md). Only the motion and the depth sensor matter to this method, and
both are the environment's own functions.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from aclkit import fileio
from aclkit.conventions import Intrinsics, PlanarPose
from aclkit.fileio import FormatError
from aclkit.scene_format import SceneLayout, TraversableMap, read_intrinsics, read_traversable_map
from eval.anl import (AnlConfig, BeliefGrid, BeliefObserver, mode_is_coarse_correct, observation_space, reward_of,
                      scene_grid)
from eval.baselines import ACTIONS
from eval.markov import (StateSpace, posterior, predict_belief, render_scan, scene_state_space,
                         state_log_likelihood)
from policy.agent.motion import MotionConfig, execute
from policy.agent.reset_options import reset_scene_index, reset_start


@dataclass
class TrainingScene:
    """What the training environment needs of one scene folder: map, sensor, the filter's state space."""

    root: Path
    scene_id: str
    intr: Intrinsics
    tmap: TraversableMap
    free_xy: np.ndarray  # (F, 2) centres of the free map cells
    space: StateSpace
    grid: BeliefGrid


def scene_intrinsics(root: Path) -> Intrinsics:
    """The intrinsics of the scene's basis stream (the instant frames', as ``policy.agent.env.scene_data`` reads)."""
    layout = SceneLayout(root)
    plan = fileio.read_json(layout.scan_plan)
    try:
        stream = plan["stream"]
    except (KeyError, TypeError) as e:
        raise FormatError(layout.scan_plan, "missing field 'stream'") from e
    return read_intrinsics(layout.stream(stream) / "intrinsics.yaml")


@functools.lru_cache(maxsize=16)
def training_scene(root: str, config: AnlConfig, motion: MotionConfig) -> TrainingScene:
    layout = SceneLayout(root)
    model = layout.scene_model / "mesh.ply"
    if not model.is_file():
        raise FormatError(model, "the scene model is missing (build the scene's 'model' stage)")
    tmap = read_traversable_map(layout.traversable_map)
    rows, cols = np.nonzero(tmap.free)
    if not len(rows):
        raise FormatError(layout.traversable_map, "no free cell: the agent has nowhere to stand")
    intr = scene_intrinsics(layout.root)
    space = scene_state_space(str(layout.root), intr, motion, config.markov)
    grid = scene_grid(space, tmap, config)
    return TrainingScene(layout.root, layout.root.name, intr, tmap, tmap.cell_to_world(np.stack([rows, cols], 1)),
                         space, grid)


class BeliefEnv(gym.Env):
    """Markov filter + motion over training scenes, observed as ``eval.anl.BeliefObserver`` (module docstring).

    ``reset(options=...)`` takes ``scene`` (index or scene id) and ``start`` ((x, y, yaw) or a PlanarPose).
    """

    metadata = {"render_modes": []}

    def __init__(self, scenes: Sequence[str | Path], config: AnlConfig | None = None, max_steps: int = 100,
                 motion: MotionConfig | None = None):
        if isinstance(scenes, (str, Path)):
            scenes = [scenes]
        if not scenes:
            raise ValueError("BeliefEnv needs at least one scene folder")
        if max_steps < 1:
            raise ValueError(f"BeliefEnv: max_steps must be >= 1, got {max_steps}")
        self.config = config or AnlConfig()
        self.motion = motion or MotionConfig()
        self.max_steps = max_steps
        self.scenes = [training_scene(str(Path(s).resolve()), self.config, self.motion) for s in scenes]
        self.observation_space = observation_space(self.config)
        self.action_space = spaces.Discrete(len(ACTIONS))
        self._scene: TrainingScene | None = None
        self._observer: BeliefObserver | None = None
        self._pose: PlanarPose | None = None
        self.belief: np.ndarray | None = None
        self.loglik: np.ndarray | None = None
        self.scan: np.ndarray | None = None
        self._steps = 0

    # ------------------------------------------------------------------ helpers

    def _draw_start(self, scene: TrainingScene) -> PlanarPose:
        """Uniform over the free cells, jittered within the cell, uniform heading (``EnvConfig.start="uniform"``)."""
        rng = self.np_random
        while True:
            xy = scene.free_xy[int(rng.integers(len(scene.free_xy)))] + (rng.random(2) - 0.5) * scene.tmap.resolution
            yaw = float(rng.uniform(0.0, 2.0 * math.pi))
            if scene.tmap.is_free(xy[None])[0]:
                return PlanarPose(float(xy[0]), float(xy[1]), yaw)

    def _sense(self) -> None:
        sc = self._scene
        self.scan = render_scan(str(sc.root), sc.space, self._pose, self.config.markov)
        self.loglik = state_log_likelihood(sc.space, self.scan, self.config.markov)

    def _obs(self, last_action: int | None, bumped: bool) -> dict[str, np.ndarray]:
        return self._observer.observe(self.belief, self.loglik, self.scan, last_action, bumped, self._steps)

    def _info(self, collided: bool) -> dict[str, Any]:
        p = self._pose
        return {"scene": self._scene.scene_id, "step": self._steps, "pose": np.array([p.x, p.y, p.yaw]),
                "collided": collided, "success": mode_is_coarse_correct(self._scene.space, self.belief, p),
                "confident": False}

    # ---------------------------------------------------------------- gym API

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        # The one draw ActiveLocalizationEnv.reset makes before the motion (its perception generator's seed): the
        # motion noise then follows the same sequence in both environments.
        self.np_random.integers(2 ** 63)
        options = dict(options or {})
        self._scene = sc = self.scenes[reset_scene_index(options, [s.scene_id for s in self.scenes], self.np_random)]
        pose = reset_start(options, sc.tmap, sc.scene_id)
        if pose is None:
            pose = self._draw_start(sc)
        self._pose, self._steps = pose, 0
        self._observer = BeliefObserver(self.config, sc.space, sc.grid, self.max_steps)
        self._sense()
        self.belief = posterior(np.full(sc.space.n_states, 1.0 / sc.space.n_states), self.loglik)
        return self._obs(None, False), self._info(False)

    def step(self, action):
        if self._pose is None:
            raise RuntimeError("step before reset")
        action = int(action)
        if not self.action_space.contains(action):
            raise ValueError(f"action must be one of {list(range(len(ACTIONS)))}, got {action}")
        sc = self._scene
        self._pose, collided = execute(self._pose, action, sc.tmap, self.motion, self.np_random)
        self._steps += 1
        prior = predict_belief(sc.space, self.belief, action, collided)
        self._sense()
        self.belief = posterior(prior, self.loglik)
        reward = reward_of(self.config.reward, sc.space, sc.grid, self.belief, self._pose)
        truncated = self._steps >= self.max_steps
        return self._obs(action, collided), reward, False, truncated, self._info(collided)

    @property
    def pose(self) -> PlanarPose | None:
        return self._pose
