"""The evaluation harness: episode records, baselines, Markov localisation, parallel seeded resumable runs, CLI."""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from aclkit import fileio
from aclkit.conventions import PlanarPose, pose_error, world_from_cam_planar
from aclkit.fileio import FormatError
from eval import protocol as P
from eval.episodes import Episode, StepRecord, accuracy_curve, read_results, summarise, write_results
from policy.fixtures.oracle_scene import build_oracle_dataset

STARTS = 6


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return build_oracle_dataset(tmp_path_factory.mktemp("oracle-data"), scenes=1, test_starts=STARTS)


@pytest.fixture(scope="module")
def scene(dataset) -> tuple[str, Path]:
    return P.dataset_scenes(dataset)[0]


def _run(methods, scene, out: Path, **cfg):
    config = P.EvalConfig(**{"workers": 1, "chunk_episodes": 3, **cfg})
    units = P.plan_units({"dense": [scene]}, methods, config, out)
    facts = P.run_units(units, config, out, progress=False)
    return units, facts


def _episodes(units, method):
    return [e for u in units if u.method == method for e in read_results(u.path)[1]]


# ------------------------------------------------------------------ records and metrics


def _step(i, ok, reported=-1, cu=100.0):
    return StepRecord(i, (1.0, 2.0, 0.5), (1.0, 2.0, 0.5) if ok else None, 1.0 if ok else math.inf,
                      1.0 if ok else math.inf, ok, ok, cu, cu, cu < 5, None if i == 0 else 0, False, reported)


def test_outcome_at_a_smaller_step_limit_cuts_the_episode():
    # Fails until step 3, succeeds from step 3 on and stops at step 5.
    e = Episode("m", "s", 0, 1, [_step(i, i >= 3) for i in range(6)], "stop-rule")
    assert e.success and e.n_steps == 5
    assert e.outcome_at_limit(2) == (False, False, 2)
    assert e.outcome_at_limit(3) == (True, True, 3)
    assert e.outcome_at_limit(100) == (True, True, 5)
    # An answer taken from an earlier step (Turn-around) is kept when the episode is cut later.
    t = Episode("m", "s", 0, 1, [_step(0, False), _step(1, True), _step(2, False, reported=1)], "policy-stop")
    assert t.success and t.outcome_at_limit(1)[0] and t.outcome_at_limit(0) == (False, False, 0)
    curve = accuracy_curve([e, t], 6)
    assert curve["accuracy"][:4] == [0.0, 50.0, 50.0, 100.0]
    s = summarise([e, t])
    assert s["accuracy"] == 100.0 and s["steps"] == pytest.approx(3.5)


def test_results_file_round_trip_and_damage(tmp_path):
    eps = [Episode("m", "s", i, 7 + i, [_step(0, False), _step(1, True)], "stop-rule", 0.5, 0.4, 3, {"k": 1})
           for i in (1, 0)]
    path = write_results(tmp_path / "m" / "s.jsonl", {"settings_key": "abc"}, eps)
    head, back = read_results(path)
    assert head["settings_key"] == "abc" and [e.start_index for e in back] == [0, 1]
    assert back[0].steps[0].error_deg == math.inf and back[1].to_json() == eps[0].to_json()
    lines = path.read_text().splitlines()
    path.write_text("\n".join(lines[:2] + ['{"kind": "episode", "method": "m"}']) + "\n")
    with pytest.raises(FormatError, match="line 3"):
        read_results(path)


# ------------------------------------------------------------------ baselines


def test_baselines_on_the_oracle_scene(scene, tmp_path):
    methods = ["no-movement", "turn-around", "camera-descent-t1", "camera-descent-t2", "scene-descent", "random"]
    units, facts = _run(methods, scene, tmp_path, max_steps=30)
    assert facts["episodes_run"] == STARTS * len(methods)
    by = {m: _episodes(units, m) for m in methods}
    # Every start is >= 1 m from the localisable region: standing or turning cannot succeed.
    assert summarise(by["no-movement"])["accuracy"] == 0.0
    assert all(e.n_steps == 0 and e.end_reason == "policy-stop" for e in by["no-movement"])
    assert summarise(by["turn-around"])["accuracy"] == 0.0
    assert all(e.n_steps == 12 and all(s.action == 1 for s in e.steps[1:]) for e in by["turn-around"])
    # Scene-descent walks its path to the localisable region.
    sd = summarise(by["scene-descent"])
    assert sd["accuracy"] >= 50.0
    assert all(e.extra["path_m"] > 0.5 for e in by["scene-descent"])
    # t+1 tries 3 actions per step, t+2 9 sequence ends per two-step plan (beam 2 of 3 first actions + 3 firsts).
    for e in by["camera-descent-t1"]:
        assert e.lookahead_queries == 3 * e.n_steps
    for e in by["camera-descent-t2"]:
        assert e.lookahead_queries % 9 == 0 and e.lookahead_queries >= 9 * (e.n_steps // 2)
    # Every record's error is that of its estimate against its true pose.
    for e in by["scene-descent"]:
        s = e.steps[-1]
        if s.estimate is not None:
            assert s.success == (s.error_cm < 5 and s.error_deg < 5)
    assert max(len(e.steps) for eps in by.values() for e in eps) <= 31


def test_turn_around_answers_with_its_least_uncertain_frame(scene, tmp_path):
    from eval.baselines import TurnAround

    import dataclasses

    recs = [_step(0, False), _step(1, True, cu=7.0), _step(2, True, cu=6.0), _step(3, True, cu=8.0)]
    assert TurnAround().reported(recs) == 2
    assert TurnAround().reported([_step(0, False), _step(1, False)]) == 1  # no estimate anywhere: the last
    # The stop rule fires on the last frame: that frame is the answer, even though an earlier one has a smaller
    # U_cu (a twin the ambiguity rule refused: U_cu 1 cm, not confident).
    twin = dataclasses.replace(_step(1, True, cu=1.0), confident=False)
    fired = _step(2, True, cu=3.0)
    assert fired.confident and TurnAround().reported([_step(0, False), twin, fired]) == 2
    assert TurnAround().reported([_step(0, False), twin]) == 1


def test_camera_descent_takes_the_action_the_look_ahead_prefers(scene):
    """From a pose in the localisable half where only one turn leads to a confident frame, t+1 takes that turn."""
    from aclkit.uncertainty_format import read_lattice
    from eval.baselines import CameraDescent, DescentConfig, LookAhead
    from policy.agent.env import ActiveLocalizationEnv

    sid, d = scene
    env = ActiveLocalizationEnv([d], config=P.env_config(P.EvalConfig(), "camera-descent-t1"))
    lat = read_lattice(d)
    ok = lat.success()
    # A node with a failing heading k whose left neighbour k+1 succeeds and right neighbour k-1 fails.
    k_n = lat.n_headings
    for node in range(lat.n_nodes):
        for k in range(k_n):
            if not ok[node, k] and ok[node, (k + 1) % k_n] and not ok[node, (k - 1) % k_n]:
                break
        else:
            continue
        break
    x, y = lat.positions[node]
    start = PlanarPose(float(x), float(y), float(lat.headings[k]))
    obs, info = env.reset(seed=0, options={"scene": sid, "start": start})
    pol = CameraDescent(DescentConfig(horizon=1))
    pol.reset(env, obs, info)
    look = LookAhead(env, info)
    scores = [look.score_at(look.after(start, a)) for a in (0, 1, 2)]
    assert scores[1] < 1 and min(scores[0], scores[2]) >= 1  # turning left reaches a confident frame
    if scores[0] >= 1:
        assert pol.act(obs, info) == 1


# ------------------------------------------------------------------ Markov localisation


def _truth_rank(pol, pose: PlanarPose) -> float:
    """Fraction of states more believed than the state nearest the true pose."""
    sp = pol.space
    c = int(np.argmin(np.hypot(*(sp.positions - [pose.x, pose.y]).T)))
    k = int(round(pose.yaw / (2 * np.pi / len(sp.yaws)))) % len(sp.yaws)
    return float((pol.belief > pol.belief[c * len(sp.yaws) + k]).mean())


def test_markov_belief_tracks_the_truth_and_localises_while_moving(scene):
    """One scan ranks the true state among the top 5% of states; while moving at random the belief keeps it in
    the top 1% (the motion model is consistent with the environment's); the belief maximum reaches 20 cm / 90 deg
    within 20 steps in at least half the episodes (the pillar breaks the room's symmetry); a turn turns it."""
    from eval.markov import MarkovConfig, MarkovLocalisation
    from policy.agent.env import ActiveLocalizationEnv

    sid, d = scene
    env = ActiveLocalizationEnv([d], config=P.env_config(P.EvalConfig(), "markov"))
    rng = np.random.default_rng(3)
    free = env._data[0].free_xy
    pol = MarkovLocalisation(MarkovConfig())
    good = 0
    for i in rng.choice(len(free), 4, replace=False):
        p = PlanarPose(*free[i], float(rng.uniform(0, 2 * np.pi)))
        obs, info = env.reset(seed=1, options={"scene": sid, "start": p})
        pol.reset(env, obs, info)
        assert _truth_rank(pol, p) < 0.05
        for _ in range(20):
            obs, _, _, _, info = env.step(pol.act(obs, info))
            pol.observe(obs, info)
        truth = PlanarPose(*info["pose"])
        assert _truth_rank(pol, truth) < 0.01
        deg, cm = pose_error(pol.estimate(info), world_from_cam_planar(truth))
        good += deg < 90 and cm < 20
    assert good >= 2
    before = pol.space.pose(int(np.argmax(pol.belief)))
    pol._last_action = 1
    obs, _, _, _, info = env.step(1)
    pol.observe(obs, info)
    after = pol.space.pose(int(np.argmax(pol.belief)))
    assert 10 < math.degrees((after.yaw - before.yaw) % (2 * math.pi)) < 50


# ------------------------------------------------------------------ runs: seeds, workers, resume


def _comparable(units, methods):
    return {m: [json.dumps({k: v for k, v in e.to_json().items() if k not in ("wall_s", "cpu_s")})
                for e in _episodes(units, m)] for m in methods}


def test_parallel_run_reproduces_the_serial_run_and_reruns_skip(scene, tmp_path):
    methods = ["random", "camera-descent-t2"]
    serial, f1 = _run(methods, scene, tmp_path / "a", max_steps=8)
    par, f2 = _run(methods, scene, tmp_path / "b", max_steps=8, workers=2)
    assert f2["workers"] == 2 and f1["workers"] == 1
    assert _comparable(serial, methods) == _comparable(par, methods)
    # A rerun reuses every file.
    _, f3 = _run(methods, scene, tmp_path / "a", max_steps=8)
    assert f3["episodes_run"] == 0 and f3["units_skipped"] == len(methods)
    # A changed setting recomputes (its settings key differs).
    _, f4 = _run(["random"], scene, tmp_path / "a", max_steps=7)
    assert f4["episodes_run"] == STARTS
    # Another seed changes the episodes.
    other, _ = _run(["random"], scene, tmp_path / "c", max_steps=8, seed=5)
    assert _comparable(other, ["random"]) != _comparable(serial, ["random"])


def test_a_setting_added_later_keeps_the_keys_of_finished_results_at_its_old_default():
    from policy.agent.env import EnvConfig

    record = {"method": {"name": "random"}, "env": dataclasses.asdict(EnvConfig()), "starts": [[0.0, 1.0, 2.0]]}
    for path, default in P.KEY_OMITTED_AT_DEFAULT.items():  # each names a real setting whose default is that value
        node = {"env": dataclasses.asdict(EnvConfig())}
        for key in path:
            node = node[key]
        assert node == default, path
    before = json.loads(json.dumps(record))
    del before["env"]["observation"]["motion_feedback"]  # a record written before the switch existed
    assert P.settings_key(record) == P.settings_key(before)
    on = json.loads(json.dumps(record))
    on["env"]["observation"]["motion_feedback"] = True
    assert P.settings_key(on) != P.settings_key(record)
    other = json.loads(json.dumps(record))
    other["env"]["max_steps"] += 1
    assert P.settings_key(other) != P.settings_key(record)


def test_an_interrupted_run_resumes_from_its_finished_chunks(scene, tmp_path, monkeypatch):
    calls = {"n": 0}
    real = P.run_chunk

    def flaky(task):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(task)

    monkeypatch.setattr(P, "run_chunk", flaky)
    with pytest.raises(KeyboardInterrupt):
        _run(["random"], scene, tmp_path, max_steps=8)
    assert not list((tmp_path / "dense").rglob("*.jsonl"))  # no results file for an unfinished unit
    assert len(list((tmp_path / ".parts").rglob("*.jsonl"))) == 1
    monkeypatch.setattr(P, "run_chunk", real)
    units, facts = _run(["random"], scene, tmp_path, max_steps=8)
    assert facts["episodes_run"] == STARTS - 3
    assert len(_episodes(units, "random")) == STARTS and not list((tmp_path / ".parts").rglob("*.jsonl"))


def test_bad_inputs_are_named(dataset, tmp_path):
    from eval import methods as M

    with pytest.raises(ValueError, match="unknown method 'nope'"):
        M.expand("no-movement,nope")
    with pytest.raises(FormatError, match="policy-missing.zip"):
        M.expand("learned:missing")
    with pytest.raises(ValueError, match="mode"):
        P.EvalConfig(mode="fast")
    empty = tmp_path / "empty"
    (empty / "scenes").mkdir(parents=True)
    (empty / "splits.yaml").write_text("train: []\ntest: [gone]\n")
    assert P.dataset_scenes(empty) == []
    # A splits.yaml from before the validation split has an empty val split; another missing list is an error.
    assert P.dataset_scenes(empty, "val") == []
    (empty / "splits.yaml").write_text("train: []\n")
    with pytest.raises(FormatError, match="missing the 'test' list"):
        P.dataset_scenes(empty)
    with pytest.raises(ValueError, match="split"):
        P.EvalConfig(split="validation")


def test_the_validation_split_is_evaluated_apart_from_test(dataset, tmp_path):
    from eval.cli import main

    data = dataset
    splits = fileio.read_yaml(data / "splits.yaml")
    moved = tmp_path / "val-data"
    shutil.copytree(data, moved)
    fileio.write_yaml(moved / "splits.yaml", {"train": [], "val": splits["test"], "test": []})
    assert [sid for sid, _ in P.dataset_scenes(moved, "val")] == splits["test"]
    out = tmp_path / "report"
    assert main(["--data", str(moved), "--split", "val", "--methods", "no-movement", "--out", str(out),
                 "--workers", "1", "--starts", "2", "--no-frames", "--stop-rule", "ambiguity"]) == 0
    assert "val scene(s)" in (out / "report.md").read_text()
    assert main(["--data", str(moved), "--methods", "no-movement", "--out", str(tmp_path / "r2"), "--workers", "1",
                 "--no-frames", "--stop-rule", "ambiguity"]) == 2  # the test split is empty here


# ------------------------------------------------------------------ command line


def test_cli_writes_the_report_and_metrics(dataset, tmp_path):
    from eval.cli import main
    from eval.report_results import load_results

    out = tmp_path / "report"
    rc = main(["--data", str(dataset), "--methods", "no-movement,scene-descent,turn-around", "--out", str(out),
               "--starts", "3", "--workers", "1", "--max-steps", "30", "--no-frames"])
    assert rc == 0
    for name in ("report.html", "report.md", "metrics.json", "metrics.csv", "per_scene.csv", "curve.csv"):
        assert (out / name).is_file(), name
    metrics = json.loads((out / "metrics.json").read_text())
    res = load_results(out / "results")
    for row in metrics["overall"]:
        s = summarise(res.episodes[(row["stream"], row["method"])])
        assert row["accuracy"] == s["accuracy"] and row["episodes"] == 3
    assert metrics["curves"][0]["limit"][-1] == 30
    md = (out / "report.md").read_text()
    assert "Fine-scale accuracy" in md and "Coarse-scale accuracy" in md and "look-ahead" in md
    assert main(["--data", str(dataset), "--methods", "nope", "--out", str(out)]) == 2
    assert main(["--data", str(dataset), "--methods", "random", "--out", str(out), "--stop-rule", "magic"]) == 2
    # Another stop rule: new results files (the settings differ) and the report says which rule ran.
    other = tmp_path / "motion-rule"
    rc = main(["--data", str(dataset), "--methods", "random", "--out", str(other), "--starts", "3", "--workers", "1",
               "--max-steps", "30", "--no-frames", "--stop-rule", "ambiguity-motion"])
    assert rc == 0
    head = json.loads((other / "results" / "dense" / "random" / f"{res.scenes[0]}.jsonl").open().readline())
    assert head["protocol"]["env_overrides"] == [["stop_rule", "ambiguity-motion"]]
    assert "changed from the defaults: stop_rule=ambiguity-motion" in (other / "report.md").read_text()
    history = json.loads((other / "run.json").read_text())["history"]
    assert len(history) == 1 and history[0]["episodes_run"] == 3


def test_cli_runs_both_stop_rules_into_their_own_folders_and_writes_the_summaries(dataset, scene, tmp_path):
    """``--stop-rule both``: the default rule and the paper's, each in OUT/<rule>/ with its own settings keys, the
    report with both side by side in OUT, the committed summaries with --summary-out; a run with another rule
    into a folder that holds one is refused; naming the default rule keeps the default's settings keys."""
    from eval.cli import main, parse_stop_rules, with_stop_rule
    from eval.results_summary import read_summary

    assert parse_stop_rules("both") == ["ambiguity", "paper"] and parse_stop_rules(None) == []
    with pytest.raises(ValueError, match="unknown stop rule"):
        parse_stop_rules("paper,magic")
    plain = P.plan_units({"dense": [scene]}, ["random"], P.EvalConfig(), tmp_path / "k")
    named = P.plan_units({"dense": [scene]}, ["random"], with_stop_rule(P.EvalConfig(), "ambiguity"), tmp_path / "k")
    paper = P.plan_units({"dense": [scene]}, ["random"], with_stop_rule(P.EvalConfig(), "paper"), tmp_path / "k")
    assert plain[0].key == named[0].key != paper[0].key

    out, dest = tmp_path / "both", tmp_path / "results" / "oracle"
    args = ["--data", str(dataset), "--methods", "random,no-movement", "--starts", "3", "--workers", "1",
            "--max-steps", "10", "--no-frames"]
    assert main(args + ["--out", str(out), "--stop-rule", "both", "--summary-out", str(dest)]) == 0
    keys = {}
    for rule in ("ambiguity", "paper"):
        head = json.loads((out / rule / "results" / "dense" / "random" / f"{scene[0]}.jsonl").open().readline())
        assert head["stop_rule"] == rule and (out / rule / "report.html").is_file()
        keys[rule] = head["settings_key"]
        s = read_summary(dest / "cached" / rule / "summary.json")
        assert s["stop_rule"] == rule and s["methods"]["random"]["episodes"] == 3
        assert (dest / "cached" / rule / "report.md").is_file()
    assert keys["ambiguity"] != keys["paper"] and not (out / "results").exists()
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["stop_rules"] == ["ambiguity", "paper"] and "paper" in metrics["rule_differences"]
    assert (dest / "cached" / "report.md").is_file()
    # A rerun reuses every file; --report-only rewrites the reports from the rule folders.
    assert main(args + ["--out", str(out), "--stop-rule", "both"]) == 0
    assert json.loads((out / "paper" / "run.json").read_text())["episodes_run"] == 0
    assert main(["--out", str(out), "--report-only", "--no-frames"]) == 0
    # One folder, one rule: another rule into a folder with results, or several into a single-rule folder, stop.
    assert main(args + ["--out", str(out / "ambiguity"), "--stop-rule", "paper"]) == 2
    assert main(args + ["--out", str(out / "ambiguity"), "--stop-rule", "paper,ambiguity"]) == 2
    assert json.loads((out / "ambiguity" / "results" / "dense" / "random" / f"{scene[0]}.jsonl").open().readline()
                      )["settings_key"] == keys["ambiguity"]  # untouched


def test_an_exported_policy_runs_as_a_method(scene, tmp_path):
    """The learned-policy path end to end with an untrained network (the shipped checkpoint may not exist yet):
    the environment gets the policy's observation settings and the episode is the policy's."""
    from eval import methods as M
    from policy.agent.train import _build_policy, export_policy, load_config

    cfg = load_config("cpu-small")
    path = export_policy(_build_policy(cfg), cfg, tmp_path / "policy-untrained.zip")
    name = f"learned:{path}"
    assert M.spec(name).paper_key == "learned" and "(full)" in M.spec(name).label
    cfg.env = dataclasses.replace(cfg.env, exploration_reward=0.0)  # the paper's "w/o R_e" settings
    ablated = export_policy(_build_policy(cfg), cfg, tmp_path / "policy-untrained-no-re.zip")
    assert M.spec(f"learned:{ablated}").paper_key == "learned-no-re"
    assert P.env_config(P.EvalConfig(), name).observation == cfg.env.observation
    units, facts = _run([name], scene, tmp_path / "out", max_steps=5, max_starts=2)
    eps = _episodes(units, name)
    assert len(eps) == 2 and all(s.action in (0, 1, 2) for e in eps for s in e.steps[1:])
    assert all(e.end_reason in ("stop-rule", "step-limit") for e in eps)  # a learned policy never stops itself


def test_a_sampled_policy_draws_from_its_distribution_and_repeats_under_a_seed(scene, tmp_path):
    """``learned-sampled:`` acts by drawing from the policy's action distribution with the episode's seeded
    generator: a rerun repeats every action, and an untrained (near-uniform) network draws more than one action."""
    from eval import methods as M
    from policy.agent.train import _build_policy, export_policy, load_config, load_policy

    cfg = load_config("cpu-small")
    path = export_policy(_build_policy(cfg), cfg, tmp_path / "policy-untrained.zip")
    name = f"learned-sampled:{path}"
    s = M.spec(name)
    assert M.is_learned(name) and s.sampled and "sampled" in s.label and s.paper_key == "learned"
    assert M.describe(name)["sampled"] is True and "sampled" not in M.describe(f"learned:{path}")
    runs = []
    for out in ("a", "b"):
        units, _ = _run([name], scene, tmp_path / out, max_steps=8, max_starts=3)
        runs.append([[st.action for st in e.steps[1:]] for e in _episodes(units, name)])
    assert runs[0] == runs[1]
    assert len({a for ep in runs[0] for a in ep}) > 1

    policy = load_policy(path)
    obs = _observation(scene, P.env_config(P.EvalConfig(), name))
    p = policy.action_probabilities(obs)
    assert p.shape == (3,) and abs(p.sum() - 1) < 1e-9 and (p > 0).all()
    assert int(np.argmax(p)) == policy.act(obs, deterministic=True)
    draws = [policy.sample(obs, rng) for rng in (np.random.default_rng(5), np.random.default_rng(5)) for _ in range(600)]
    assert draws[:600] == draws[600:]  # the caller's generator alone decides the draw
    freq = np.bincount(draws[:600], minlength=3) / 600
    assert np.abs(freq - p).max() < 0.08  # ~4 standard errors of a 600-draw frequency


def _observation(scene, env_config):
    """The first observation of an episode in the scene."""
    from policy.agent.env import ActiveLocalizationEnv

    env = ActiveLocalizationEnv(scenes=[scene[1]], config=env_config)
    obs, _ = env.reset(seed=0)
    env.close()
    return obs


def test_the_report_says_which_scenes_lack_a_default_stage(tmp_path):
    from aclkit import fileio
    from aclkit.stages import SCENE_STAGES
    from eval.cli import built_unlike_default

    scenes = []
    for sid, stages in (("full", list(SCENE_STAGES)), ("unlit", [s for s in SCENE_STAGES if s != "shade"]),
                        ("by-hand", None)):
        d = tmp_path / sid
        d.mkdir()
        if stages is not None:
            fileio.write_json(d / "manifest.json", {"stages": stages})
        scenes.append((sid, d))
    notes = built_unlike_default(scenes)
    assert len(notes) == 1 and notes[0].startswith("unlit was built without the shade stage"), notes


def test_the_report_names_missing_test_scenes_and_why_a_build_failed(tmp_path):
    from aclkit import fileio
    from aclkit.scene_format import partial_folder, write_build_failure
    from eval.cli import missing_scene_notes

    fileio.write_yaml(tmp_path / "splits.yaml", {"train": [], "test": ["a", "b", "c"]})
    partial_folder(tmp_path / "scenes" / "b").mkdir(parents=True)
    write_build_failure(tmp_path / "scenes" / "b", "qa", "QA failed: 1 frame(s) ...")
    notes = missing_scene_notes(tmp_path, {"a"})
    assert len(notes) == 2 and notes[0].startswith("2 of the 3 test scenes") and notes[0].endswith(": b, c."), notes
    assert notes[1].startswith("The build of b failed at qa: QA failed: 1 frame(s) ..."), notes
    assert missing_scene_notes(tmp_path, {"a", "b", "c"}) == []
