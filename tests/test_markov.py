"""Markov localisation's models on fixture scenes: holes in the map, the bump model, symmetric rooms, diagnosis.

The tracking test of the whole filter is ``tests/test_eval_protocol.py::test_markov_belief_tracks_the_truth...``.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from aclkit import fileio
from aclkit.conventions import PlanarPose
from aclkit.scene_format import SceneLayout, read_traversable_map
from aclkit.synthetic import box_room, noise_color
from eval import protocol as P
from eval.markov import (BumpModel, MarkovConfig, MarkovLocalisation, UnknownRays, _bump_probability, build_state_space,
                         scan_log_likelihood)
from policy.agent.motion import FORWARD, TURN_LEFT, MotionConfig, execute
from policy.fixtures import oracle_scene as O


@pytest.fixture(scope="module")
def pillar_scene(tmp_path_factory) -> Path:
    """The oracle fixture: a 6 x 3 m room with a pillar; its scene model is the world mesh."""
    return O.build_oracle_scene(tmp_path_factory.mktemp("markov") / "oracle-val-00", test_starts=2)


def _env(scene: Path):
    from policy.agent.env import ActiveLocalizationEnv

    return ActiveLocalizationEnv([str(scene)], config=P.env_config(P.EvalConfig(), "markov"))


def _space(scene: Path, config: MarkovConfig, mesh: str | None = None):
    layout = SceneLayout(scene)
    return build_state_space(str(scene), read_traversable_map(layout.traversable_map), O.INTR, MotionConfig(), config,
                             mesh)


def _truth_state(sp, pose: PlanarPose) -> int:
    c = int(np.argmin(np.hypot(*(sp.positions - [pose.x, pose.y]).T)))
    k = int(round(pose.yaw / (2 * np.pi / len(sp.yaws)))) % len(sp.yaws)
    return c * len(sp.yaws) + k


def test_defaults_are_the_documented_ones():
    """The val-chosen defaults (docs/markov.md): a ray through a hole in the model meets a surface beyond the
    traversable map; a bump is decided by the state's representative point. Strings (YAML, the command line)
    become the enums; a wrong one is refused by name."""
    c = MarkovConfig()
    assert (c.unknown, c.bump_model, c.cell_m, c.yaw_bins) == (UnknownRays.FREE_SPACE, BumpModel.REPRESENTATIVE,
                                                               0.20, 24)
    assert MarkovConfig(unknown="uniform", bump_model="sampled").unknown is UnknownRays.UNIFORM
    with pytest.raises(ValueError, match="MarkovConfig.unknown"):
        MarkovConfig(unknown="guess")
    with pytest.raises(ValueError, match="MarkovConfig.bump_model"):
        MarkovConfig(bump_model="guess")


def test_holes_in_the_scene_model_are_unknown_space(pillar_scene, tmp_path):
    """A scene model missing part of a wall: exactly the rays through the hole are marked unknown; every ray
    leaves the traversable map before it meets a surface (the free depth is a lower bound of the world's
    reading); with "free-space" a reading just beyond the free depth scores far better than one short of it, and
    the truth state facing the hole is no longer out-ranked by most of the room, as with "max-range"."""
    import shutil

    scene = tmp_path / "holey"
    shutil.copytree(pillar_scene, scene)
    verts, tris, cols = O._mesh()
    centre = verts[tris].mean(axis=1)
    hole = (centre[:, 1] > O.SIZE[1] - 1e-3) & (centre[:, 0] > 1.0) & (centre[:, 0] < 2.2) & (centre[:, 2] > 0.4) & (
        centre[:, 2] < 1.6)
    fileio.write_mesh_ply(SceneLayout(scene).scene_model / "mesh.ply", verts, tris[~hole], cols)

    cfg = MarkovConfig()
    sp = _space(scene, cfg)
    world = _space(scene, cfg, str(SceneLayout(scene).mesh))
    assert world.known.all() and (~sp.known).any()
    assert np.abs(world.expected[~sp.known] - cfg.max_range_m).min() > 0.5  # the world has the wall there
    assert np.allclose(sp.expected[sp.known], world.expected[sp.known], atol=0.02)
    assert (sp.free_depth <= world.expected + 0.03).all()
    assert np.median(world.expected - sp.free_depth) < 0.5  # the map's boundary runs close to the walls

    truth = PlanarPose(1.6, 2.3, 0.0)  # 0.7 m from the wall y = 3, facing it: most of the scan through the hole
    s = _truth_state(sp, truth)
    assert (~sp.known[s]).mean() > 0.5
    scan = world.expected[s].astype(np.float64)  # what the sensor reads there (the world has the wall)
    ranks = {}
    for rule in UnknownRays:
        c = dataclasses.replace(cfg, unknown=rule)
        ll = scan_log_likelihood(sp.expected, scan, c, sp.known, None, sp.free_depth, sp.beyond_free)
        ranks[rule] = float((ll > ll[s]).mean())
    U = UnknownRays
    assert ranks[U.FREE_SPACE] < 0.05 and ranks[U.UNIFORM] < ranks[U.MAX_RANGE] and ranks[U.MAX_RANGE] > 0.3, ranks
    assert ranks[U.IGNORE] < ranks[U.MAX_RANGE], ranks
    # One unknown ray: a reading 0.3 m beyond the map's boundary against one 0.5 m short of it.
    free_cfg = dataclasses.replace(cfg, unknown=U.FREE_SPACE)
    one = lambda z: scan_log_likelihood(sp.expected[s:s + 1, :1], np.array([z]), free_cfg,  # noqa: E731
                                        np.zeros((1, 1), bool), None, sp.free_depth[s:s + 1, :1], sp.beyond_free)[0]
    f = float(sp.free_depth[s, 0])
    assert one(f + 0.3) - one(f - 0.5) > 2.0 * cfg.temperature


def test_bump_model_predicts_the_environments_collisions(pillar_scene):
    """P(bump | state) sampled over the state's cell and heading bin against the environment's own collisions
    from random poses near the walls: better calibrated than the representative point's yes / no, which puts
    probability 0.05 on the observed outcome far more often."""
    motion = MotionConfig()
    tmap = read_traversable_map(SceneLayout(pillar_scene).traversable_map)
    sampled = _space(pillar_scene, MarkovConfig(bump_model=BumpModel.SAMPLED))
    point = _space(pillar_scene, MarkovConfig(bump_model=BumpModel.REPRESENTATIVE))
    p_s = np.asarray(sampled.forward_bump.diagonal())
    p_r = np.asarray(point.forward_bump.diagonal())
    rng = np.random.default_rng(0)
    free = np.argwhere(tmap.free)
    scores_s, scores_r = [], []
    while len(scores_s) < 400:
        xy = tmap.cell_to_world(free[rng.integers(len(free))][None])[0] + rng.uniform(-0.02, 0.02, 2)
        pose = PlanarPose(float(xy[0]), float(xy[1]), float(rng.uniform(0, 2 * np.pi)))
        if not tmap.is_free(np.array([[pose.x, pose.y]]))[0]:
            continue
        _, bumped = execute(pose, FORWARD, tmap, motion, rng)
        ij = np.floor((np.array([pose.x, pose.y]) - tmap.origin) / 0.2).astype(int)
        cells = np.floor((sampled.positions - tmap.origin) / 0.2).astype(int)
        c = int(np.flatnonzero((cells == ij).all(axis=1))[0])
        k = int(round(pose.yaw / (2 * np.pi / 24))) % 24
        for p, out in ((p_s, scores_s), (p_r, scores_r)):
            q = p[c * 24 + k]
            out.append(q if bumped else 1 - q)
    s, r = np.array(scores_s), np.array(scores_r)
    assert np.log(s).mean() > np.log(r).mean()
    assert (s < 0.1).mean() < 0.5 * (r < 0.1).mean()
    # Deterministic: the same state space twice.
    again = _bump_probability(tmap, sampled.positions, sampled.yaws, motion, MarkovConfig())
    assert np.array_equal(again, _bump_probability(tmap, sampled.positions, sampled.yaws, motion, MarkovConfig()))


def test_symmetric_room_keeps_both_modes(tmp_path):
    """A room symmetric under a half turn (the box without its pillar, world and model alike): turning in place
    cannot tell the two mirror poses apart, so the belief ends with its mass on the two of them and nowhere else
    (a look-alike place is a legitimate failure, as in the paper). The two do not tie: the states' representative
    points sit half a map cell off their cells' centres, which no half turn maps onto each other, and 12 tempered
    scans turn those 2.5 cm into a ratio of about 300."""
    scene = O.build_oracle_scene(tmp_path / "oracle-val-00", test_starts=2)
    verts, tris, cols = box_room(O.SIZE, spacing=0.1, color_fn=noise_color(0))
    for path in (SceneLayout(scene).mesh, SceneLayout(scene).scene_model / "mesh.ply"):
        fileio.write_mesh_ply(path, verts, tris, cols)
    env = _env(scene)
    truth = PlanarPose(1.5, 1.0, 0.3)
    mirror = (O.SIZE[0] - truth.x, O.SIZE[1] - truth.y)
    obs, info = env.reset(seed=0, options={"scene": scene.name, "start": truth})
    pol = MarkovLocalisation(MarkovConfig())
    pol.reset(env, obs, info)
    for _ in range(12):
        pol._last_action = TURN_LEFT
        obs, _, _, _, info = env.step(TURN_LEFT)
        pol.observe(obs, info)
    sp, b = pol.space, pol.belief
    x, y = info["pose"][:2]
    by_cell = b.reshape(len(sp.positions), -1).sum(axis=1)
    near_truth = by_cell[np.hypot(*(sp.positions - [x, y]).T) < 0.3].sum()
    near_mirror = by_cell[np.hypot(*(sp.positions - [O.SIZE[0] - x, O.SIZE[1] - y]).T) < 0.3].sum()
    assert near_truth + near_mirror > 0.99, (near_truth, near_mirror, mirror)
    elsewhere = by_cell * (np.hypot(*(sp.positions - [x, y]).T) >= 0.3) * (
        np.hypot(*(sp.positions - [O.SIZE[0] - x, O.SIZE[1] - y]).T) >= 0.3)
    assert near_mirror > 1e-4 and near_mirror > 100 * elsewhere.max(), (near_mirror, elsewhere.max())


def test_diagnosis_measures_a_val_variant(pillar_scene, tmp_path):
    """``python -m eval.markov_diagnosis`` on a one-scene val dataset: one episode per method, its per-step
    measures summarised; the truth-initialised variant starts with all its mass within 20 cm / 90 deg."""
    import shutil

    from eval import markov_diagnosis as D

    data = tmp_path / "data"
    shutil.copytree(pillar_scene, data / "scenes" / pillar_scene.name)
    fileio.write_yaml(data / "splits.yaml", {"train": [], "val": [pillar_scene.name], "test": []})
    D.main(["--data", str(data), "--starts", "1", "--variants", "truth:init=truth,temperature=0.25",
            "--methods", "markov", "--out", str(tmp_path / "out")])
    r = json.loads((tmp_path / "out" / "truth-markov.json").read_text())
    assert r["split"] == "val" and r["variant"]["init"] == "truth" and r["episodes"][0]["first_ok"] == 0
    assert r["summary"]["episodes"] == 1 and r["summary"]["curve_mass"][0] > 0.3
    # The ray classification: the fixture's scene model is its world mesh, so no hole and (almost) every ray
    # agrees; the shares add up.
    D.main(["--data", str(data), "--scene-ids", pillar_scene.name, "--classify-rays", "5", "--out", str(tmp_path / "out")])
    rays = json.loads((tmp_path / "out" / f"map-rays-{pillar_scene.name}.json").read_text())
    assert rays["rays"] == 5 * 32 and rays["share"]["hole"] == 0.0 and rays["share"]["agree"] > 0.95
    assert sum(rays["share"].values()) == pytest.approx(1.0, abs=1e-3)
