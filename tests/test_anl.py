"""ANL (eval.anl, eval.anl_env, eval.anl_train) on the oracle fixture scene: the training environment, PPO and
its checkpoint, the method through the protocol, the configuration's errors."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from aclkit import fileio
from aclkit.conventions import PlanarPose, planar_from_world_from_cam
from aclkit.fileio import FormatError
from eval import anl as A
from eval import anl_train as T
from eval import methods as M
from eval import protocol as P
from eval.episodes import read_results
from policy.agent.motion import FORWARD, TURN_LEFT, TURN_RIGHT
from policy.fixtures import oracle_scene as O

SMALL = A.AnlConfig(observation=A.BeliefObservationConfig(grid_cells=16, yaw_channels=6),
                    network=A.AnlNetworkConfig(cnn_channels=(4, 8), cnn_features=16, vector_features=8,
                                               net_arch=(16,)))


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    """The oracle fixture (6 x 3 m with a pillar; its scene model is its mesh), as a one-scene val dataset."""
    data = tmp_path_factory.mktemp("anl-data")
    root = O.build_oracle_scene(data / "scenes" / "oracle-val-00", test_starts=2)
    fileio.write_yaml(data / "splits.yaml", {"train": [], "val": [root.name], "test": []})
    return root


def _train_config(scene: Path, out: Path, steps: int) -> T.AnlTrainConfig:
    return T.AnlTrainConfig(name="tiny", scenes=[str(scene)], total_timesteps=steps, max_steps=8, n_envs=1,
                            checkpoint_every=16, out_dir=str(out), anl=SMALL,
                            ppo=T.PPOConfig(n_steps=16, batch_size=16, n_epochs=1))


@pytest.fixture(scope="module")
def trained(scene, tmp_path_factory) -> dict:
    out = tmp_path_factory.mktemp("anl-run")
    cfg = _train_config(scene, out, 32)
    return {"cfg": cfg, "run": out / "tiny",
            "summary": T.train(cfg, out / "tiny", progress=False, tensorboard=False)}


def _truth_mass(space, belief, pose: PlanarPose, half_width: float) -> float:
    """Belief of the state cell holding the pose, within ``half_width`` radians of its heading: computed here
    from the cell grid, independently of eval.anl."""
    ox, oy = O._tmap().origin
    ij = np.floor((space.positions - [ox, oy]) / 0.2).astype(int)
    cell = np.flatnonzero((ij == [math.floor((pose.x - ox) / 0.2), math.floor((pose.y - oy) / 0.2)]).all(axis=1))
    assert len(cell) == 1
    d = np.abs((space.yaws - pose.yaw + math.pi) % (2 * math.pi) - math.pi)
    return float(belief.reshape(len(space.positions), -1)[cell[0], d <= half_width + 1e-9].sum())


def test_environment_observation_and_reward_is_the_belief_at_the_truth(scene):
    from eval.anl_env import BeliefEnv

    env = BeliefEnv([scene], SMALL, max_steps=5)
    obs, info = env.reset(seed=0, options={"start": (1.6, 1.5, 0.3)})
    space = env.scenes[0].space
    assert env.observation_space.contains(obs)
    assert obs["map"].shape == (2 * 6 + 1, 16, 16) and obs["vector"].shape == (32 + 3 + 2,)
    assert env.scenes[0].grid.pool == 2  # 30 x 15 state cells on a 16-cell map
    assert obs["map"][:6].max() == pytest.approx(1.0) and obs["map"][-1].sum() > 0  # belief scaled; the cells
    assert not obs["vector"][32:].any()  # no last action, no bump, step 0
    rewards = []
    for k, a in enumerate([TURN_LEFT, FORWARD, TURN_RIGHT, FORWARD, TURN_LEFT]):
        obs, r, term, trunc, info = env.step(a)
        pose = env.pose
        assert env.observation_space.contains(obs) and not term and trunc == (k == 4)
        assert obs["vector"][32 + a] == 1 and obs["vector"][-1] == pytest.approx((k + 1) / 5)
        assert r == pytest.approx(_truth_mass(space, env.belief, pose, math.pi / 4))  # Reward.TRUTH_CELL
        assert info["success"] == A.mode_is_coarse_correct(space, env.belief, pose)
        rewards.append(r)
        for kind in (A.Reward.TRUTH_STATE, A.Reward.COARSE):
            got = A.reward_of(kind, space, env.scenes[0].grid, env.belief, pose)
            if kind is A.Reward.TRUTH_STATE:
                d = np.abs((space.yaws - pose.yaw + math.pi) % (2 * math.pi) - math.pi)
                assert got == pytest.approx(_truth_mass(space, env.belief, pose, float(d.min())))
            else:
                assert _truth_mass(space, env.belief, pose, math.pi / 4) <= got + 1e-12 <= 1 + 1e-9
    assert 0 <= min(rewards) and max(rewards) <= 1 and max(rewards) > 0.05  # the fixture localises quickly


def test_training_environment_moves_like_the_evaluation_environment(scene):
    """Same seed, start and actions: the same true trajectory and bumps as ActiveLocalization-v0."""
    from eval.anl_env import BeliefEnv
    from policy.agent.env import ActiveLocalizationEnv

    ours = BeliefEnv([scene], SMALL, max_steps=30)
    theirs = ActiveLocalizationEnv([str(scene)], config=P.env_config(P.EvalConfig(), "markov"))
    start = (1.0, 0.6, 2.0)
    ours.reset(seed=7, options={"scene": scene.name, "start": start})
    theirs.reset(seed=7, options={"scene": scene.name, "start": start})
    actions = np.random.default_rng(0).integers(0, 3, 30)
    bumps = 0
    for a in actions:
        _, _, _, _, i1 = ours.step(int(a))
        _, _, _, _, i2 = theirs.step(int(a))
        assert np.allclose(i1["pose"], i2["pose"]) and i1["collided"] == i2["collided"]
        bumps += i1["collided"]
    assert bumps > 0  # the walk reaches a wall, so the collision test is compared too


def test_ppo_trains_and_the_checkpoint_round_trips(trained, scene):
    from eval.anl_env import BeliefEnv
    from stable_baselines3 import PPO

    s = trained["summary"]
    assert s["timesteps"] >= 32 and Path(s["export"]).is_file()
    assert (trained["run"] / "curves.csv").is_file() and (trained["run"] / "run.json").is_file()
    loaded = A.load_anl(s["export"])
    assert loaded.config == SMALL and loaded.max_steps == 8
    model = PPO.load(trained["run"] / "final.zip", device="cpu")
    env = BeliefEnv([scene], SMALL, max_steps=8)
    obs, _ = env.reset(seed=3)
    for _ in range(8):
        a_model, _ = model.policy.predict(obs, deterministic=True)
        assert loaded.act(obs) == int(a_model)
        p1 = loaded.policy.obs_to_tensor(obs)[0]
        import torch

        with torch.no_grad():
            assert torch.allclose(loaded.policy.get_distribution(p1).distribution.probs,
                                  model.policy.get_distribution(model.policy.obs_to_tensor(obs)[0]).distribution.probs)
        obs, *_ = env.step(loaded.act(obs))
    # Rerunning resumes from the newest checkpoint; a changed setting is refused.
    again = T.train(dataclasses.replace(trained["cfg"], total_timesteps=48), trained["run"], progress=False,
                    tensorboard=False)
    assert again["resumed_from"] and again["timesteps"] >= 48
    with pytest.raises(FormatError, match="seed"):
        T.train(dataclasses.replace(trained["cfg"], seed=1), trained["run"], progress=False, tensorboard=False)


def test_the_method_runs_through_the_protocol_and_answers_with_the_beliefs_mode(trained, scene, tmp_path,
                                                                              monkeypatch):
    monkeypatch.setattr(A, "ARTIFACT", Path(trained["summary"]["export"]))
    assert "anl" in M.expand("all") and M.spec("anl").label == "ANL"
    assert M.PAPER_COARSE["anl"] == (87.30, 100.0) and M.PAPER_FINE["anl"][0] == 3.25
    # One episode by hand: it runs to the step limit, and every step's estimate is the belief's mode.
    env = P._env_for(str(scene.resolve()), P.env_config(P.EvalConfig(max_steps=6), "anl"))
    pol = M.make_policy("anl")
    from policy.agent.env import scene_test_starts

    s0 = scene_test_starts(str(scene.resolve()))[0]
    ep = P.run_episode(env, pol, scene.name, 0, s0, 11, P.EvalConfig().thresholds)
    assert ep.end_reason == "step-limit" and ep.n_steps == 6
    mode = pol.space.pose(int(np.argmax(pol.belief)))
    assert np.allclose(ep.answer.estimate[:2], (mode.x, mode.y)) and \
        abs((ep.answer.estimate[2] - mode.yaw + math.pi) % (2 * math.pi) - math.pi) < 1e-6
    est = planar_from_world_from_cam(pol.estimate({}))
    assert (est.x, est.y) == pytest.approx((mode.x, mode.y))
    # Acting on draws from its distribution: from the environment's seeded generator, so an episode repeats.
    sampled = A.AnlPolicy(sampled=True)
    runs = [[s.action for s in P.run_episode(env, sampled, scene.name, 0, s0, 11, P.EvalConfig().thresholds).steps]
            for _ in range(2)]
    assert runs[0] == runs[1]
    # The protocol's run: both starts, recorded under the method's name, its settings key holding the checkpoint.
    config = P.EvalConfig(workers=1, max_steps=5, split="val")
    units = P.plan_units({"dense": [(scene.name, scene)]}, ["anl", "markov"], config, tmp_path / "out")
    assert units[0].key != units[1].key
    assert M.describe("anl")["policy_sha256"] == fileio.sha256_file(trained["summary"]["export"])
    P.run_units(units, config, tmp_path / "out", progress=False)
    _, eps = read_results(units[0].path)
    assert len(eps) == 2 and all(e.method == "anl" and e.end_reason == "step-limit" and e.n_steps == 5 for e in eps)
    P._POLICIES.pop("anl", None)  # this process' cached method holds the test's checkpoint


def test_without_its_checkpoint_the_method_says_so(tmp_path, monkeypatch):
    monkeypatch.setattr(A, "ARTIFACT", tmp_path / "anl.zip")
    assert "anl" not in M.expand("all") and "markov" in M.expand("all")
    with pytest.raises(FormatError, match="make train-anl"):
        M.make_policy("anl")


def test_config_errors_name_the_file_and_the_field(tmp_path):
    shipped = T.load_config("anl")
    assert T.config_from_dict(T.config_to_dict(shipped), "round trip") == shipped
    assert "anl" in T.available_configs() and shipped.anl.reward is A.Reward.TRUTH_CELL
    base = T.config_to_dict(shipped)

    def bad(edit, match):
        data = T.config_to_dict(shipped)
        edit(data)
        path = tmp_path / "bad.yaml"
        fileio.write_yaml(path, data)
        with pytest.raises(FormatError, match=match) as e:
            T.load_config(path)
        assert str(path) in str(e.value)

    bad(lambda d: d["anl"].update(rewrd="coarse"), r"anl\.rewrd")
    bad(lambda d: d["anl"].update(reward="best"), r"anl\.reward.*truth-cell")
    bad(lambda d: d["anl"]["observation"].update(yaw_channels="six"), r"anl\.observation\.yaw_channels")
    bad(lambda d: d["anl"]["observation"].update(yaw_channels=5), r"yaw_channels.*divide")
    bad(lambda d: d["anl"]["markov"].update(unknown="guess"), r"anl\.markov\.unknown.*free-space")
    bad(lambda d: d["anl"]["markov"].update(active=True), r"markov\.active")
    bad(lambda d: d.update(vec_env="threads"), r"vec_env")
    bad(lambda d: d["ppo"].update(batch_size=100), r"ppo\.batch_size")
    bad(lambda d: d["ppo"].update(lr_schedule="cosine"), r"ppo\.lr_schedule")
    bad(lambda d: d.pop("scenes"), r"scenes")
    with pytest.raises(FormatError, match="no ANL training configuration named"):
        T.load_config("does-not-exist")
    assert base["anl"]["markov"] == T.config_to_dict(A.MarkovConfig())  # the Markov rows' filter, as chosen on val
