"""The active-localisation environment, ``ActiveLocalization-v0`` (gymnasium).

An episode: the agent's camera starts somewhere on the traversable area of a
dataset scene (one of ``scenes``, drawn per episode) and moves with three noisy
actions (``policy.agent.motion``) until the stop rule fires -- the camera uncertainty
of the current estimate is within ``stop_cm`` / ``stop_deg`` -- or the step limit.

Each step, at the true pose:

* ``mode="live"``: render the instant RGB-D frame (``scene_renderer``),
  localise it (the scene's adapted ``Relocaliser`` with ``FAST_QUERY``
  settings; up to 4 hypotheses), compute the camera uncertainty of hypothesis 0
  (``CameraUncertaintyEstimator``: coloured ICP against the scene model), the
  stop rule's verdict (``stop_rule``: ``policy.camera_uncertainty.stop_rules.STOP_RULES``;
  the extra checks of a rule beyond the paper's run only when hypothesis 0
  passes its own) and the observation (``policy.agent.observations``). The rule
  ``"ambiguity-motion"`` stops only on the second of two consecutive frames
  that both pass ``"ambiguity"`` and whose estimates the executed action
  explains (``policy.agent.motion.motion_confirms``): a twin place that registers as well as the
  truth rarely keeps doing so after a turn.
* ``mode="cached"``: the same, with the relocaliser and ICP replaced by the
  scene's pose lattice (``<scene>/uncertainty/lattice.npz``, written by the
  uncertainty stage): the true pose snaps to the nearest lattice node and
  heading, whose stored hypotheses, camera uncertainty and stop-rule evidence
  (lattice version 2; a version-1 lattice serves only ``stop_rule="paper"``) are used. The lattice
  estimate's error is carried over to the true pose: estimate = H_lattice @
  (T_lattice^-1 @ T_true), i.e. the small offset between the true and the
  lattice pose is applied in the estimate's frame. A wrong estimate (the twin
  of a repeated room) therefore moves with the agent as a wrong estimate does,
  and the rotation error is kept exactly. The frame points for the
  world-driven hits still come from a small depth render at the true pose
  (80 x 60 by default, ~1-2 ms).

Reward (training only; ground truth): ``slack_reward`` (-0.1) every step plus
``exploration_reward`` / v (0.1 / v), v = visits of the ``visit_cell_m``
(40 cm) cell the agent is in, counted from the episode's start; optionally (not
the paper's: 0 by default) ``success_reward`` when the stop rule fires on a
truly correct estimate and ``-false_stop_penalty`` when it fires on a wrong one. The info dict
of every step has the estimate (None when there is none), its true error and
success at ``success_cm`` / ``success_deg``; the last step's is the episode's
result. History (maps, hits, visits) is reset every episode; every random draw
(start, scene, motion noise, RANSAC) comes from the env's seeded generator.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from aclkit import fileio
from aclkit.conventions import (Intrinsics, PlanarPose, invert_pose, pose_error,
                                world_from_cam_planar)
from aclkit.fileio import FormatError
from aclkit.recipe import coerce_option
from aclkit.scene_format import SceneLayout, TraversableMap, read_intrinsics, read_traversable_map
from policy.agent.motion import ACTION_NAMES, MotionConfig, execute, motion_confirms
from policy.agent.reset_options import reset_scene_index, reset_start
from policy.agent.observations import (CU_MAX, ObservationConfig, Observer, SceneMaps, frame_points,
                                 observation_space)

MODES = ("live", "cached")
STARTS = ("uniform", "hard", "mixed", "test")
ICP_CONFIGS = ("default", "paper")
# Each stop rule (EnvConfig.stop_rule) -> the per-frame rule it applies (a key of
# policy.camera_uncertainty.stop_rules.STOP_RULES). A rule named after its per-frame rule judges each frame alone;
# "ambiguity-motion" also needs the previous frame (ActiveLocalizationEnv._stops).
FRAME_RULES = {"paper": "paper", "checked": "checked", "ambiguity": "ambiguity", "ambiguity-motion": "ambiguity"}
STOP_RULES = tuple(FRAME_RULES)


class Revisits(enum.StrEnum):
    """What the cached mode perceives when an episode comes back to a lattice frame (node and heading) it read.

    A lattice frame is one frozen relocaliser draw at the node's pose, so under ``FROZEN`` a view that failed
    fails on every revisit, while a real camera gets a fresh RANSAC draw and a slightly different view each
    time (``benchmarks/results/lattice_fidelity.json``, val-00..01: two live looks at one pose agree on
    91.5 % of the poses, a look at the node's pose and one at the true pose on 85.8 %). ``LIVE`` perceives a
    revisit live at the true pose (render, localise, ICP) and keeps the lattice for first visits, whose
    verdicts are close to live perception's in rate (28.5 % against 31.5 % correct stops there).
    """

    FROZEN = "frozen"  # the lattice frame again (the default: training, and the committed cached tables)
    LIVE = "live"  # a live perception at the true pose (``aclkit eval --revisits live``)


@dataclass(frozen=True)
class EnvConfig:
    """Every setting of the environment, defaults in one place. Metres, degrees, steps."""

    mode: str = "cached"  # "live" (render + localise + ICP) or "cached" (the scene's pose lattice)
    revisits: Revisits = Revisits.FROZEN  # cached mode: a lattice frame read again in the episode (Revisits)
    observation: ObservationConfig = field(default_factory=ObservationConfig)
    motion: MotionConfig = field(default_factory=MotionConfig)
    max_steps: int = 100  # the evaluation limit of the paper (its code trained with 200)
    stop_cm: float = 5.0  # lambda_cu: stop when the camera uncertainty is below both
    stop_deg: float = 5.0
    # Which stop rule judges the estimate at those thresholds (policy.camera_uncertainty.stop_rules.STOP_RULES): "paper"
    # (U_cu alone, the paper's), "checked" (plus the reference-overlap check), "ambiguity" (the default, ours:
    # overlap check, refined U_cu and no other hypothesis explaining the frame as well; 94.4% precision at 5/5
    # on rebuilt acl-synthetic test scenes against the paper rule's 85.9%, 90.9% on val: docs/stop_rule.md),
    # "ambiguity-motion" ("ambiguity" on two consecutive frames whose estimates the action explains).
    stop_rule: str = "ambiguity"
    success_cm: float = 5.0  # success of the final estimate against the truth
    success_deg: float = 5.0
    slack_reward: float = -0.1
    exploration_reward: float = 0.1  # 0 switches it off (the ablation "without R_e")
    # Not in the paper (both 0 there): a terminal reward when the stop rule fires and the estimate truly is
    # within success_cm / success_deg, and a penalty when it fires on a wrong estimate. The paper's reward
    # only counts steps, so it pays as well for stopping on a false positive of the ICP check.
    success_reward: float = 0.0
    false_stop_penalty: float = 0.0
    visit_cell_m: float = 0.4  # occupancy cells of the visit counts (the original code's 40 cm)
    start: str = "mixed"  # uniform | hard | mixed (hard with probability hard_start_fraction) | test
    hard_start_fraction: float = 0.5
    hard_start_distance_m: float = 1.0  # a hard start is this far from every position with U_cd <= hard_start_ucd
    hard_start_ucd: float = 0.5
    start_retries: int = 20  # a drawn start where the stop rule already fires is drawn again
    icp: str = "default"  # live mode: policy.camera_uncertainty.icp DEFAULT_ICP or PAPER_ICP
    # Live mode: numba threads per relocaliser query (None: all cores). One by default: the environment runs
    # beside the learner or other workers, and a query's ~25 short parallel kernels each wait for their
    # slowest thread (on a busy 2-core machine: 130 ms with 1 thread against 500 ms with 2).
    relocaliser_threads: int | None = 1
    # Dr.Jit (renderer) threads of the process; 0 leaves its default (all cores). One thread is faster for
    # the small frames of the cached mode: a pool's threads go to sleep between steps, and waking them on a
    # busy machine costs more than the whole 80 x 60 frame.
    render_threads: int = 1

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"EnvConfig.mode must be one of {MODES}, got {self.mode!r}")
        coerce_option(self, "revisits", Revisits)
        if self.start not in STARTS:
            raise ValueError(f"EnvConfig.start must be one of {STARTS}, got {self.start!r}")
        if self.icp not in ICP_CONFIGS:
            raise ValueError(f"EnvConfig.icp must be one of {ICP_CONFIGS}, got {self.icp!r}")
        if self.stop_rule not in STOP_RULES:
            raise ValueError(f"EnvConfig.stop_rule must be one of {STOP_RULES}, got {self.stop_rule!r}")
        if self.max_steps < 1:
            raise ValueError(f"EnvConfig.max_steps must be >= 1, got {self.max_steps}")
        for name in ("stop_cm", "stop_deg", "success_cm", "success_deg", "visit_cell_m", "hard_start_distance_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"EnvConfig.{name} must be positive, got {getattr(self, name)}")
        if not 0.0 <= self.hard_start_fraction <= 1.0:
            raise ValueError(f"EnvConfig.hard_start_fraction must lie in [0, 1], got {self.hard_start_fraction}")
        for name in ("exploration_reward", "success_reward", "false_stop_penalty"):
            if getattr(self, name) < 0:
                raise ValueError(f"EnvConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.start_retries < 0:
            raise ValueError(f"EnvConfig.start_retries must be >= 0, got {self.start_retries}")
        if self.render_threads < 0:
            raise ValueError(f"EnvConfig.render_threads must be >= 0, got {self.render_threads}")


def with_overrides(config: EnvConfig, overrides: dict[str, Any]) -> EnvConfig:
    """``config`` with fields replaced by name: EnvConfig's own, or those of its observation / motion parts."""
    top, obs, mot = {}, {}, {}
    obs_names = {f.name for f in dataclasses.fields(ObservationConfig)}
    mot_names = {f.name for f in dataclasses.fields(MotionConfig)}
    top_names = {f.name for f in dataclasses.fields(EnvConfig)}
    for k, v in overrides.items():
        if k in top_names:
            top[k] = v
        elif k in obs_names:
            obs[k] = v
        elif k in mot_names:
            mot[k] = v
        else:
            raise TypeError(f"unknown environment setting {k!r}; known: {sorted(top_names | obs_names | mot_names)}")
    if obs:
        top["observation"] = dataclasses.replace(top.get("observation", config.observation), **obs)
    if mot:
        top["motion"] = dataclasses.replace(top.get("motion", config.motion), **mot)
    return dataclasses.replace(config, **top)


# ------------------------------------------------------------------ scene assets
# Loaded once per process and shared by every environment in it (a vector of
# in-process environments over the same scenes holds one copy).


@dataclass
class SceneData:
    """What every mode needs of one scene folder."""

    root: Path
    scene_id: str
    intr: Intrinsics  # of the dense basis stream: the instant frames' intrinsics
    tmap: TraversableMap  # where the agent can be (collisions, starts)
    u_cd: np.ndarray  # (H, W) float32 on the grid of ``ucd_grid``, -1 off the traversable area
    ucd_grid: TraversableMap
    world_driven: np.ndarray  # (P, 4) x, y, z, U_wd
    free_xy: np.ndarray  # (F, 2) centres of the free cells of tmap
    hard_xy: np.ndarray  # (G, 2) the free cells far from every localisable position (may be empty)


def _need(path: Path, what: str) -> Path:
    if not path.exists():
        raise FormatError(path, f"{what} not found (run `make dataset`: the scene needs its "
                                f"'model', 'relocaliser' and 'uncertainty' stages)")
    return path


@functools.lru_cache(maxsize=None)
def scene_data(root: str, hard_distance_m: float, hard_ucd: float) -> SceneData:
    from scipy.ndimage import distance_transform_edt

    from aclkit.uncertainty_format import read_camera_driven, read_world_driven

    layout = SceneLayout(root)
    plan = fileio.read_json(_need(layout.scan_plan, "scan plan"))
    try:
        stream = plan["stream"]
    except (KeyError, TypeError) as e:
        raise FormatError(layout.scan_plan, "missing field 'stream'") from e
    intr = read_intrinsics(_need(layout.stream(stream) / "intrinsics.yaml", "basis stream intrinsics"))
    tmap = read_traversable_map(_need(layout.traversable_map, "traversable map"))
    _need(layout.uncertainty, "uncertainty folder")
    u_cd, grid = read_camera_driven(layout.root)
    world = read_world_driven(layout.root)
    rows, cols = np.nonzero(tmap.free)
    if not len(rows):
        raise FormatError(layout.traversable_map, "no free cell: the agent has nowhere to stand")
    free_xy = tmap.cell_to_world(np.stack([rows, cols], 1))
    # Hard starts: on the U_cd grid, free cells at least hard_distance_m from every cell with U_cd <= hard_ucd.
    easy = (u_cd >= 0) & (u_cd <= hard_ucd)
    if easy.any():
        dist = distance_transform_edt(~easy) * grid.resolution
        hr, hc = np.nonzero((u_cd >= 0) & (dist >= hard_distance_m))
        hard_xy = grid.cell_to_world(np.stack([hr, hc], 1))
        hard_xy = hard_xy[tmap.is_free(hard_xy)] if len(hard_xy) else hard_xy
    else:  # nothing localisable: every start is hard
        hard_xy = free_xy
    return SceneData(layout.root, layout.root.name, intr, tmap, u_cd.astype(np.float32), grid,
                     np.asarray(world, np.float32), free_xy, hard_xy.reshape(-1, 2))


@functools.lru_cache(maxsize=None)
def scene_maps(root: str, obs: ObservationConfig, hard_distance_m: float, hard_ucd: float) -> SceneMaps:
    d = scene_data(root, hard_distance_m, hard_ucd)
    return SceneMaps(d.u_cd, d.ucd_grid, d.world_driven, obs)


@functools.lru_cache(maxsize=None)
def scene_lattice(root: str):
    from aclkit.uncertainty_format import read_lattice

    return read_lattice(Path(root))


@functools.lru_cache(maxsize=None)
def scene_test_starts(root: str) -> tuple[PlanarPose, ...]:
    from aclkit.uncertainty_format import read_test_starts

    return tuple(read_test_starts(Path(root)))


@functools.lru_cache(maxsize=None)
def fast_renderer(root: str, intr: Intrinsics):
    from policy.scene.renderer import scene_renderer

    return scene_renderer(root, intr)


def set_render_threads(n: int) -> None:
    """Dr.Jit's thread count for this process (0: leave it)."""
    if n:
        from aclkit.runtime import import_mitsuba

        import_mitsuba()
        import drjit as dr

        if dr.thread_count() != n:
            dr.set_thread_count(n)


@functools.lru_cache(maxsize=None)
def scene_relocaliser(root: str, threads: int | None):
    from policy.relocaliser.relocaliser import FAST_QUERY, Relocaliser

    reloc = Relocaliser.load(_need(SceneLayout(root).relocaliser, "adapted relocaliser"))
    # The query settings the uncertainty stage used for the lattice, so both modes localise alike.
    return reloc.with_query_settings(dataclasses.replace(FAST_QUERY, num_threads=threads))


@functools.lru_cache(maxsize=None)
def scene_uncertainty_estimator(root: str, intr: Intrinsics, icp: str):
    from policy.camera_uncertainty.estimator import CameraUncertaintyEstimator
    from policy.camera_uncertainty.icp import DEFAULT_ICP, PAPER_ICP

    return CameraUncertaintyEstimator(root, intr, PAPER_ICP if icp == "paper" else DEFAULT_ICP)


def stop_rule(config: EnvConfig):
    """The per-frame ``StopRule`` of ``config.stop_rule`` at ``stop_cm`` / ``stop_deg``."""
    return _stop_rule(FRAME_RULES[config.stop_rule], config.stop_cm, config.stop_deg)


@functools.lru_cache(maxsize=None)
def _stop_rule(name: str, cm: float, deg: float):
    # Built once per setting: the cached mode asks for it at every step.
    from policy.camera_uncertainty.stop_rules import STOP_RULES

    return STOP_RULES[name].with_thresholds(cm, deg)


@functools.lru_cache(maxsize=None)
def scene_stop_checker(root: str, intr: Intrinsics, icp: str, rule):
    """The live mode's stop rule on one scene (the step's estimator shared; a refining one if the rule refines)."""
    from policy.camera_uncertainty.estimator import CameraUncertaintyEstimator
    from policy.camera_uncertainty.stop_rules import StopRuleChecker

    refiner = CameraUncertaintyEstimator(root, intr, rule.refine) if rule.refine is not None else None
    return StopRuleChecker(rule, scene_uncertainty_estimator(root, intr, icp), refiner)


def check_lattice_serves(root: str, config: EnvConfig) -> None:
    """FormatError naming the lattice when it lacks the evidence ``config``'s stop rule reads."""
    from aclkit.uncertainty_format import lattice_path

    if not stop_rule(config).reads_evidence:
        return  # U_cu alone: every lattice has it
    stop = scene_lattice(root).stop
    if stop is None:
        raise FormatError(lattice_path(root), f"pose lattice has no stop-rule evidence (written before lattice "
                                              f"version 2): stop_rule={config.stop_rule!r} needs it; rebuild the "
                                              f"scene's uncertainty stage, or use stop_rule='paper'")
    if max(config.stop_cm, config.stop_deg) > stop.measured_below:
        raise FormatError(lattice_path(root), f"stop-rule evidence was measured below {stop.measured_below:g} only; "
                                              f"stop_cm / stop_deg must not exceed it for stop_rule="
                                              f"{config.stop_rule!r}")
    rule = stop_rule(config)
    if rule.needs_extra and rule.min_reference_overlap < stop.measured_min_overlap:
        raise FormatError(lattice_path(root), f"stop-rule evidence was measured where the reference overlap is "
                                              f"at least {stop.measured_min_overlap:g} only; stop_rule="
                                              f"{config.stop_rule!r} asks {rule.min_reference_overlap:g}")


# ------------------------------------------------------------------- perception


@dataclass
class Perception:
    """What the agent gets from one frame at the true pose."""

    hypotheses: list[np.ndarray]  # up to 4 (4, 4) world_from_cam, best first; [] = no estimate
    cu_deg: float
    cu_cm: float
    points_cam: np.ndarray  # (M, 3) camera-frame points for the world-driven hits
    stop: bool  # the stop rule's verdict on hypothesis 0 (EnvConfig.stop_rule)
    color: np.ndarray | None = None  # the frame's colour (live mode; the cached mode renders depth only)
    lattice_index: tuple[int, int] | None = None
    stop_check_ms: float = 0.0  # live: what the stop rule's extra evidence cost (> 0 only for a stop candidate)

    @property
    def estimate(self) -> np.ndarray | None:
        return self.hypotheses[0] if self.hypotheses else None


def perceive_live(data: SceneData, config: EnvConfig, true_pose: np.ndarray, rng: np.random.Generator) -> Perception:
    frame = fast_renderer(str(data.root), data.intr).render(true_pose)
    reloc = scene_relocaliser(str(data.root), config.relocaliser_threads)
    hyps = [np.asarray(h.world_from_cam, np.float64) for h in reloc.localise(frame.color, frame.depth, data.intr, rng)]
    checker = scene_stop_checker(str(data.root), data.intr, config.icp, stop_rule(config))
    decision = checker(frame.color, frame.depth, hyps[0] if hyps else None, hyps[1:])
    cu = decision.evidence.uncertainty
    pts = frame_points(frame.depth, data.intr, config.observation.hit_frame_width)
    return Perception(hyps, float(cu.rotation_deg), float(cu.translation_cm), pts, decision.stop and bool(hyps),
                      frame.color, stop_check_ms=float(decision.extra_ms))


def hit_intrinsics(intr: Intrinsics, width: int) -> Intrinsics:
    """The small frame rendered for the world-driven hits in cached mode."""
    return intr.scaled(min(1.0, width / intr.width))


def lattice_pose(lattice, node: int, heading: int) -> np.ndarray:
    x, y = lattice.positions[node]
    return world_from_cam_planar(PlanarPose(float(x), float(y), float(lattice.headings[heading])))


def perceive_cached(data: SceneData, config: EnvConfig, pose: PlanarPose,
                    index: tuple[int, int] | None = None) -> Perception:
    """The lattice frame nearest to ``pose`` (``index``: its (node, heading) when the caller has looked it up)."""
    lattice = scene_lattice(str(data.root))
    true_pose = world_from_cam_planar(pose)
    node, heading = index if index is not None else lattice.nearest(pose.x, pose.y, pose.yaw)
    n = int(lattice.n_hypotheses[node, heading])
    # Carry the lattice estimate's error over to the true pose (module docstring).
    offset = invert_pose(lattice_pose(lattice, node, heading)) @ true_pose
    hyps = [np.asarray(lattice.hypotheses[node, heading, j], np.float64) @ offset for j in range(n)]
    hyps = [h for h in hyps if np.all(np.isfinite(h))]
    if hyps:
        cu_deg, cu_cm = float(lattice.cu_deg[node, heading]), float(lattice.cu_cm[node, heading])
    else:
        cu_deg = cu_cm = CU_MAX
    stop = bool(hyps) and lattice_stop(lattice, node, heading, config)
    small = hit_intrinsics(data.intr, config.observation.hit_frame_width)
    depth = fast_renderer(str(data.root), small).render_depth(true_pose)  # the hits need no colour
    pts = frame_points(depth, small, config.observation.hit_frame_width)
    return Perception(hyps, cu_deg, cu_cm, pts, stop, None, (int(node), int(heading)))


def lattice_stop(lattice, node: int, heading: int, config: EnvConfig) -> bool:
    """The stop rule's verdict on a lattice frame's hypothesis 0, from what the lattice stored."""
    from policy.camera_uncertainty.stop_rules import lattice_stop_evidence
    from policy.camera_uncertainty.uncertainty import CameraUncertainty

    rule = stop_rule(config)
    deg, cm = float(lattice.cu_deg[node, heading]), float(lattice.cu_cm[node, heading])
    u = CameraUncertainty(deg, cm, bool(lattice.n_hypotheses[node, heading] > 0) and max(deg, cm) < CU_MAX)
    if lattice.stop is None:  # a version-1 lattice: U_cu only (check_lattice_serves refused the other rules)
        return u.confident(rule.cm, rule.deg)
    return rule.fires(lattice_stop_evidence(lattice.stop, node, heading, u))


# -------------------------------------------------------------------- the env


class ActiveLocalizationEnv(gym.Env):
    """Active camera localisation over dataset scenes; see the module docstring.

    ``scenes``: scene folders (each with ``model/``, ``relocaliser/`` and
    ``uncertainty/``). ``config``: an ``EnvConfig``; keyword ``overrides`` replace
    its fields by name, including those of its observation and motion parts
    (``map_size=256``, ``sigma_yaw_deg=0``). ``reset(options=...)`` takes
    ``scene`` (index or scene id) and ``start`` ((x, y, yaw) or a PlanarPose).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(self, scenes: Sequence[str | Path] | str | Path, config: EnvConfig | None = None,
                 render_mode: str | None = None, **overrides: Any):
        if isinstance(scenes, (str, Path)):
            scenes = [scenes]
        if not scenes:
            raise ValueError("ActiveLocalizationEnv needs at least one scene folder")
        self.config = with_overrides(config or EnvConfig(), overrides)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.render_mode = render_mode
        self.scene_dirs = [str(Path(s).resolve()) for s in scenes]
        for s in self.scene_dirs:
            if not Path(s).is_dir():
                raise FormatError(s, "scene folder not found")
        c = self.config
        # Load every scene now: a bad folder fails at construction, not in the middle of training.
        self._data = [scene_data(s, c.hard_start_distance_m, c.hard_start_ucd) for s in self.scene_dirs]
        for d in self._data:
            scene_maps(str(d.root), c.observation, c.hard_start_distance_m, c.hard_start_ucd)
            if c.mode == "cached":
                scene_lattice(str(d.root))
                check_lattice_serves(str(d.root), c)
            if c.start == "test" and not scene_test_starts(str(d.root)):
                raise FormatError(SceneLayout(d.root).test_starts, "no test starts")
        set_render_threads(c.render_threads)
        self.observation_space = observation_space(c.observation)
        self.action_space = spaces.Discrete(len(ACTION_NAMES))
        self._observer = Observer(c.observation)
        self._scene: SceneData | None = None
        self._pose: PlanarPose | None = None
        self._perception: Perception | None = None
        self._stop = False  # the stop rule's verdict on the current frame
        self._steps = 0
        self._visits: dict[tuple[int, int], int] = {}
        self._perception_rng = np.random.default_rng(0)  # replaced at every reset
        self._lattice_read: set[tuple[int, int]] = set()  # cached mode: the lattice frames read this episode
        self.live_revisits = 0  # cached mode, Revisits.LIVE: revisits perceived live (all episodes)

    # ------------------------------------------------------------------ helpers

    def _perceive(self, pose: PlanarPose) -> Perception:
        return self.perceive_at(pose, self._perception_rng)

    def perceive_at(self, pose: PlanarPose, rng: np.random.Generator) -> Perception:
        """What the camera perceives at the true ``pose`` in this episode, RANSAC drawn from ``rng``: the step's
        own perception, and the camera-descent look-ahead's trials (``eval.baselines.LookAhead``, with its own
        generator), so that under ``Revisits.LIVE`` a trial is a read of the lattice like a step is: a frame
        already read this episode, by a step or a trial, is perceived live."""
        assert self._scene is not None
        if self.config.mode == "live":
            return perceive_live(self._scene, self.config, world_from_cam_planar(pose), rng)
        if self.config.revisits is Revisits.FROZEN:
            return perceive_cached(self._scene, self.config, pose)
        key = scene_lattice(str(self._scene.root)).nearest(pose.x, pose.y, pose.yaw)
        if key in self._lattice_read:
            self.live_revisits += 1
            p = perceive_live(self._scene, self.config, world_from_cam_planar(pose), rng)
            p.lattice_index = key
            return p
        self._lattice_read.add(key)
        return perceive_cached(self._scene, self.config, pose, key)

    def _confident(self, p: Perception) -> bool:
        """The per-frame rule's verdict on ``p``."""
        return p.estimate is not None and p.stop

    def _stops(self, before: Perception | None, after: Perception, action: int | None, collided: bool) -> bool:
        """The stop rule's verdict on ``after``, reached from ``before`` by ``action`` (both None at the start)."""
        if not self._confident(after):
            return False
        rule = self.config.stop_rule
        if FRAME_RULES[rule] == rule:  # a per-frame rule
            return True
        return (before is not None and self._confident(before)
                and motion_confirms(before.estimate, after.estimate, action, collided, self.config))

    def _visit(self, pose: PlanarPose) -> int:
        cell = (math.floor(pose.x / self.config.visit_cell_m), math.floor(pose.y / self.config.visit_cell_m))
        self._visits[cell] = self._visits.get(cell, 0) + 1
        return self._visits[cell]

    def _draw_start(self, data: SceneData) -> PlanarPose:
        c, rng = self.config, self.np_random
        if c.start == "test":
            starts = scene_test_starts(str(data.root))
            return starts[int(rng.integers(len(starts)))]
        hard = c.start == "hard" or (c.start == "mixed" and rng.random() < c.hard_start_fraction)
        cells = data.hard_xy if hard and len(data.hard_xy) else data.free_xy
        while True:  # jitter within the cell; stay on free space (a cell centre is free, so this ends)
            xy = cells[int(rng.integers(len(cells)))] + (rng.random(2) - 0.5) * data.tmap.resolution
            yaw = float(rng.uniform(0.0, 2.0 * math.pi))
            if data.tmap.is_free(xy[None])[0]:
                return PlanarPose(float(xy[0]), float(xy[1]), yaw)

    def _info(self, collided: bool) -> dict[str, Any]:
        p, pose, c = self._perception, self._pose, self.config
        assert p is not None and pose is not None and self._scene is not None
        truth = world_from_cam_planar(pose)
        est = p.estimate
        err_deg, err_cm = pose_error(est, truth) if est is not None else (math.inf, math.inf)
        info = {
            "scene": self._scene.scene_id,
            "step": self._steps,
            "pose": np.array([pose.x, pose.y, pose.yaw]),
            "estimate": None if est is None else est.copy(),
            "n_hypotheses": len(p.hypotheses),
            "error_deg": float(err_deg),
            "error_cm": float(err_cm),
            "success": bool(err_deg < c.success_deg and err_cm < c.success_cm),
            "cu_deg": p.cu_deg,
            "cu_cm": p.cu_cm,
            "confident": self._stop,  # the stop rule's verdict (EnvConfig.stop_rule)
            "frame_confident": self._confident(p),  # its per-frame rule's on this frame alone
            "collided": collided,
        }
        if p.lattice_index is not None:
            info["lattice_index"] = p.lattice_index
        return info

    def _observe(self, last_action: int | None = None, collided: bool = False) -> dict[str, np.ndarray]:
        p = self._perception
        assert p is not None
        return self._observer.observe(p.estimate, p.points_cam, p.cu_deg, p.cu_cm, last_action, collided)

    def scene_maps(self) -> SceneMaps:
        """The static maps of the current episode's scene (window, U_cd, points)."""
        if self._scene is None:
            raise RuntimeError("scene_maps before reset")
        return scene_maps(str(self._scene.root), self.config.observation, self.config.hard_start_distance_m,
                          self.config.hard_start_ucd)

    # ---------------------------------------------------------------- gym API

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        # RANSAC draws from a child generator: the motion noise then follows the same sequence in the live
        # and the cached mode, so the same actions from the same start give the same true trajectory.
        self._perception_rng = np.random.default_rng(int(self.np_random.integers(2 ** 63)))
        options = dict(options or {})
        index = reset_scene_index(options, [d.scene_id for d in self._data], self.np_random, self.scene_dirs)
        self._scene = data = self._data[index]
        self._observer.reset(scene_maps(str(data.root), self.config.observation, self.config.hard_start_distance_m,
                                        self.config.hard_start_ucd))
        pose = reset_start(options, data.tmap, data.scene_id)
        if pose is not None:
            self._lattice_read = set()
            perception = self._perceive(pose)
        else:
            for _ in range(self.config.start_retries + 1):
                pose = self._draw_start(data)
                self._lattice_read = set()  # a start drawn again begins another episode
                perception = self._perceive(pose)
                if not self._confident(perception):
                    break
        self._pose, self._perception = pose, perception
        self._stop = self._stops(None, perception, None, False)
        self._steps = 0
        self._visits = {}
        self._visit(pose)
        return self._observe(), self._info(collided=False)

    def step(self, action):
        if self._pose is None:
            raise RuntimeError("step before reset")
        c = self.config
        action = int(action)
        if not self.action_space.contains(action):
            raise ValueError(f"action must be 0, 1 or 2 ({', '.join(ACTION_NAMES)}), got {action}")
        assert self._scene is not None
        self._pose, collided = execute(self._pose, action, self._scene.tmap, c.motion, self.np_random)
        self._steps += 1
        before, self._perception = self._perception, self._perceive(self._pose)
        self._stop = self._stops(before, self._perception, action, collided)
        visits = self._visit(self._pose)
        reward = c.slack_reward + (c.exploration_reward / visits if c.exploration_reward else 0.0)
        terminated = self._stop
        truncated = not terminated and self._steps >= c.max_steps
        info = self._info(collided)
        if terminated:
            reward += c.success_reward if info["success"] else -c.false_stop_penalty
        return self._observe(action, collided), float(reward), terminated, truncated, info

    def render(self):
        """rgb_array: the top view (U_cd grey, off-map black, truth red, estimate green), 4x upscaled."""
        if self.render_mode is None or self._scene is None:
            return None
        maps = scene_maps(str(self._scene.root), self.config.observation, self.config.hard_start_distance_m,
                          self.config.hard_start_ucd)
        grey = np.where(maps.traversable, 255 - 200 * np.clip(maps.u_cd, 0, 1), 0).astype(np.uint8)
        img = np.repeat(grey[..., None], 3, axis=-1)
        assert self._pose is not None and self._perception is not None
        r, col = maps.window.world_to_cell(np.array([[self._pose.x, self._pose.y]]))[0]
        img[r, col] = (255, 0, 0)
        if self._perception.estimate is not None:
            r, col = maps.window.world_to_cell(self._perception.estimate[None, :2, 3])[0]
            img[r, col] = (0, 200, 0)
        return np.kron(img, np.ones((4, 4, 1), np.uint8))
