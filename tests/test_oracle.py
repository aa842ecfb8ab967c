"""The oracle ceiling (eval/oracle.py): its perception is the environment's, its plans replay, they are shortest,
wrong stops end them, and the report shows it beside the methods, never as one."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from aclkit.conventions import PlanarPose
from aclkit.uncertainty_format import read_test_starts
from eval import methods as M
from eval.oracle import (ORACLE_NAME, LatticeVerdicts, OracleConfig, noise_free, plan, replay, scene_ceiling)
from policy.agent.env import ActiveLocalizationEnv, EnvConfig, scene_data
from policy.fixtures import oracle_scene as O


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return O.build_oracle_scene(tmp_path_factory.mktemp("oracle") / "oracle-test-00", test_starts=6)


def test_the_verdicts_are_the_environments_pose_for_pose(scene):
    config = EnvConfig()
    verdicts = LatticeVerdicts(scene, config)
    env = ActiveLocalizationEnv([scene], config, start="uniform")
    data = scene_data(str(scene), config.hard_start_distance_m, config.hard_start_ucd)
    rng = np.random.default_rng(3)
    poses = []
    while len(poses) < 150:
        xy = data.free_xy[rng.integers(len(data.free_xy))] + rng.uniform(-0.02, 0.02, 2)
        if data.tmap.is_free(xy[None])[0]:
            poses.append(PlanarPose(float(xy[0]), float(xy[1]), float(rng.uniform(0, 2 * math.pi))))
    stops, correct = verdicts.verdicts(np.array([p.x for p in poses]), np.array([p.y for p in poses]),
                                       np.array([p.yaw for p in poses]))
    want_stop, want_correct = [], []
    for p in poses:
        _, info = env.reset(seed=0, options={"start": p})
        want_stop.append(info["confident"])
        want_correct.append(info["success"])
    assert list(stops) == want_stop and list(correct) == want_correct
    assert 0 < sum(want_correct) < len(poses) and sum(want_stop) > 0  # both kinds of pose were tried


def test_every_plan_replays_in_the_noise_free_environment_and_is_shortest(scene):
    config = noise_free(EnvConfig())
    verdicts = LatticeVerdicts(scene, config)
    tmap = scene_data(str(scene), config.hard_start_distance_m, config.hard_start_ucd).tmap
    env = ActiveLocalizationEnv([scene], config)
    starts = read_test_starts(scene)
    for start in starts[:3]:
        p = plan(verdicts, tmap, start, config)
        assert p.reached and p.ended_by == "correct-stop"
        # The fixture's localisable part is x < SPLIT_X: at least that far in forward steps of 20 cm.
        assert len(p.actions) >= math.ceil((start.x - O.SPLIT_X) / 0.2)
        ok, steps = replay(env, start, p.actions)
        assert ok and steps == len(p.actions)
        # Shortest: with one step fewer there is no plan.
        shorter = plan(verdicts, tmap, start, dataclasses.replace(config, max_steps=len(p.actions) - 1))
        assert not shorter.reached and shorter.ended_by == "no-path"


def test_a_start_where_the_stop_rule_fires_needs_no_step(scene):
    config = noise_free(EnvConfig())
    verdicts = LatticeVerdicts(scene, config)
    tmap = scene_data(str(scene), config.hard_start_distance_m, config.hard_start_ucd).tmap
    start = PlanarPose(1.0, 1.5, math.pi / 2)  # x < SPLIT_X, looking along -x at the left wall: localised
    p = plan(verdicts, tmap, start, config)
    assert p.reached and p.actions == [] and p.steps == 0


def test_a_wrong_stop_ends_the_search_there(scene, monkeypatch):
    """A pose where the stop rule fires on a wrong estimate ends the episode: the oracle never passes through it."""
    config = noise_free(EnvConfig())
    verdicts = LatticeVerdicts(scene, config)
    tmap = scene_data(str(scene), config.hard_start_distance_m, config.hard_start_ucd).tmap
    start = read_test_starts(scene)[0]
    free = plan(verdicts, tmap, start, config)
    # Make every frame of the unlocalisable part (x >= SPLIT_X) a confident wrong stop: no step can be taken
    # from the start without stopping wrongly there, and the start itself then stops wrongly.
    wrong = verdicts.lattice.positions[:, 0] >= O.SPLIT_X
    verdicts.has[wrong] = True
    verdicts.stop[wrong] = True
    blocked = plan(verdicts, tmap, start, config)
    assert free.reached and not blocked.reached and blocked.ended_by == "wrong-stop-at-start"


def test_the_scene_ceiling_counts_the_replays_and_rejects_pairwise_rules(scene):
    starts = read_test_starts(scene)
    c = scene_ceiling(scene, starts, EnvConfig(max_steps=60))
    assert c["starts"] == len(starts) and c["reached"] == len(starts) and c["accuracy"] == 100.0
    assert c["replay_disagreements"] == 0 and c["steps"] == np.mean([s["steps"] for s in c["per_start"]])
    # A tight limit cuts the long plans off, and the ceiling says so.
    short = scene_ceiling(scene, starts, EnvConfig(max_steps=min(s["steps"] for s in c["per_start"])))
    assert 0 < short["reached"] < len(starts)
    with pytest.raises(ValueError):
        LatticeVerdicts(scene, EnvConfig(stop_rule="ambiguity-motion"))
    with pytest.raises(ValueError):
        OracleConfig(key_m=0)


def test_the_oracle_is_not_a_method():
    assert ORACLE_NAME not in M.BASELINES and "oracle" not in M.BASELINES
    assert not any("oracle" in m for m in M.LABELS)
