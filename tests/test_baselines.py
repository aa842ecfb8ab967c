"""Scene-descent as the paper's code runs it (re-planning) and Camera-descent's look-ahead (noisy trials, walls).

Every scene here is the oracle fixture (``policy.fixtures.oracle_scene``: a 6 x 3 m room whose left part,
x < 2.5 m, localises exactly and whose right part answers 30 cm / 10 deg off with a failed ICP) with a few
lattice entries rewritten on purpose, each explained where it is built. Cached mode only; each scene folder is
new, so the environment's per-process caches never serve a stale lattice.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from aclkit import uncertainty_format as uf
from aclkit.conventions import PlanarPose, pose_error, world_from_cam_planar
from aclkit.scene_format import read_traversable_map, SceneLayout
from eval import protocol as P
from eval.baselines import CameraDescent, DescentConfig, LookAhead, SceneDescent, SceneDescentConfig
from eval.episodes import Episode
from policy.agent.motion import FORWARD, TURN_LEFT, TURN_RIGHT
from policy.fixtures.oracle_scene import SPLIT_X, build_oracle_scene, oracle_lattice

STEP_LIMIT = 40
# The wall fixture: a node next to the right wall (free space ends at x = 5.7 m), facing it (yaw 270 deg looks
# along +x), so every forward step from it, with any clipped noise (+-10 cm), ends in the wall.
WALL_XY, WALL_HEADING = (5.625, 1.875), 9
# The twin fixture: a start in the right part facing away from the localisable part (yaw 270 deg looks along +x),
# so that the turns towards the path continue the turn the agent makes when its estimate says it has arrived.
TWIN_START_XY, TWIN_START_HEADING = (4.125, 2.375), 9


def _rewrite(root: Path, entries: dict[tuple[float, float, int], tuple[PlanarPose, float]]) -> None:
    """Replace lattice entries of the oracle scene at ``root``: (node x, y, heading) -> (hypothesis 0, U_cu).

    The error arrays follow the new hypotheses; U_cd is unchanged as long as no entry becomes a success.
    """
    tmap = read_traversable_map(SceneLayout(root).traversable_map)
    lat = oracle_lattice(tmap)
    for (x, y, k), (hyp, cu) in entries.items():
        node = int(np.argmin(np.hypot(*(lat.positions - [x, y]).T)))
        assert np.allclose(lat.positions[node], [x, y]) and not lat.success()[node, k]
        truth = world_from_cam_planar(PlanarPose(x, y, float(lat.headings[k])))
        h = world_from_cam_planar(hyp)
        lat.hypotheses[node, k, 0] = h
        lat.error_deg[node, k], lat.error_cm[node, k] = pose_error(h, truth)
        assert not (lat.error_cm[node, k] < 5 and lat.error_deg[node, k] < 5)
        lat.cu_deg[node, k] = lat.cu_cm[node, k] = cu
    lat.stop = uf.single_hypothesis_stop_evidence(lat.n_hypotheses, lat.cu_deg, lat.cu_cm)
    uf.write_lattice(root, lat, {"oracle": True, "rewritten": len(entries)})


@pytest.fixture(scope="module")
def twin_scene(tmp_path_factory) -> Path:
    """The start frame's estimate is a *twin*: the relocaliser places the agent deep inside the localisable
    region (as a repeated room would), 3 m from the truth, with a failed ICP (so the stop rule does not fire).
    Every other frame of the start node (the oracle's rule) is roughly right (30 cm / 10 deg off)."""
    root = build_oracle_scene(tmp_path_factory.mktemp("twin") / "twin-00", test_starts=2)
    u_cd, grid = uf.read_camera_driven(root)
    x, y = TWIN_START_XY
    yaw = math.radians(30 * TWIN_START_HEADING)
    # The twin position: the most localisable traversable cell of the left part.
    rc = np.argwhere((u_cd >= 0) & (u_cd == u_cd[u_cd >= 0].min()))
    twin_xy = grid.cell_to_world(rc)[0]
    assert twin_xy[0] < SPLIT_X
    _rewrite(root, {(x, y, TWIN_START_HEADING): (PlanarPose(float(twin_xy[0]), float(twin_xy[1]), yaw), uf.CU_NONE)})
    return root


@pytest.fixture(scope="module")
def wall_scene(tmp_path_factory) -> Path:
    """Facing the wall at ``WALL_XY``, the relocaliser is 8 cm off with a camera uncertainty of 10 / 10 (score
    2: not confident); the turns from there see the oracle's failed ICP (100 / 100, score 20). So the current
    view beats both turns, and a look-ahead that scores the blocked forward step as "stay" pushes into the wall
    for ever (the wall loop of the issue)."""
    root = build_oracle_scene(tmp_path_factory.mktemp("wall") / "wall-00", test_starts=2)
    x, y = WALL_XY
    yaw = math.radians(30 * WALL_HEADING)
    _rewrite(root, {(x, y, WALL_HEADING): (PlanarPose(x - 0.08, y, yaw), 10.0)})
    return root


def _env(root: Path, method: str, max_steps: int = STEP_LIMIT):
    from policy.agent.env import ActiveLocalizationEnv

    return ActiveLocalizationEnv([root], config=P.env_config(P.EvalConfig(max_steps=max_steps), method))


def _episode(env, policy, root: Path, start: PlanarPose, seed: int = 0) -> Episode:
    return P.run_episode(env, policy, Path(root).name, 0, start, seed, P.EvalConfig().thresholds)


def _comparable(e: Episode) -> str:
    return json.dumps({k: v for k, v in e.to_json().items() if k not in ("wall_s", "cpu_s")})


# ------------------------------------------------------------------ Scene-descent


def test_replanning_scene_descent_recovers_from_a_wrong_first_estimate(twin_scene):
    """Plan once from the twin estimate: the path is already at its end, the agent stops at step 0 with an
    estimate 3 m off. Re-planning: in the goal region by its estimate it turns in place, the next frame's
    estimate is roughly right, the new path leads into the localisable part and the stop rule ends the
    episode on a correct estimate."""
    start = PlanarPose(*TWIN_START_XY, math.radians(30 * TWIN_START_HEADING))
    env = _env(twin_scene, "scene-descent")
    once = _episode(env, SceneDescent(SceneDescentConfig(replan=False)), twin_scene, start)
    assert once.method == "scene-descent-plan-once"
    assert once.end_reason == "policy-stop" and once.n_steps == 0 and not once.success
    assert once.extra["path_m"] == 0.0 and once.steps[0].error_cm > 200

    again = _episode(env, SceneDescent(), twin_scene, start)
    assert again.method == "scene-descent"
    assert again.steps[1].action == TURN_LEFT  # in the goal region by the twin estimate: look around
    assert again.end_reason == "stop-rule" and again.success
    assert again.steps[-1].pose[0] < SPLIT_X  # it walked into the localisable part
    assert again.extra["replans"] == again.n_steps  # a plan at every step (it always had an estimate)


def test_replanning_scene_descent_never_stops_by_itself(twin_scene):
    """The episode ends by the stop rule or the step limit only. Without an estimate the agent turns in place
    and, after a full circle of turns in a row, steps forward once and looks again."""
    env = _env(twin_scene, "scene-descent")
    stored = uf.read_test_starts(twin_scene)
    for i, s in enumerate(stored):
        e = P.run_episode(env, SceneDescent(), twin_scene.name, i, s, P.episode_seed(0, twin_scene.name, i),
                          P.EvalConfig().thresholds)
        assert e.end_reason in ("stop-rule", "step-limit")
    pol = SceneDescent()
    obs, info = env.reset(seed=0, options={"start": stored[0]})
    pol.reset(env, obs, info)
    lost = {**info, "estimate": None, "collided": False}
    actions = [pol.act(obs, lost) for _ in range(14)]
    assert actions == [TURN_LEFT] * 12 + [FORWARD, TURN_LEFT]


# ------------------------------------------------------------------ Camera-descent


def _wall_start() -> PlanarPose:
    return PlanarPose(*WALL_XY, math.radians(30 * WALL_HEADING))


def test_wall_fixture_is_the_wall_loop_of_the_issue(wall_scene):
    """The precondition of the next test: the nominal forward step is blocked, and scored as "stay" (the old
    look-ahead) it would beat both turns."""
    env = _env(wall_scene, "camera-descent-t1")
    start = _wall_start()
    obs, info = env.reset(seed=0, options={"start": start})
    look = LookAhead(env, info, noisy=False)
    assert look.after(start, FORWARD) == start
    here, left, right = (look.score_at(look.after(start, a)) for a in (FORWARD, TURN_LEFT, TURN_RIGHT))
    assert here == pytest.approx(2.0) and left == right == pytest.approx(20.0)
    t = look.trial(start, FORWARD)
    assert t.blocked and t.score == math.inf


@pytest.mark.parametrize("horizon", [1, 2])
def test_camera_descent_does_not_push_into_the_wall(wall_scene, horizon):
    """From the wall fixture, t+1 and t+2 turn instead of pushing: (almost) no executed action is blocked.
    (Scoring the blocked step as "stay", every one of the STEP_LIMIT actions would be.) The greedy choice
    still cycles between the good heading and its neighbours here: the oracle has nothing better nearby."""
    env = _env(wall_scene, f"camera-descent-t{horizon}")
    pol = CameraDescent(DescentConfig(horizon=horizon))
    for seed in (0, 1):
        e = _episode(env, pol, wall_scene, _wall_start(), seed)
        assert e.end_reason == "step-limit" and e.n_steps == STEP_LIMIT
        blocked = sum(s.collided for s in e.steps)
        assert blocked <= 2, f"{blocked} of {e.n_steps} actions blocked"
        assert e.steps[1].action in (TURN_LEFT, TURN_RIGHT)
        assert e.extra["blocked_trials"] >= e.n_steps // 2  # the forward trials it refused
        assert e.lookahead_queries == (3 * e.n_steps if horizon == 1 else 9 * math.ceil(e.n_steps / 2))


def test_look_ahead_trials_carry_the_motion_noise(wall_scene):
    """A trial is a simulated execution: forward trials spread by sigma 5 cm per axis (clipped at 10 cm), turn
    trials by 6 deg in yaw (clipped at 12 deg), the environment's own motion model; noise-free on request."""
    env = _env(wall_scene, "camera-descent-t1")
    here = PlanarPose(1.5, 1.5, 0.0)  # open floor, facing +y
    obs, info = env.reset(seed=0, options={"start": here})
    look = LookAhead(env, info, np.random.default_rng(5))
    fwd = np.array([(t.pose.x, t.pose.y) for t in (look.trial(here, FORWARD) for _ in range(150))])
    d = fwd - [here.x, here.y + 0.2]
    assert np.abs(d.mean(0)).max() < 0.01 and 0.035 < d.std(0).min() and d.std(0).max() < 0.06
    assert np.abs(d).max() <= 0.1 + 1e-9
    yaws = np.array([look.trial(here, TURN_LEFT).pose.yaw for _ in range(150)])
    dy = np.degrees(np.remainder(yaws - math.radians(30) + math.pi, 2 * math.pi) - math.pi)
    assert abs(dy.mean()) < 1.0 and 4.0 < dy.std() < 7.5 and np.abs(dy).max() <= 12 + 1e-9
    exact = LookAhead(env, info, noisy=False).trial(here, FORWARD).pose
    assert (exact.x, exact.y) == pytest.approx((here.x, here.y + 0.2))


@pytest.mark.parametrize("horizon", [1, 2])
def test_noisy_camera_descent_replays_under_a_seed(wall_scene, horizon):
    """The same seed gives the same episode (trial noise and ties come from the policy's own per-episode
    generator); another seed gives other trial draws; acting draws nothing from the environment's generator,
    so the motion noise it gives every method is unchanged by the look-ahead."""
    env = _env(wall_scene, f"camera-descent-t{horizon}", max_steps=16)
    start = PlanarPose(3.875, 2.125, math.radians(90))  # in the open, facing the localisable part
    runs = [_comparable(_episode(env, CameraDescent(DescentConfig(horizon=horizon)), wall_scene, start, 3))
            for _ in range(2)]
    assert runs[0] == runs[1]
    pol = CameraDescent(DescentConfig(horizon=horizon))
    trials = []
    for seed in (3, 3, 4):
        obs, info = env.reset(seed=seed, options={"start": start})
        pol.reset(env, obs, info)
        before = env.np_random.bit_generator.state
        pol.act(obs, info)
        assert env.np_random.bit_generator.state == before
        trials.append(pol._look.trial(start, FORWARD).pose)
    assert trials[0] == trials[1] and trials[0] != trials[2]
