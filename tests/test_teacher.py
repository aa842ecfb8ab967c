"""The privileged teacher and the imitation phases before PPO (policy/agent/teacher.py, policy/agent/imitation.py).

On the oracle fixture scene (``policy.fixtures.oracle_scene``: the localisable part is x < SPLIT_X, so the
teacher has a real path to plan): the teacher answers the first action of the oracle's plan from the true pose,
re-planning after noisy steps; behaviour cloning fits its labels; DAgger labels the states the student itself
visits; a configuration without a teacher trains as before; a rerun skips every finished phase.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from aclkit.conventions import PlanarPose
from aclkit.fileio import FormatError
from eval.methods import config_variant
from eval.oracle import LatticeVerdicts, OracleConfig, plan
from policy.agent import imitation as im
from policy.agent.env import ActiveLocalizationEnv, EnvConfig, scene_data
from policy.agent.motion import TURN_LEFT
from policy.agent.observations import ObservationConfig
from policy.agent.teacher import OracleTeacher
from policy.agent.train import (PPOConfig, TrainConfig, _build_policy, config_from_dict, config_to_dict, load_config,
                                load_policy, train)
from policy.fixtures import oracle_scene as O

# Small observations (no camera-driven map: no CNN; 64 points) keep every fit and update cheap.
ENV = EnvConfig(max_steps=40, start="uniform",
                observation=ObservationConfig(n_points=64, hit_frame_width=32, use_camera_map=False,
                                              motion_feedback=True))


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return O.build_oracle_scene(tmp_path_factory.mktemp("teacher") / "oracle-train-00", test_starts=4)


@pytest.fixture(autouse=True)
def one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def tiny_run(scene: Path, total: int, teacher: im.TeacherConfig | None) -> TrainConfig:
    return TrainConfig(name="teacher-toy", scenes=[str(scene)], total_timesteps=total, n_envs=4, seed=0,
                       device="cpu", torch_threads=1, checkpoint_every=128, env=ENV,
                       ppo=PPOConfig(n_steps=32, batch_size=64, n_epochs=2, lr_schedule="constant"), teacher=teacher)


def tiny_teacher(**kw) -> im.TeacherConfig:
    base = dict(bc_episodes=6, dagger_iterations=2, episodes_per_iteration=4, epochs=3, batch_size=64,
                learning_rate=3e-3, student_sampling=False, cache_size=0)
    return im.TeacherConfig(**{**base, **kw})


# ------------------------------------------------------------------ the teacher


def test_the_teachers_action_is_the_first_action_of_the_oracle_plan_from_the_true_pose(scene):
    """Step for step along noisy episodes it drives: the teacher re-plans from the true pose, so its answer is
    the oracle's first action from wherever the noise put the agent, and every episode ends in a correct stop."""
    teacher = OracleTeacher([scene], ENV, key_m=0.025, cache_size=0)  # the oracle ceiling's search key
    verdicts = LatticeVerdicts(scene, ENV)
    tmap = scene_data(str(scene), ENV.hard_start_distance_m, ENV.hard_start_ucd).tmap
    env = ActiveLocalizationEnv([scene], ENV)  # noisy motion: 5 cm, 6 deg
    checked, successes = 0, []
    for seed in range(3):
        _, info = env.reset(seed=seed)
        done = False
        while not done:
            pose = PlanarPose(*info["pose"])
            oracle = plan(verdicts, tmap, pose, ENV, OracleConfig())
            assert oracle.reached and oracle.actions
            assert teacher.act(info) == oracle.actions[0]
            checked += 1
            _, _, terminated, truncated, info = env.step(oracle.actions[0])
            done = terminated or truncated
        successes.append(bool(terminated and info["success"]))
    assert checked >= 10 and all(successes)
    assert teacher.stats.queries == checked and teacher.stats.fallback == 0


def test_the_fallback_and_the_over_budget_plan_are_counted(scene):
    start = PlanarPose(5.5, 0.6, math.pi / 2)  # far right, looking along -x: many steps from a correct stop
    info = {"scene": scene.name, "pose": np.array([start.x, start.y, start.yaw]), "step": 0}
    short = OracleTeacher([scene], ENV, horizon=2, cache_size=0)  # no plan within two steps
    assert short.answer(info).kind == "fallback" and short.act(info) == TURN_LEFT
    assert short.stats.fallback == 2 and short.stats.queries == 2
    full = OracleTeacher([scene], ENV, cache_size=0)
    answer = full.answer(dict(info, step=ENV.max_steps - 2))  # two steps left, the plan is longer
    assert answer.kind == "plan" and answer.plan_steps > 2 and full.stats.over_budget == 1
    assert full.answer(info) == answer  # the label does not depend on the step count (the student has no clock)
    with pytest.raises(ValueError, match="per-frame"):
        OracleTeacher([scene], dataclasses.replace(ENV, stop_rule="ambiguity-motion"))


# ------------------------------------------------------------------ imitation


def test_behaviour_cloning_fits_the_teachers_actions_on_its_states(scene):
    cfg = tiny_run(scene, 128, None)
    policy = _build_policy(cfg)  # the very network PPO trains (SB3 MultiInputActorCriticPolicy)
    envs = [ActiveLocalizationEnv([scene], ENV) for _ in range(4)]
    teacher = OracleTeacher([scene], ENV, key_m=0.025)
    data, stats = im.collect(envs, teacher, None, 16, 1.0, True, np.random.default_rng(0), progress=False)
    assert stats["episodes"] == 16 and stats["rollout_success_rate"] == 1.0  # the teacher drives: it succeeds
    assert (data["executed"] == data["label"]).all() and (data["student"] == -1).all()
    assert len(np.unique(data["label"])) == 3  # forward and both turns: not a one-action problem
    # named_parameters lists a shared module once, under its first name (the shared features extractor is the
    # actor's); state_dict would also list it as vf_features_extractor.
    critic = {k: v.detach().clone() for k, v in policy.named_parameters() if k.startswith(im.CRITIC_PREFIXES)}
    assert critic
    metrics = im.fit(policy, data, im.TeacherConfig(epochs=300, batch_size=64, learning_rate=3e-3), seed=0,
                     progress=False)
    majority = np.bincount(data["label"]).max() / len(data["label"])
    assert metrics["fit_accuracy"] > 0.9 > majority + 0.1, (metrics, majority)
    after = dict(policy.named_parameters())
    assert all(torch.equal(v, after[k]) for k, v in critic.items())  # the fit trains the actor only


def test_dagger_labels_the_states_the_student_visits_and_aggregates_them(scene, tmp_path):
    cfg = tiny_run(scene, 128, tiny_teacher())
    policy = _build_policy(cfg)
    summary = im.pretrain(cfg, policy, [scene], tmp_path, progress=False, tensorboard=False)
    rows = im.finished_rows(tmp_path, cfg.teacher)
    assert [r["iteration"] for r in rows] == [0, 1, 2]
    sizes = [r["dataset_size"] for r in rows]
    assert sizes == list(np.cumsum([r["env_steps"] for r in rows])) and sizes[0] < sizes[1] < sizes[2]
    assert summary["dataset_size"] == sizes[-1] and summary["iterations"] == 3
    teacher = OracleTeacher([scene], ENV, key_m=cfg.teacher.search_key_m, cache_size=0)
    for i in (1, 2):
        data, stats = im.read_data(im.data_path(tmp_path, i))
        assert stats["beta"] == 0.0 and stats["episodes"] == 4
        # beta = 0 and the student's most likely action: every executed action is the student's own ...
        assert (data["executed"] == data["student"]).all()
        # ... the student is the previous iteration's fit ...
        student = _build_policy(cfg)
        im.load_weights(student, im.weights_path(tmp_path, i - 1))
        obs = [{k.removeprefix("obs."): v[n] for k, v in data.items() if k.startswith("obs.")}
               for n in range(len(data["label"]))]
        assert (im.action_probabilities(student, obs).argmax(axis=1) == data["student"]).all()
        # ... and every visited state carries the teacher's label, planned from its true pose.
        labels = [teacher.act({"scene": s, "pose": p, "step": int(t)})
                  for s, p, t in zip(data["scene"], data["pose"], data["step"])]
        assert labels == data["label"].tolist()
    with open(tmp_path / im.TEACHER_CSV) as f:
        table = list(csv.DictReader(f))
    assert [float(r["iteration"]) for r in table] == [0, 1, 2]
    assert all(0 <= float(r["fit_accuracy"]) <= 1 and float(r["fit_loss"]) > 0 for r in table)
    assert table[0]["student_agreement"] == "nan" and 0 <= float(table[2]["student_agreement"]) <= 1


def test_a_rerun_skips_finished_phases_and_the_warmup_trains_the_critic_only(scene, tmp_path, monkeypatch):
    run = tmp_path / "run"
    teacher = tiny_teacher(value_warmup_steps=256)
    first = train(tiny_run(scene, 256, teacher), out_dir=run, progress=False, tensorboard=False)
    assert first["timesteps"] == 256
    imitated = im.read_weights(im.weights_path(run, 2))["policy"]
    exported = load_policy(first["export"])
    assert exported.meta["imitation"]["iterations"] == 3
    with zipfile.ZipFile(first["export"]) as z:
        assert len(list(csv.DictReader(io.StringIO(z.read(im.TEACHER_CSV).decode())))) == 3
    state = exported.policy.state_dict()
    # Both PPO updates fell in the warm-up: the actor is exactly the imitation's, the critic has moved.
    names = [k for k, _ in exported.policy.named_parameters()]
    actor = [k for k in names if not k.startswith(im.CRITIC_PREFIXES)]
    critic = [k for k in names if k.startswith(im.CRITIC_PREFIXES)]
    assert actor and all(torch.equal(state[k], imitated[k]) for k in actor)
    assert critic and not all(torch.equal(state[k], imitated[k]) for k in critic)

    # An interruption in the last fit: its weights are missing, its data is not.
    im.weights_path(run, 2).unlink()
    calls = {"collect": 0, "fit": 0}
    real_collect, real_fit = im.collect, im.fit

    def counted(name, fn):
        def wrapper(*a, **kw):
            calls[name] += 1
            return fn(*a, **kw)
        return wrapper

    monkeypatch.setattr(im, "collect", counted("collect", real_collect))
    monkeypatch.setattr(im, "fit", counted("fit", real_fit))
    policy = _build_policy(tiny_run(scene, 256, teacher))
    im.pretrain(tiny_run(scene, 256, teacher), policy, [scene], run, progress=False, tensorboard=False)
    assert calls == {"collect": 0, "fit": 1}  # only the interrupted fit is redone, and it fits the same weights
    redone = im.read_weights(im.weights_path(run, 2))["policy"]
    assert all(torch.equal(redone[k], imitated[k]) for k in imitated)

    # A longer run resumes PPO from its checkpoint: no imitation phase runs, and past the warm-up the actor trains.
    second = train(tiny_run(scene, 512, teacher), out_dir=run, progress=False, tensorboard=False)
    assert second["resumed_from"] is not None and second["timesteps"] == 512
    assert calls == {"collect": 0, "fit": 1}
    with open(run / "curves.csv") as f:
        frozen = [float(r["imitation/actor_frozen"]) for r in csv.DictReader(f)]
    assert frozen == [1.0, 1.0, 0.0, 0.0]
    state = load_policy(second["export"]).policy.state_dict()
    assert not all(torch.equal(state[k], imitated[k]) for k in actor)


# ------------------------------------------------------------------ configuration


def test_without_a_teacher_the_configuration_and_the_run_are_as_before(scene, tmp_path):
    small = load_config("cpu-small")
    assert small.teacher is None and "teacher" not in config_to_dict(small)  # config.yaml as it always was
    assert config_from_dict(config_to_dict(small), "round trip") == small
    taught = load_config("cpu-small-teacher")
    assert taught.teacher is not None and config_from_dict(config_to_dict(taught), "round trip") == taught
    # cpu-small-teacher is cpu-small plus the teacher, nothing else: the table's two rows differ in it alone.
    same = dataclasses.replace(taught, name=small.name, description=small.description, teacher=None)
    assert same == small
    # A teacher-trained policy is its own row, not the paper's recipe (PPO from scratch) beside the paper's number.
    assert config_variant(config_to_dict(small)) == "learned" and config_variant(config_to_dict(taught)) == ""
    from eval import methods as M
    from policy.agent.train import export_policy

    spec = M.spec(f"learned:{export_policy(_build_policy(taught), taught, tmp_path / 'policy-taught.zip')}")
    assert spec.paper_key == "" and "(full, teacher)" in spec.label

    out = train(tiny_run(scene, 128, None), out_dir=tmp_path / "run", progress=False, tensorboard=False)
    assert not (tmp_path / "run" / im.TEACHER_DIR).exists() and not (tmp_path / "run" / im.TEACHER_CSV).exists()
    with open(tmp_path / "run" / "curves.csv") as f:
        assert not any(k.startswith("imitation/") for k in csv.DictReader(f).fieldnames)
    policy = load_policy(out["export"])
    assert "imitation" not in policy.meta and policy.config.teacher is None
    with zipfile.ZipFile(out["export"]) as z:
        assert im.TEACHER_CSV not in z.namelist()


def test_teacher_configuration_errors_name_the_key(tmp_path):
    base = config_to_dict(load_config("cpu-small-teacher"))
    with pytest.raises(FormatError, match="teacher.bc_episodez"):
        config_from_dict(dict(base, teacher=dict(base["teacher"], bc_episodez=1)), tmp_path / "x.yaml")
    with pytest.raises(FormatError, match="beta_start"):
        config_from_dict(dict(base, teacher=dict(base["teacher"], beta_start=1.5)), tmp_path / "x.yaml")
    with pytest.raises(FormatError, match="cached"):
        config_from_dict(dict(base, env=dict(base["env"], mode="live")), tmp_path / "x.yaml")
    with pytest.raises(FormatError, match="per-frame"):
        config_from_dict(dict(base, env=dict(base["env"], stop_rule="ambiguity-motion")), tmp_path / "x.yaml")
    assert im.TeacherConfig(beta_start=0.5, beta_decay=0.5).beta(3) == 0.125 and im.TeacherConfig().beta(0) == 1.0
