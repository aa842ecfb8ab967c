"""The agent's actions, their noisy execution and collisions on the traversable map.

Three discrete actions move the camera on its 1 m plane (``aclkit.conventions``
planar pose: yaw 0 looks along +y, forward by d is x -= d sin(yaw),
y += d cos(yaw)):

* ``FORWARD``: step ``forward_m`` along the heading, then Gaussian noise on x and y;
* ``TURN_LEFT`` / ``TURN_RIGHT``: turn by +/- ``turn_deg`` (left = counter-clockwise
  seen from above), then Gaussian noise on the yaw.

Defaults are the paper's main text (20 cm, 30 deg) with its supplement's noise
(sigma 5 cm on each of x and y, 6 deg on the yaw), clipped at ``clip_sigmas``
standard deviations as the corrected fork of the original code does (+-10 cm).
A forward step whose straight path leaves the free cells of the traversable map
is a collision: the agent stays where it was and the episode goes on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from aclkit.conventions import PlanarPose, planar_from_world_from_cam
from aclkit.scene_format import TraversableMap

FORWARD, TURN_LEFT, TURN_RIGHT = 0, 1, 2
ACTION_NAMES = ("forward", "turn_left", "turn_right")


@dataclass(frozen=True)
class MotionConfig:
    """Action sizes and execution noise. Metres and degrees."""

    forward_m: float = 0.20
    turn_deg: float = 30.0
    sigma_position_m: float = 0.05  # per axis, forward steps only (the supplement)
    sigma_yaw_deg: float = 6.0  # turns only (the supplement)
    clip_sigmas: float = 2.0  # noise clipped to +- this many sigmas (0: no clipping)
    # Spacing of the collision test along a forward step; None: the map's resolution.
    collision_step_m: float | None = None

    def __post_init__(self) -> None:
        for name in ("forward_m", "turn_deg"):
            if not getattr(self, name) > 0:
                raise ValueError(f"MotionConfig.{name} must be positive, got {getattr(self, name)}")
        for name in ("sigma_position_m", "sigma_yaw_deg", "clip_sigmas"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"MotionConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.collision_step_m is not None and not self.collision_step_m > 0:
            raise ValueError(f"MotionConfig.collision_step_m must be positive, got {self.collision_step_m}")


def _noise(rng: np.random.Generator, sigma: float, clip_sigmas: float, size: int) -> np.ndarray:
    n = rng.normal(0.0, 1.0, size) * sigma
    if clip_sigmas > 0:
        n = np.clip(n, -clip_sigmas * sigma, clip_sigmas * sigma)
    return n


def intended_pose(pose: PlanarPose, action: int, config: MotionConfig, rng: np.random.Generator) -> PlanarPose:
    """Where ``action`` takes the agent from ``pose``, with execution noise, ignoring obstacles.

    Always draws the same number of random numbers (two) per action, so a
    seeded episode's noise sequence does not depend on which actions were taken.
    """
    n = _noise(rng, 1.0, config.clip_sigmas, 2)  # unit noise, scaled below
    if action == FORWARD:
        moved = pose.forward(config.forward_m)
        return PlanarPose(moved.x + n[0] * config.sigma_position_m, moved.y + n[1] * config.sigma_position_m, pose.yaw)
    if action in (TURN_LEFT, TURN_RIGHT):
        sign = 1.0 if action == TURN_LEFT else -1.0
        return pose.turn(math.radians(sign * config.turn_deg + n[0] * config.sigma_yaw_deg))
    raise ValueError(f"action must be 0 (forward), 1 (turn left) or 2 (turn right), got {action!r}")


def path_is_free(tmap: TraversableMap, start: PlanarPose, end: PlanarPose, step_m: float | None = None) -> bool:
    """True when every point of the straight segment start -> end lies on a free cell.

    The segment is sampled at ``step_m`` (default: the map resolution), so a
    step cannot jump over an obstacle thinner than the step.
    """
    step = step_m or tmap.resolution
    length = math.hypot(end.x - start.x, end.y - start.y)
    n = max(1, int(math.ceil(length / step)))
    t = np.linspace(0.0, 1.0, n + 1)
    xy = np.stack([start.x + t * (end.x - start.x), start.y + t * (end.y - start.y)], axis=1)
    return bool(np.all(tmap.is_free(xy)))


def execute(pose: PlanarPose, action: int, tmap: TraversableMap, config: MotionConfig,
            rng: np.random.Generator) -> tuple[PlanarPose, bool]:
    """(new pose, collided): a blocked move leaves the agent at ``pose``; turns never collide."""
    target = intended_pose(pose, action, config, rng)
    if action != FORWARD:
        return target, False
    if path_is_free(tmap, pose, target, config.collision_step_m):
        return target, False
    return pose, True


def relative_motion(before: PlanarPose, after: PlanarPose) -> tuple[float, float, float]:
    """``after`` seen from ``before``: (metres forward, metres left, yaw change in radians, wrapped to (-pi, pi])."""
    dx, dy = after.x - before.x, after.y - before.y
    s, c = math.sin(before.yaw), math.cos(before.yaw)
    dyaw = math.remainder(after.yaw - before.yaw, 2.0 * math.pi)
    return -s * dx + c * dy, -c * dx - s * dy, dyaw


def motion_bounds(action: int, collided: bool, config: MotionConfig) -> tuple[tuple[float, float, float], float, float]:
    """What an executed action did at most: its nominal ``relative_motion`` and the radius its noise reaches.

    Returns ((forward m, left m, yaw rad), position radius m, yaw radius rad). The noise is clipped at
    ``clip_sigmas``; unclipped noise is bounded at 3 sigma (99.7 % per axis). A blocked step did not move.
    """
    bound = config.clip_sigmas if config.clip_sigmas > 0 else 3.0
    if action == FORWARD:
        if collided:
            return (0.0, 0.0, 0.0), 0.0, 0.0
        return (config.forward_m, 0.0, 0.0), math.sqrt(2.0) * bound * config.sigma_position_m, 0.0
    if action in (TURN_LEFT, TURN_RIGHT):
        sign = 1.0 if action == TURN_LEFT else -1.0
        return (0.0, 0.0, math.radians(sign * config.turn_deg)), 0.0, math.radians(bound * config.sigma_yaw_deg)
    raise ValueError(f"action must be 0 (forward), 1 (turn left) or 2 (turn right), got {action!r}")


def motion_confirms(before: np.ndarray, after: np.ndarray, action: int, collided: bool, config) -> bool:
    """Whether the executed ``action`` explains the step from the estimate ``before`` to the estimate ``after``.

    ``config`` is the environment's ``EnvConfig`` (its ``motion``, ``stop_cm`` and ``stop_deg``). Both are
    world_from_cam estimates that passed the per-frame stop rule, so each is trusted to
    ``stop_cm`` / ``stop_deg``; the action's nominal motion must then agree with theirs to within its noise
    bound (``motion_bounds``) plus twice those thresholds, in position and in yaw.
    """
    try:
        a, b = planar_from_world_from_cam(before), planar_from_world_from_cam(after)
    except ValueError:  # an estimate looking straight up or down explains nothing on the plane
        return False
    (f0, l0, y0), pos_m, yaw_rad = motion_bounds(action, collided, config.motion)
    f, left, dyaw = relative_motion(a, b)
    pos_tol = pos_m + 2.0 * config.stop_cm / 100.0
    yaw_tol = yaw_rad + 2.0 * math.radians(config.stop_deg)
    return math.hypot(f - f0, left - l0) <= pos_tol and abs(math.remainder(dyaw - y0, 2.0 * math.pi)) <= yaw_tol
