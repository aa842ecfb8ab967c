"""PPO training: strict configs, a tiny run that learns the toy scene, resume, TensorBoard, the exported policy."""

from __future__ import annotations

import csv
import dataclasses
import io
import subprocess
import zipfile
from pathlib import Path

import numpy as np
import pytest

from aclkit.fileio import FormatError
from policy.agent.env import ActiveLocalizationEnv, EnvConfig
from policy.agent.observations import MOTION_KEY, ObservationConfig
from policy.fixtures.toy_scene import ToyScene, write_toy_scene
from policy.agent.train import (CONFIG_DIR, PPOConfig, TrainConfig, available_configs, config_from_dict, config_to_dict,
                          latest_checkpoint, load_config, load_policy, resolve_scenes, scene_stages, train)

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    return write_toy_scene(tmp_path_factory.mktemp("toy") / "toy-room", ToyScene())


def tiny_config(scene: Path, total: int) -> TrainConfig:
    # No camera-driven map (no CNN) and few points keep the update cheap; the toy is solvable from the
    # camera uncertainty and the hits: turn until the heading localises. Without the exploration reward
    # every step costs the same, so the shortest episode is the best; a larger step size than the
    # paper's (lr, clip, epochs) makes the improvement clear within 3k steps. The last-motion input is on,
    # as in cpu-small, so SB3's rollouts, export and reload carry it.
    env = EnvConfig(max_steps=30, start="uniform", exploration_reward=0.0,
                    observation=ObservationConfig(n_points=64, hit_frame_width=32, use_camera_map=False,
                                                  motion_feedback=True))
    return TrainConfig(name="toy", scenes=[str(scene)], total_timesteps=total, n_envs=4, seed=0, device="cpu",
                       torch_threads=1, checkpoint_every=512, env=env,
                       ppo=PPOConfig(learning_rate=2e-3, lr_schedule="constant", n_steps=128, batch_size=128,
                                     n_epochs=8, gae_lambda=0.95, clip_range=0.2))


def evaluate(env, act, seeds) -> tuple[float, float]:
    lengths, successes = [], []
    for seed in seeds:
        obs, info = env.reset(seed=int(seed))
        done = False
        while not done:
            obs, _, term, trunc, info = env.step(act(obs))
            done = term or trunc
        lengths.append(info["step"])
        successes.append(info["success"])
    return float(np.mean(lengths)), float(np.mean(successes))


def test_tiny_ppo_run_learns_the_toy_scene_and_resumes(toy, tmp_path):
    run = tmp_path / "run"
    first = train(tiny_config(toy.root, 1024), out_dir=run, progress=False)
    assert first["timesteps"] == 1024 and first["resumed_from"] is None
    assert latest_checkpoint(run) is not None
    assert list((run / "tb").rglob("events.out.tfevents.*")), "TensorBoard event files"
    # Rerunning with a larger budget resumes from the newest checkpoint instead of starting over.
    second = train(tiny_config(toy.root, 3072), out_dir=run, progress=False)
    assert second["resumed_from"] is not None and second["timesteps"] == 3072
    assert second["steps_this_run"] == 3072 - 1024

    export = Path(second["export"])
    assert export.stat().st_size < 1_000_000
    policy = load_policy(export)
    assert policy.env_config == tiny_config(toy.root, 3072).env
    assert policy.meta["scenes"] == [toy.root.name]
    assert policy.meta["scene_stages"] == {toy.root.name: None}  # the toy scene has no build manifest
    assert policy.meta["scene_stage_versions"] == {toy.root.name: None}
    # Provenance: the code's revision, and the run's start and end over both segments (first run, resume).
    assert policy.meta["git"] is not None and len(policy.meta["git"]["commit"]) == 40
    segments = policy.meta["run"]["segments"]
    assert [(g["start_steps"], g["end_steps"]) for g in segments] == [(0, 1024), (1024, 3072)]
    assert policy.meta["run"]["started"] == segments[0]["started"] <= segments[0]["finished"]
    assert segments[0]["finished"] <= segments[1]["started"] <= policy.meta["run"]["finished"]
    # The training curves ship inside the export: one row per rollout, continuing across the resume.
    with zipfile.ZipFile(export) as z:
        rows = list(csv.DictReader(io.StringIO(z.read("curves.csv").decode())))
    steps = [int(r["timesteps"]) for r in rows]
    assert steps == sorted(set(steps)) and steps[-1] == 3072 and len(steps) == 3072 // (4 * 128)
    assert all(r["rollout/success_rate"] != "" for r in rows[1:])
    assert float(rows[-1]["train/value_loss"]) >= 0.0
    env = ActiveLocalizationEnv([toy.root], config=policy.env_config)
    seeds = np.arange(100, 130)
    rng = np.random.default_rng(0)
    random_len, random_success = evaluate(env, lambda obs: int(rng.integers(3)), seeds)
    policy_len, policy_success = evaluate(env, policy.act, seeds)
    # Random needs ~20 steps (and often hits the 30-step limit); turning one way needs at most 11.
    assert policy_len < 0.6 * random_len, (policy_len, random_len)
    assert policy_success >= random_success and policy_success > 0.9
    # An SB3 checkpoint of the run loads too (its config.yaml sits in the run folder).
    assert load_policy(latest_checkpoint(run)).act(env.reset(seed=0)[0]) in (0, 1, 2)


def test_a_changed_configuration_does_not_resume_silently(toy, tmp_path):
    cfg = tiny_config(toy.root, 256)
    cfg = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, n_steps=64, batch_size=64))
    train(cfg, out_dir=tmp_path / "run", progress=False, tensorboard=False)
    changed = dataclasses.replace(cfg, seed=1)
    with pytest.raises(FormatError, match="seed"):
        train(changed, out_dir=tmp_path / "run", progress=False, tensorboard=False)


@pytest.mark.parametrize("name", available_configs())
def test_shipped_configs_load(name):
    cfg = load_config(name)
    assert cfg.name == name
    assert config_from_dict(config_to_dict(cfg), "round trip") == cfg


def test_configs_cover_the_paper_scale_the_cpu_run_and_the_ablations():
    names = set(available_configs())
    assert {"cpu-small", "paper", "paper-no-re", "paper-no-re-no-cd", "paper-no-re-no-wd"} <= names
    paper = load_config("paper")
    assert paper.env.observation.map_size == 256 and paper.env.observation.n_points == 16384
    assert paper.total_timesteps == 2_000_000 and paper.ppo.gamma == 0.99 and paper.ppo.clip_range == 0.1
    assert paper.ppo.n_epochs == 4 and paper.ppo.learning_rate == 3e-4
    assert load_config("paper-no-re").env.exploration_reward == 0.0
    assert not load_config("paper-no-re-no-cd").env.observation.use_camera_map
    assert not load_config("paper-no-re-no-wd").env.observation.use_world_map
    # Each config is the paper's row of that name: the report files its results beside the paper's numbers.
    from eval.methods import PAPER_FINE, config_parts, paper_variant

    for name, row in [("paper", "learned"), ("cpu-small", "learned"), ("paper-no-re", "learned-no-re"),
                      ("paper-no-re-no-cd", "learned-no-re-no-mcd"), ("paper-no-re-no-wd", "learned-no-re-no-mwd")]:
        assert paper_variant(config_parts(config_to_dict(load_config(name)))) == row and row in PAPER_FINE
    only_cd = config_to_dict(load_config("paper-no-re-no-cd"))
    only_cd["env"]["exploration_reward"] = 0.1
    assert paper_variant(config_parts(only_cd)) == ""  # without M_cd but with R_e: no paper row
    small = load_config("cpu-small")
    assert small.env.mode == "cached" and small.env.observation.map_size == 64


def test_config_errors_name_the_file_and_key(tmp_path):
    base = config_to_dict(load_config("cpu-small"))
    bad = dict(base, n_envz=2)
    with pytest.raises(FormatError, match="n_envz"):
        config_from_dict(bad, tmp_path / "x.yaml")
    bad = dict(base, env=dict(base["env"], observation=dict(base["env"]["observation"], map_size="big")))
    with pytest.raises(FormatError, match="env.observation.map_size"):
        config_from_dict(bad, tmp_path / "x.yaml")
    bad = dict(base, env=dict(base["env"], observation=dict(base["env"]["observation"], map_size=100)))
    with pytest.raises(FormatError, match="multiple of 64"):
        config_from_dict(bad, tmp_path / "x.yaml")
    bad = dict(base, ppo=dict(base["ppo"], batch_size=300))
    with pytest.raises(FormatError, match="ppo.batch_size"):
        config_from_dict(bad, tmp_path / "x.yaml")
    with pytest.raises(FormatError, match="no training configuration"):
        load_config("does-not-exist")


def test_resolve_scenes(toy, tmp_path):
    assert resolve_scenes([str(toy.root)], need_lattice=True) == [toy.root]
    empty = tmp_path / "scenes" / "s-00"
    empty.mkdir(parents=True)
    with pytest.raises(FormatError, match="uncertainty"):
        resolve_scenes([str(tmp_path / "scenes" / "s-*")], need_lattice=True)
    with pytest.raises(FormatError, match="no usable scene"):
        resolve_scenes([str(tmp_path / "scenes" / "s-*")], need_lattice=True, skip_incomplete=True)

    built = tmp_path / "built"
    built.mkdir()
    (built / "manifest.json").write_text('{"stages": ["scene", "scan", "render"]}')
    assert scene_stages([built, empty]) == {"built": ["scene", "scan", "render"], "s-00": None}


def test_load_policy_rejects_other_files(tmp_path):
    with pytest.raises(FormatError, match="not found"):
        load_policy(tmp_path / "none.zip")
    (tmp_path / "x.zip").write_bytes(b"not a zip")
    with pytest.raises(FormatError, match="not a zip"):
        load_policy(tmp_path / "x.zip")
    with zipfile.ZipFile(tmp_path / "y.zip", "w") as z:
        z.writestr("hello.txt", "hi")
    with pytest.raises(FormatError, match="neither"):
        load_policy(tmp_path / "y.zip")


def test_make_train_target_runs_the_trainer_with_the_named_config():
    out = subprocess.run(["make", "-n", "train", "CONFIG=paper"], cwd=REPO, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert "policy.agent.train --config paper" in out.stdout


def test_comparison_agents_on_the_toy_scene(toy):
    from policy.agent.compare import RandomAgent, TurnAroundAgent, run_agents, summarise

    env_cfg = EnvConfig(max_steps=30, observation=ObservationConfig(n_points=64, hit_frame_width=32, use_camera_map=False))
    res = run_agents([str(toy.root)], [RandomAgent(), TurnAroundAgent()], env_cfg, per_scene=6, progress=False)
    turn = summarise(res["turn-around"])
    # Turning in place always meets the toy's confident heading within 12 turns (noise is at most 12 deg a turn).
    assert turn["success_rate"] == 1.0 and turn["steps_mean"] <= 12 and turn["stop_rate"] == 1.0
    again = run_agents([str(toy.root)], [RandomAgent()], env_cfg, per_scene=6, progress=False)["random"]
    assert [e.steps for e in again] == [e.steps for e in res["random"]]  # same seeds, same episodes
    assert summarise(again)["episodes"] == 6


SHIPPED = sorted(p.stem.removeprefix("policy-") for p in (REPO / "policy" / "artifacts").glob("policy-*.zip"))


def test_the_cpu_small_policy_and_its_ablations_are_shipped():
    assert {"cpu-small", "cpu-small-no-re", "cpu-small-no-re-no-cd", "cpu-small-no-re-no-wd"} <= set(SHIPPED)


@pytest.mark.parametrize("name", SHIPPED)
def test_the_shipped_checkpoint_loads_and_acts(toy, name):
    path = REPO / "policy" / "artifacts" / f"policy-{name}.zip"
    assert path.stat().st_size < 5_000_000
    policy = load_policy(path)
    assert policy.config.name == name and policy.meta["timesteps"] >= 50_000
    env = ActiveLocalizationEnv([toy.root], config=policy.env_config)  # its observation sizes
    obs, _ = env.reset(seed=0)
    assert (MOTION_KEY in obs) == policy.env_config.observation.motion_feedback  # trained with what it is fed
    assert policy.act(obs) in (0, 1, 2)
    batch = {k: np.stack([v, v]) for k, v in obs.items()}
    assert policy.act_batch(batch).shape == (2,)
    from policy.agent.compare import PolicyAgent

    sampled = PolicyAgent(policy, "policy-sampled", deterministic=False)
    draws = []
    for _ in range(2):  # the same episode seed gives the same draws
        sampled.begin(3)
        draws.append([sampled.act(obs) for _ in range(30)])
    assert draws[0] == draws[1] and set(draws[0]) <= {0, 1, 2}
