"""ActiveLocalization-v0: the API checker, rewards and termination, collisions, noise, determinism, history.

Cached-mode tests run on the toy scene (``policy.fixtures.toy_scene``: the relocaliser's
answers are hand-written, so every expected number is known). The live-mode
tests run on the synthetic box room with its real adapted relocaliser and the
coloured-ICP camera uncertainty.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import policy
from aclkit import fileio
from aclkit import uncertainty_format as uf
from aclkit.conventions import PlanarPose
from aclkit.fileio import FormatError
from aclkit.scene_format import SceneLayout, TraversableMap
from policy.agent.env import ActiveLocalizationEnv, EnvConfig
from policy.agent.motion import FORWARD, TURN_LEFT, TURN_RIGHT, MotionConfig, execute, intended_pose, path_is_free
from policy.agent.observations import CU_KEY, MAP_KEY, MOTION_KEY, POINTS_KEY, VALID_KEY, decode_map
from policy.fixtures.toy_scene import ToyScene, write_toy_scene

NO_NOISE = dict(sigma_position_m=0.0, sigma_yaw_deg=0.0)
HEADING = 2 * math.pi / 12  # the toy lattice's heading spacing, one 30-degree turn


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    return write_toy_scene(tmp_path_factory.mktemp("toy") / "toy-room", ToyScene(no_estimate_headings=(6,)))


@pytest.fixture(scope="module")
def live_scene(tmp_path_factory):
    """The synthetic box room with hand-made U_cd / U_wd files (the live mode needs no lattice)."""
    from policy.fixtures.synthetic_scene import SyntheticRoom, write_synthetic_scene

    # A sparse basis stream (48 frames) keeps the fixture fast; these tests check the live mode's plumbing
    # and determinism, not how well it localises. (At 160 x 120 a FAST_QUERY frame has too few keypoints
    # for a RANSAC batch: never an estimate.)
    room = SyntheticRoom(scan_spacing_m=1.5, scan_headings=6)
    layout = write_synthetic_scene(tmp_path_factory.mktemp("live") / "synth-room", room)
    from aclkit.scene_format import read_traversable_map

    tmap = read_traversable_map(layout.traversable_map)
    xy = tmap.cell_to_world(np.argwhere(np.ones(tmap.shape, bool)))
    u = np.where(xy[:, 0] < 3.0, 0.2, 0.9).reshape(tmap.shape).astype(np.float32)
    uf.write_camera_driven(layout.root, np.where(tmap.free, u, -1.0).astype(np.float32))
    verts, _, _ = fileio.read_mesh_ply(layout.mesh)
    pick = np.random.default_rng(0).choice(len(verts), 4096, replace=False)
    pts = verts[pick]
    uf.write_world_driven(layout.root, np.column_stack([pts, np.where(pts[:, 0] < 3.0, 0.1, 0.9)]).astype(np.float32))
    return layout


def make(scene, **kw):
    return ActiveLocalizationEnv([scene.root], **kw)


# ------------------------------------------------------------------- registration


def test_registered_on_import_and_made_with_overrides(toy):
    assert policy.ENV_ID in gym.registry
    env = gym.make(policy.ENV_ID, scenes=[str(toy.root)], map_size=128, n_points=256, sigma_yaw_deg=0.0, max_steps=7)
    c = env.unwrapped.config
    assert c.observation.map_size == 128 and c.observation.n_points == 256
    assert c.motion.sigma_yaw_deg == 0.0 and c.max_steps == 7
    obs, info = env.reset(seed=0)
    assert obs[MAP_KEY].shape == (3, 128, 128) and obs[MAP_KEY].dtype == np.uint8
    assert obs[POINTS_KEY].shape == (256, 6) and obs[POINTS_KEY].dtype == np.float16
    assert obs in env.observation_space
    with pytest.raises(TypeError, match="unknown environment setting"):
        make(toy, map_sise=64)


def test_env_checker_passes_in_cached_mode(toy):
    check_env(gym.make(policy.ENV_ID, scenes=[str(toy.root)]).unwrapped)  # made: the checker tries render modes


def test_env_checker_passes_in_live_mode(live_scene):
    check_env(ActiveLocalizationEnv([live_scene.root], mode="live", n_points=512), skip_render_check=True)


# ------------------------------------------------------------ rewards, termination


def test_scripted_episode_rewards_and_stop_rule(toy):
    """Start two headings right of the confident heading 0: two left turns end it, with known rewards."""
    env = make(toy, **NO_NOISE)
    obs, info = env.reset(seed=0, options={"start": (2.0, 1.5, -2 * HEADING)})
    assert not info["confident"] and not info["success"]
    assert info["error_cm"] == pytest.approx(30.0, abs=1e-3)  # the toy's wrong estimate, carried to the true pose
    obs, r1, term, trunc, info = env.step(TURN_LEFT)
    assert (term, trunc) == (False, False) and r1 == pytest.approx(-0.1 + 0.1 / 2)  # same cell, visit 2
    obs, r2, term, trunc, info = env.step(TURN_LEFT)
    assert term and not trunc and r2 == pytest.approx(-0.1 + 0.1 / 3)
    assert info["confident"] and info["success"] and info["step"] == 2
    assert info["error_cm"] < 1e-3 and info["error_deg"] < 1e-3
    np.testing.assert_allclose(info["estimate"][:3, 3], [2.0, 1.5, 1.0], atol=1e-4)
    assert obs[CU_KEY].tolist() == [1.0, 1.0]


def test_exploration_reward_pays_for_new_cells_only(toy):
    env = make(toy, **NO_NOISE)
    env.reset(seed=0, options={"start": (1.3, 1.5, -math.pi / 2)})  # yaw -90 deg looks along +x
    rewards = [env.step(FORWARD)[1] for _ in range(4)]  # 20 cm steps across 40 cm cells
    assert rewards[0] == pytest.approx(-0.1 + 0.1 / 2)  # x 1.5: still in the start cell [1.2, 1.6)
    assert rewards[1] == pytest.approx(0.0)  # x 1.7: a new cell, visit 1
    assert rewards[2] == pytest.approx(-0.05)
    assert rewards[3] == pytest.approx(0.0)
    env = make(toy, exploration_reward=0.0, **NO_NOISE)
    env.reset(seed=0, options={"start": (1.3, 1.5, -math.pi / 2)})
    assert [env.step(FORWARD)[1] for _ in range(3)] == pytest.approx([-0.1] * 3)


def test_step_limit_truncates(toy):
    env = make(toy, max_steps=3, **NO_NOISE)
    env.reset(seed=0, options={"start": (2.0, 1.5, math.pi)})
    outs = [env.step(TURN_LEFT) for _ in range(3)]  # headings 7, 8, 9: never confident
    assert [o[2] for o in outs] == [False] * 3
    assert [o[3] for o in outs] == [False, False, True]
    assert not outs[-1][4]["success"]


def test_collision_leaves_the_agent_in_place_and_goes_on(toy):
    env = make(toy, **NO_NOISE)
    start = (3.5, 1.5, -math.pi / 2)  # looks along +x; free up to x < 3.6
    env.reset(seed=0, options={"start": start})
    obs, r, term, trunc, info = env.step(FORWARD)
    assert info["collided"] and not term and not trunc
    np.testing.assert_allclose(info["pose"], [3.5, 1.5, 1.5 * math.pi])
    assert r == pytest.approx(-0.1 + 0.1 / 2)  # staying counts as a visit
    obs, r, term, trunc, info = env.step(TURN_LEFT)
    assert not info["collided"]


def test_collision_test_follows_the_whole_step():
    free = np.ones((20, 20), bool)
    free[:, 10] = False  # a one-cell (5 cm) wall at x in [0.5, 0.55)
    tmap = TraversableMap(free, 0.05, (0.0, 0.0))
    a, b = PlanarPose(0.42, 0.5, -math.pi / 2), PlanarPose(0.62, 0.5, -math.pi / 2)
    assert tmap.is_free(np.array([[a.x, a.y], [b.x, b.y]])).all()  # both ends are free ...
    assert not path_is_free(tmap, a, b)  # ... but the wall lies between them
    pose, collided = execute(a, FORWARD, tmap, MotionConfig(**NO_NOISE), np.random.default_rng(0))
    assert collided and pose == a


def test_motion_noise_is_the_supplements_clipped_gaussian():
    rng = np.random.default_rng(0)
    cfg = MotionConfig()
    start = PlanarPose(0.0, 0.0, 0.0)
    fwd = np.array([[p.x, p.y] for p in (intended_pose(start, FORWARD, cfg, rng) for _ in range(4000))])
    assert abs(fwd[:, 1].mean() - 0.20) < 0.003 and abs(fwd[:, 0].mean()) < 0.003
    assert np.abs(fwd - [0.0, 0.2]).max() <= 0.10 + 1e-12  # clipped at 2 sigma
    assert 0.040 < fwd[:, 0].std() < 0.050  # a 2-sigma clipped normal keeps 88% of sigma
    yaws = np.array([math.degrees(intended_pose(start, TURN_LEFT, cfg, rng).yaw) for _ in range(4000)])
    assert abs(yaws.mean() - 30.0) < 0.3 and np.abs(yaws - 30.0).max() <= 12.0 + 1e-9
    right = math.degrees(intended_pose(start, TURN_RIGHT, MotionConfig(**NO_NOISE), rng).yaw)
    assert right == pytest.approx(330.0)
    # Every action draws the same amount of noise: the sequence does not depend on the actions taken.
    r1, r2 = np.random.default_rng(5), np.random.default_rng(5)
    intended_pose(start, FORWARD, cfg, r1)
    intended_pose(start, TURN_LEFT, cfg, r2)
    assert r1.bit_generator.state == r2.bit_generator.state


# ---------------------------------------------------------------- determinism


def run_episode(env, seed, actions, options=None):
    obs, info = env.reset(seed=seed, options=options)
    trace = [(obs, 0.0, info)]
    for a in actions:
        obs, r, term, trunc, info = env.step(a)
        trace.append((obs, r, info))
        if term or trunc:
            break
    return trace


def same(a, b) -> bool:
    from gymnasium.utils.env_checker import data_equivalence

    return all(data_equivalence(x[0], y[0], exact=True) and x[1] == y[1] and data_equivalence(x[2], y[2], exact=True)
               for x, y in zip(a, b, strict=True))


def test_same_seed_same_episode_and_different_seed_differs(toy):
    actions = [FORWARD, TURN_LEFT, FORWARD, TURN_RIGHT, FORWARD, FORWARD, TURN_LEFT] * 3
    t1 = run_episode(make(toy), 7, actions)
    t2 = run_episode(make(toy), 7, actions)
    assert same(t1, t2)
    t3 = run_episode(make(toy), 8, actions)
    assert not np.allclose(t1[0][2]["pose"], t3[0][2]["pose"])


def test_live_mode_is_deterministic_under_a_seed(live_scene):
    actions = [TURN_LEFT, FORWARD, TURN_RIGHT]
    kw = dict(mode="live", n_points=256)
    facing_texture = {"start": (1.5, 1.5, math.pi / 2)}  # in the textured half, looking at the x = 0 wall
    t1 = run_episode(ActiveLocalizationEnv([live_scene.root], **kw), 3, actions, facing_texture)
    t2 = run_episode(ActiveLocalizationEnv([live_scene.root], **kw), 3, actions, facing_texture)
    assert same(t1, t2)
    for obs, _, info in t1:  # the info and the observation agree about the estimate
        assert (info["estimate"] is None) == (obs[VALID_KEY][0] == 0.0)
        assert (info["n_hypotheses"] == 0) == (info["estimate"] is None) and info["n_hypotheses"] <= 4
    assert any(info["estimate"] is not None for _, _, info in t1)  # RANSAC ran and its draws were repeated


def test_motion_noise_is_the_same_in_both_modes_for_the_same_actions(toy, live_scene):
    """RANSAC draws from its own child generator, so the live mode's trajectory equals the cached one's."""
    actions = [FORWARD, TURN_LEFT, FORWARD, FORWARD]
    start = {"start": (1.5, 1.5, -math.pi / 2)}
    poses = {}
    for mode in ("live", "cached"):
        if mode == "live":
            env = ActiveLocalizationEnv([live_scene.root], mode="live", n_points=256, max_steps=10)
        else:  # the synthetic room has no lattice: the toy room's (free there too) shows the same noise
            env = ActiveLocalizationEnv([toy.root], mode="cached", n_points=256, max_steps=10)
        env.reset(seed=11, options=start)
        poses[mode] = [env.step(a)[4]["pose"] for a in actions]
    np.testing.assert_allclose(poses["live"], poses["cached"])


# --------------------------------------------------------------------- history


def test_history_is_reset_every_episode(toy):
    env = make(toy)
    obs, _ = env.reset(seed=1)
    for _ in range(8):
        obs, r, term, trunc, info = env.step(FORWARD)
    hist = decode_map(obs[MAP_KEY])[2]
    trav = decode_map(obs[MAP_KEY])[0] >= 0
    assert hist[trav].min() < 0.05  # the last positions are on the map ...
    obs, _ = env.reset(seed=2)
    hist = decode_map(obs[MAP_KEY])[2]
    assert np.all(hist[trav] == 1.0)  # ... and gone after a reset: no earlier frames
    assert np.all(obs[POINTS_KEY][:, 5] == 0)


def test_observation_channels(toy):
    env = make(toy, **NO_NOISE)
    obs, info = env.reset(seed=0, options={"start": (2.0, 1.5, 0.0)})  # confident heading: exact estimate
    m = decode_map(obs[MAP_KEY])
    off = m[0] < 0
    assert off.any() and np.all(m[:, off] == -1.0)  # off the traversable area: -1 in every channel
    maps = env.scene_maps()
    r, c = maps.window.world_to_cell(np.array([[2.0, 1.5]]))[0]
    assert m[1, r, c] == 0.0 and m[1][~off].max() > 0.2  # distance map centred on the estimate
    assert np.all(m[2][~off] == 1.0)  # no history yet
    pts = obs[POINTS_KEY].astype(np.float32)
    hit = pts[:, 4] == 1
    assert hit.any() and not hit.all()
    # Hit points lie in front of the camera: looking along +y from y = 1.5, hits have y above the camera.
    xyz = maps.xyz
    assert np.all(xyz[hit, 1] > 1.5 - 0.1)
    obs, *_ = env.step(TURN_LEFT)
    assert np.all(obs[POINTS_KEY][:, 5].astype(np.float32)[hit] == pytest.approx(1 / 5, abs=1e-3))


def test_a_frame_without_estimate_is_handled(toy):
    env = make(toy, **NO_NOISE)
    obs, info = env.reset(seed=0, options={"start": (2.0, 1.5, math.pi)})  # heading 6: the toy gives nothing
    assert info["estimate"] is None and info["n_hypotheses"] == 0
    assert info["error_cm"] == math.inf and not info["success"] and not info["confident"]
    assert obs[VALID_KEY][0] == 0.0 and obs[CU_KEY].tolist() == [100.0, 100.0]
    m = decode_map(obs[MAP_KEY])
    assert np.all(m[1][m[0] >= 0] == 1.0)  # no position to draw
    assert np.all(obs[POINTS_KEY][:, 4] == 0)
    obs, r, term, trunc, info = env.step(TURN_LEFT)
    assert info["estimate"] is not None and obs[VALID_KEY][0] == 1.0
    assert obs in env.observation_space


def test_motion_feedback_shows_the_last_action_and_its_collision(toy):
    env = make(toy, motion_feedback=True, **NO_NOISE)
    obs, _ = env.reset(seed=0, options={"start": (3.5, 1.5, -math.pi / 2)})  # facing a wall 0.1 m ahead
    assert obs in env.observation_space
    np.testing.assert_array_equal(obs[MOTION_KEY], [0, 0, 0, 0])  # no action yet
    obs, *_ = env.step(FORWARD)
    np.testing.assert_array_equal(obs[MOTION_KEY], [1, 0, 0, 1])  # forward, blocked
    obs, *_ = env.step(TURN_LEFT)
    np.testing.assert_array_equal(obs[MOTION_KEY], [0, 1, 0, 0])
    obs, *_ = env.step(TURN_RIGHT)
    np.testing.assert_array_equal(obs[MOTION_KEY], [0, 0, 1, 0])
    obs, _ = env.reset(seed=1)
    np.testing.assert_array_equal(obs[MOTION_KEY], [0, 0, 0, 0])  # a new episode forgets the last one
    check_env(env, skip_render_check=True)
    assert MOTION_KEY not in make(toy).reset(seed=0)[0]  # off by default: the paper's observation


def test_ablation_switches(toy):
    env = make(toy, use_camera_map=False)
    obs, _ = env.reset(seed=0)
    assert MAP_KEY not in obs and POINTS_KEY in obs and obs in env.observation_space
    env = make(toy, use_world_map=False)
    obs, _ = env.reset(seed=0)
    assert POINTS_KEY not in obs and MAP_KEY in obs
    with pytest.raises(ValueError):
        make(toy, use_world_map=False, use_camera_map=False)


def test_starts(toy):
    env = make(toy, start="test")
    starts = {(round(p.x, 4), round(p.y, 4)) for p in uf.read_test_starts(toy.root)}
    for seed in range(5):
        _, info = env.reset(seed=seed)
        assert (round(info["pose"][0], 4), round(info["pose"][1], 4)) in starts
    env = make(toy, start="uniform")
    for seed in range(20):  # drawn starts where the stop rule already fires are drawn again
        _, info = env.reset(seed=seed)
        assert not info["confident"]
    with pytest.raises(ValueError, match="not on a free cell"):
        env.reset(seed=0, options={"start": (0.1, 0.1, 0.0)})


def test_bad_scene_folders_are_named(toy, tmp_path):
    with pytest.raises(FormatError, match="scene folder not found"):
        ActiveLocalizationEnv([tmp_path / "nope"])
    broken = tmp_path / "broken"
    import shutil

    shutil.copytree(toy.root, broken)
    (SceneLayout(broken).uncertainty / "lattice.npz").unlink()
    with pytest.raises(FormatError, match="lattice.npz"):
        ActiveLocalizationEnv([broken])
    env = make(toy)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(3)
    with pytest.raises(ValueError):
        EnvConfig(mode="fast")


def test_optional_terminal_rewards_for_true_and_false_stops(toy, tmp_path):
    env = make(toy, success_reward=1.0, false_stop_penalty=2.0, **NO_NOISE)
    env.reset(seed=0, options={"start": (2.0, 1.5, -HEADING)})
    _, r, term, _, info = env.step(TURN_LEFT)
    assert term and info["success"] and r == pytest.approx(-0.1 + 0.1 / 2 + 1.0)
    # A false positive: the camera uncertainty says "within 5 / 5" but the estimate is 30 cm off.
    lying = write_toy_scene(tmp_path / "lying", ToyScene(wrong_cu=(1.0, 1.0), confident_headings=()))
    env = ActiveLocalizationEnv([lying.root], success_reward=1.0, false_stop_penalty=2.0, start_retries=0, **NO_NOISE)
    env.reset(seed=0, options={"start": (2.0, 1.5, 0.0)})
    _, r, term, _, info = env.step(TURN_LEFT)
    assert term and not info["success"] and r == pytest.approx(-0.1 + 0.1 / 2 - 2.0)


# ---------------------------------------------------------------- stop rules beyond the paper's


def with_stop_evidence(toy_layout, root, rival_separation_cm: float):
    """A copy of the toy scene whose lattice holds stop-rule evidence: every frame a candidate of the paper's
    rule gets a second hypothesis 3 m away that passes the ICP check too, ``rival_separation_cm`` from it."""
    import shutil

    shutil.copytree(toy_layout.root, root)
    lat = uf.read_lattice(root)
    n, k = lat.n_hypotheses.shape
    measured = (lat.cu_deg < 20) & (lat.cu_cm < 20)
    rival = np.full((n, k, uf.MAX_HYPOTHESES - 1), np.nan, np.float32)
    has = measured & (lat.n_hypotheses == 1)
    lat.hypotheses[has, 1] = lat.hypotheses[has, 0]
    lat.hypotheses[has, 1, 1, 3] += 3.0
    lat.n_hypotheses[has] = 2
    ones = np.ones((n, k), np.float32)

    def rivals(value):
        a = rival.copy()
        a[has, 0] = value
        return a

    lat.stop = uf.LatticeStopEvidence(20.0, ones, ones.copy(), np.where(measured, lat.cu_deg, np.nan),
                                      np.where(measured, lat.cu_cm, np.nan), rivals(1.0), rivals(1.0), rivals(0.95),
                                      rivals(0.0), rivals(rival_separation_cm))
    uf.write_lattice(root, lat, {"generator": "test_env.with_stop_evidence"})
    return SceneLayout(root)


def test_stop_rule_choice_in_cached_mode(toy, tmp_path):
    start = {"start": (2.0, 1.5, -2 * HEADING)}  # two left turns reach the confident heading 0

    def two_turns(layout, rule):
        env = ActiveLocalizationEnv([layout.root], stop_rule=rule, **NO_NOISE)
        env.reset(seed=0, options=start)
        env.step(TURN_LEFT)
        return env.step(TURN_LEFT)

    # A lattice without stop-rule evidence (as version 1 wrote them): only the paper's rule can be replayed.
    import dataclasses
    import shutil

    old = tmp_path / "old-lattice"
    shutil.copytree(toy.root, old)
    uf.write_lattice(old, dataclasses.replace(uf.read_lattice(old), stop=None), {"generator": "no evidence"})
    with pytest.raises(FormatError, match="lattice.npz.*stop-rule evidence"):
        ActiveLocalizationEnv([old], stop_rule="ambiguity")
    _, _, term, _, info = two_turns(SceneLayout(old), "paper")
    assert term and info["confident"]
    ambiguous = with_stop_evidence(toy, tmp_path / "ambiguous", rival_separation_cm=300.0)
    _, _, term, _, info = two_turns(ambiguous, "paper")
    assert term and info["confident"] and info["n_hypotheses"] == 2
    _, _, term, _, info = two_turns(ambiguous, "ambiguity")  # a rival 3 m away explains the frame as well
    assert not term and not info["confident"] and info["cu_cm"] == 1.0
    same_pose = with_stop_evidence(toy, tmp_path / "same-pose", rival_separation_cm=3.0)
    _, _, term, _, info = two_turns(same_pose, "ambiguity")  # the other hypothesis lands on the same pose
    assert term and info["confident"] and info["success"]
    _, _, term, _, _ = two_turns(same_pose, "checked")  # overlaps of 1: the overlap check passes
    assert term
    with pytest.raises(ValueError, match="stop_rule"):
        EnvConfig(stop_rule="magic")
    with pytest.raises(FormatError, match="measured below 20"):
        ActiveLocalizationEnv([same_pose.root], stop_rule="ambiguity", stop_cm=25.0)
    # Evidence gated on a larger reference overlap than the rule asks cannot serve it (nor can it the
    # rule's candidates with overlaps between the two).
    gated = tmp_path / "gated"
    shutil.copytree(same_pose.root, gated)
    lat = uf.read_lattice(gated)
    lat.stop.measured_min_overlap = 0.9
    uf.write_lattice(gated, lat, {"generator": "gated above the ambiguity rule's overlap"})
    with pytest.raises(FormatError, match="reference overlap is at least 0.9 only"):
        ActiveLocalizationEnv([gated], stop_rule="ambiguity")
    _, _, term, _, _ = two_turns(SceneLayout(gated), "checked")  # reads no extra evidence: served
    assert term


def test_stop_rule_names_match_the_rules():
    from policy.camera_uncertainty import stop_rules as cu
    from policy.agent.env import FRAME_RULES, STOP_RULES

    assert set(FRAME_RULES) == set(STOP_RULES) and set(FRAME_RULES.values()) == set(cu.STOP_RULES)
    assert all(FRAME_RULES[name] == name for name in cu.STOP_RULES)  # a per-frame rule is its own frame rule


def test_executed_motion_stays_within_its_bounds():
    from policy.agent.motion import motion_bounds, relative_motion

    rng = np.random.default_rng(1)
    for cfg in (MotionConfig(), MotionConfig(clip_sigmas=0.0)):
        start = PlanarPose(1.0, 2.0, 0.7)
        for action in (FORWARD, TURN_LEFT, TURN_RIGHT):
            (f0, l0, y0), pos_m, yaw_rad = motion_bounds(action, False, cfg)
            moves = np.array([relative_motion(start, intended_pose(start, action, cfg, rng)) for _ in range(3000)])
            pos = np.hypot(moves[:, 0] - f0, moves[:, 1] - l0)
            yaw = np.abs(np.remainder(moves[:, 2] - y0 + np.pi, 2 * np.pi) - np.pi)
            inside = (pos <= pos_m + 1e-9) & (yaw <= yaw_rad + 1e-9)
            # Clipped noise never leaves the bound; unclipped noise rarely does (3 sigma per axis).
            assert inside.all() if cfg.clip_sigmas else inside.mean() > 0.99, (cfg, action, inside.mean())
            assert pos.max() >= 0.5 * pos_m and yaw.max() >= 0.5 * yaw_rad  # and the bound is not loose
    assert motion_bounds(FORWARD, True, MotionConfig()) == ((0.0, 0.0, 0.0), 0.0, 0.0)  # a blocked step
    assert relative_motion(PlanarPose(0, 0, 0), PlanarPose(-0.1, 0.2, 0.5)) == pytest.approx((0.2, 0.1, 0.5))


def test_ambiguity_motion_rule_stops_on_two_frames_the_action_explains(toy, tmp_path):
    from policy.agent.motion import motion_confirms

    env = make(toy, stop_rule="ambiguity-motion", **NO_NOISE)
    _, info = env.reset(seed=0, options={"start": (2.0, 1.0, 0.0)})  # heading 0 localises exactly
    assert not info["confident"] and info["frame_confident"]  # "ambiguity" alone stops here; this rule needs two
    _, _, term, _, info = env.step(FORWARD)
    assert term and info["confident"] and info["success"] and info["step"] == 1
    # Twins: every frame "localises" with a small camera uncertainty but 30 cm off along x, except
    # heading 1, whose twin lies 30 cm the other way. The constant offset moves with the agent (the rule
    # cannot tell that twin from the truth); the jump to heading 1's twin the turn does not explain.
    lying = write_toy_scene(tmp_path / "lying", ToyScene(wrong_cu=(1.0, 1.0), confident_headings=()))
    lat = uf.read_lattice(lying.root)
    lat.hypotheses[:, 1, 0, 0, 3] -= 0.6
    uf.write_lattice(lying.root, lat, {"generator": "test: heading 1's twin on the other side"})
    env = ActiveLocalizationEnv([lying.root], stop_rule="ambiguity-motion", start_retries=0, **NO_NOISE)
    _, info = env.reset(seed=0, options={"start": (2.0, 1.0, 0.0)})
    assert not info["confident"]
    for action in (TURN_LEFT, TURN_RIGHT):  # 0 -> 1 -> 0: each step jumps 60 cm between twins
        _, _, term, _, info = env.step(action)
        assert not term and not info["confident"]
    _, _, term, _, info = env.step(FORWARD)  # heading 0's twin both times, 20 cm apart: explained
    assert term and info["confident"] and not info["success"]
    env = ActiveLocalizationEnv([lying.root], stop_rule="ambiguity", start_retries=0, **NO_NOISE)
    _, info = env.reset(seed=0, options={"start": (2.0, 1.0, 0.0)})
    assert info["confident"]  # the per-frame rule takes the first twin
    # Tolerances: the action's noise bound plus each estimate's own 5 cm / 5 deg.
    from aclkit.conventions import world_from_cam_planar

    cfg, a = EnvConfig(stop_rule="ambiguity-motion"), PlanarPose(1.0, 1.0, 0.3)
    pose = lambda p: world_from_cam_planar(p)  # noqa: E731
    assert motion_confirms(pose(a), pose(a.forward(0.2 + 0.14 + 0.09)), FORWARD, False, cfg)
    assert not motion_confirms(pose(a), pose(a.forward(0.2 + 0.14 + 0.11)), FORWARD, False, cfg)
    assert motion_confirms(pose(a), pose(a.turn(math.radians(30 + 21.9))), TURN_LEFT, False, cfg)
    assert not motion_confirms(pose(a), pose(a.turn(math.radians(30 + 22.1))), TURN_LEFT, False, cfg)
    assert not motion_confirms(pose(a), pose(a.turn(math.radians(30))), TURN_RIGHT, False, cfg)
    assert not motion_confirms(pose(a), pose(a.forward(0.2)), FORWARD, True, cfg)  # blocked: it did not move


def test_ambiguity_rule_in_live_mode(live_scene):
    kw = dict(mode="live", n_points=256, start_retries=0)
    facing_texture = {"start": (1.5, 1.5, math.pi / 2)}
    paper = run_episode(ActiveLocalizationEnv([live_scene.root], **kw), 3, [TURN_LEFT, TURN_RIGHT], facing_texture)
    ours = run_episode(ActiveLocalizationEnv([live_scene.root], stop_rule="ambiguity", **kw), 3,
                       [TURN_LEFT, TURN_RIGHT], facing_texture)
    for (_, _, a), (_, _, b) in zip(paper, ours):  # same estimates and U_cu; ours confident only where the paper's is
        assert a["n_hypotheses"] == b["n_hypotheses"] and (a["cu_cm"], a["cu_deg"]) == (b["cu_cm"], b["cu_deg"])
        assert b["confident"] <= a["confident"]


def test_cached_versus_live_agreement_compares_per_frame_verdicts(toy):
    """policy.agent.compare's per-step agreement replays single frames: under a two-frame rule it must compare the
    per-frame verdicts, or every confident start frame would count as a disagreement."""
    from policy.agent.compare import RandomAgent, run_agents, step_agreement

    cfg = EnvConfig(stop_rule="ambiguity-motion", max_steps=15)
    eps = run_agents([str(toy.root)], [RandomAgent()], cfg, per_scene=6, keep_trace=True, progress=False)["random"]
    assert any(s["frame_confident"] and not s["confident"] for e in eps for s in e.trace)  # the rules differ
    agreement = step_agreement([str(toy.root)], eps, cfg)["cached_vs_live"]
    assert agreement["steps"] > 6 and agreement["stop_rule_agreement"] == 1.0  # same cache: the same verdicts


# ------------------------------------------------------------------- the fast paths (issue 25)


def test_the_static_point_hitter_finds_exactly_the_hits_of_point_hits():
    from policy.agent.observations import PointHitter, point_hits

    rng = np.random.default_rng(5)
    scene_pts = rng.uniform(0, 3, (300, 3))
    scene_pts[:40] = scene_pts[40:80] + rng.normal(0, 0.02, (40, 3))  # clusters: several scene points per ball
    for radius in (0.05, 0.1, 0.3):
        hitter = PointHitter(scene_pts, radius)
        for _ in range(5):
            frame = rng.uniform(-0.5, 3.5, (2000, 3))
            # Points at exactly the radius and just inside it from some scene points (the strict "< radius").
            d = rng.normal(size=(50, 3))
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            frame = np.vstack([frame, scene_pts[:50] + radius * d, scene_pts[50:100] + 0.999 * radius * d])
            np.testing.assert_array_equal(hitter(frame), point_hits(scene_pts, frame, radius))
        assert not hitter(np.zeros((0, 3))).any()
        # The voxel filter is conservative: every frame point within the radius of a scene point passes it.
        near = point_hits(frame, scene_pts, radius)  # frame points near some scene point
        assert hitter.candidates(frame)[near].all()


def test_the_cached_distance_maps_are_the_plain_ones(toy):
    env = make(toy)
    env.reset(seed=0)
    m = env.scene_maps()

    def plain(positions):
        rc = m.window.world_to_cell(np.array(positions))
        anchors = m.centres[rc[:, 0], rc[:, 1]]
        d = np.full(m.u_cd.shape, np.inf)
        for a in anchors:
            d = np.minimum(d, np.hypot(m.centres[..., 0] - a[0], m.centres[..., 1] - a[1]))
        return np.clip(d / m.window.side_m, 0.0, 1.0).astype(np.float32)

    rng = np.random.default_rng(0)
    for n in (1, 3, 5, 5):
        pos = [rng.uniform(0, 4, 2) for _ in range(n)]
        for _ in range(2):  # the second time from the cache
            np.testing.assert_array_equal(m.distance_map(pos), plain(pos))
    assert m.distance_map([]).min() == 1.0


def test_the_depth_only_render_is_the_frames_depth(toy):
    from policy.agent.env import fast_renderer, hit_intrinsics, scene_data
    from aclkit.conventions import world_from_cam_planar

    c = EnvConfig()
    data = scene_data(str(toy.root), c.hard_start_distance_m, c.hard_start_ucd)
    r = fast_renderer(str(data.root), hit_intrinsics(data.intr, c.observation.hit_frame_width))
    for yaw in (0.0, 1.0, 2.5, 4.0):
        pose = world_from_cam_planar(PlanarPose(1.5, 1.2, yaw))
        depth = r.render_depth(pose)
        np.testing.assert_array_equal(depth, r.render(pose).depth)
        assert depth.dtype == np.float32 and (depth > 0).any()
