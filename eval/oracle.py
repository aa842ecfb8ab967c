"""The oracle ceiling: the shortest action sequence to a correct stop, planned with the true pose and the lattice.

Not a method, and never reported as one: it is *given* what no policy has --
the true start pose and the scene's pose lattice, i.e. where the cached
perception gives which estimate and where the stop rule fires -- and searches
for the shortest sequence of the environment's actions (forward 20 cm, turn
left / right 30 deg) after which the stop rule fires on a correct estimate
(within ``success_cm`` / ``success_deg``, 5 cm / 5 deg). What fraction of the
test starts it solves within the step limit, and in how many steps, is the
ceiling of any policy with this perception, stop rule and step limit: a
policy can only do worse (it does not know its pose, and its motion is
noisy). The report shows it per scene beside the methods (``eval.report``).

The search (``policy.agent.lattice_search``, where it lives so that the
training teacher ``policy.agent.teacher`` uses the same one) is a
breadth-first search over the poses the actions reach from the start with
**nominal, noise-free motion** (the motion model's mean; the real steps are
noisy, so a real agent may need more or fewer steps; the ceiling is the
noise-free one). A forward step is blocked exactly as the environment blocks
it, turns never collide, poses closer than ``key_m`` with the same heading
are one search state, and a pose where the stop rule fires on a *wrong*
estimate ends the episode there, so the search never passes through one.
Perception at a pose is the cached mode's, computed for whole search levels
at once (``LatticeVerdicts``; ``tests/test_oracle.py`` checks it against the
environment pose for pose).

Every plan is then replayed in the environment itself with the motion noise
set to zero (``replay``): the ceiling counts what that replay gives (it agrees
with the search unless a pose lies on a rounding boundary of the lattice
snap; disagreements are counted in ``replay_disagreements``). Only per-frame
stop rules are planned ("paper", "checked", "ambiguity"); "ambiguity-motion"
judges pairs of frames and has no ceiling here.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from aclkit.conventions import PlanarPose
from policy.agent.env import FRAME_RULES, EnvConfig, scene_data
# The search itself lives below eval, so the training teacher (policy.agent.teacher) uses the same one.
from policy.agent.lattice_search import (LatticeVerdicts, OracleConfig, OraclePlan, noise_free,  # noqa: F401
                                         plan)

ORACLE_NAME = "oracle ceiling"  # how the report names it (never a method name of eval.methods)


def replay(env, start: PlanarPose, actions: Sequence[int]) -> tuple[bool, int]:
    """Run ``actions`` from ``start`` in ``env`` (an ``ActiveLocalizationEnv`` with noise-free motion): (a correct
    stop right after the last action and not before, the steps taken)."""
    _, info = env.reset(seed=0, options={"start": start})
    if info["confident"]:
        return bool(info["success"]) and not actions, 0
    for i, a in enumerate(actions):
        _, _, terminated, truncated, info = env.step(int(a))
        if terminated or truncated:
            return bool(terminated and info["success"] and i == len(actions) - 1), i + 1
    return False, len(actions)


def scene_ceiling(scene_dir: str | Path, starts: Sequence[PlanarPose], config: EnvConfig,
                  oracle: OracleConfig = OracleConfig()) -> dict[str, Any]:
    """The oracle on every start of one scene: its success rate, the mean steps of its successes, per start."""
    from policy.agent.env import ActiveLocalizationEnv

    cfg = noise_free(config)
    verdicts = LatticeVerdicts(scene_dir, cfg)
    data = scene_data(str(Path(scene_dir).resolve()), cfg.hard_start_distance_m, cfg.hard_start_ucd)
    env = ActiveLocalizationEnv([scene_dir], dataclasses.replace(cfg, start="uniform")) if oracle.verify else None
    plans, disagree = [], 0
    for s in starts:
        p = plan(verdicts, data.tmap, s, cfg, oracle)
        if env is not None and (p.reached or p.ended_by == "wrong-stop-at-start"):
            ok, _ = replay(env, s, p.actions)
            p.replay_agrees = ok == p.reached
            if not p.replay_agrees:
                disagree += 1
                p.reached = ok
        plans.append(p)
    steps = [p.steps for p in plans if p.reached]
    return {"starts": len(plans), "reached": len(steps),
            "accuracy": 100.0 * len(steps) / len(plans) if plans else None,
            "steps": float(np.mean(steps)) if steps else None,
            "replay_disagreements": disagree, "max_steps": cfg.max_steps, "stop_rule": cfg.stop_rule,
            "per_start": [{"start": [p.start.x, p.start.y, p.start.yaw], "reached": p.reached, "steps": p.steps,
                           "ended_by": p.ended_by, "states": p.states} for p in plans]}


# ------------------------------------------------------------------ the report's ceiling


def results_env_config(header: dict[str, Any], stop_rule: str) -> EnvConfig:
    """The environment settings the evaluation ran with, from a results file's header (``eval.protocol``)."""
    from policy.agent.env import with_overrides

    proto = header.get("protocol", {}) or {}
    th = proto.get("thresholds", {}) or {}
    env = EnvConfig(mode="cached", max_steps=int(proto.get("max_steps", 100)), start="test", stop_rule=stop_rule,
                    success_cm=float(th.get("fine_cm", 5.0)), success_deg=float(th.get("fine_deg", 5.0)))
    overrides = dict((k, v) for k, v in (proto.get("env_overrides") or []))
    return with_overrides(env, overrides) if overrides else env


def results_ceilings(res, cache: Path | None = None, oracle: OracleConfig = OracleConfig()) -> dict[str, Any]:
    """The oracle ceiling of every scene of a loaded evaluation (``eval.report_results.Results``) on the starts
    its dense-stream episodes ran from: {"scenes": {scene: scene_ceiling(...) or {"unavailable": reason}},
    "overall": {starts, reached, accuracy, steps}}. ``cache``: a JSON file of earlier answers (keyed by the
    scene's lattice and starts and the settings), read and rewritten.
    """
    import hashlib
    import json

    from aclkit import fileio
    from aclkit.uncertainty_format import lattice_path

    rule = res.stop_rule
    starts: dict[str, dict[int, PlanarPose]] = {}
    for (stream, _method), eps in res.episodes.items():
        if stream != "dense":
            continue
        for e in eps:
            starts.setdefault(e.scene, {})[e.start_index] = PlanarPose(*e.steps[0].pose)
    known = fileio.read_json(cache) if cache is not None and Path(cache).is_file() else {}
    out: dict[str, Any] = {}
    for scene, by_index in sorted(starts.items()):
        d = res.scene_dirs.get(scene)
        if FRAME_RULES.get(rule) != rule:
            out[scene] = {"unavailable": f"stop rule {rule!r} judges pairs of frames: no ceiling planned"}
            continue
        if d is None or not lattice_path(d).is_file():
            out[scene] = {"unavailable": "scene folder or its pose lattice not found"}
            continue
        header = next((h for h in res.headers if h.get("scene") == scene), res.headers[0] if res.headers else {})
        config = results_env_config(header, rule)
        poses = [by_index[i] for i in sorted(by_index)]
        record = {"lattice": hashlib.sha256(lattice_path(d).read_bytes()).hexdigest(), "rule": rule,
                  "config": repr(config), "oracle": repr(oracle),
                  "starts": [[round(p.x, 6), round(p.y, 6), round(p.yaw, 6)] for p in poses]}
        key = hashlib.sha256(json.dumps(record, sort_keys=True).encode()).hexdigest()[:16]
        if known.get(scene, {}).get("key") != key:
            known[scene] = {"key": key, **scene_ceiling(d, poses, config, oracle)}
        out[scene] = {k: v for k, v in known[scene].items() if k != "key"}
    if cache is not None and out:
        fileio.write_json(cache, known)
    done = [v for v in out.values() if "unavailable" not in v]
    n, reached = sum(v["starts"] for v in done), sum(v["reached"] for v in done)
    steps = [s["steps"] for v in done for s in v["per_start"] if s["reached"]]
    return {"scenes": out, "overall": {"starts": n, "reached": reached,
                                       "accuracy": 100.0 * reached / n if n else None,
                                       "steps": float(np.mean(steps)) if steps else None}}


def ceiling_line(ceiling: dict[str, Any], max_steps: int) -> str:
    """The report's sentence under Table 1."""
    o = ceiling["overall"]
    if not o["starts"]:
        reasons = sorted({v["unavailable"] for v in ceiling["scenes"].values() if "unavailable" in v})
        return "Oracle ceiling: not available (" + "; ".join(reasons) + ")."
    steps = "-" if o["steps"] is None else f"{o['steps']:.1f}"
    return (f"Oracle ceiling (not a method): {o['accuracy']:.1f} % of the same {o['starts']} starts end with the stop "
            f"rule firing on a correct estimate (5 cm / 5°) within {max_steps} steps, in {steps} steps on average, "
            f"for a planner that is given the true pose and the pose lattice (where the relocaliser and the stop "
            f"rule succeed) and takes the shortest noise-free action sequence there (eval/oracle.py). No policy "
            f"with this perception, stop rule and step limit can do better than this; per scene in the per-scene "
            f"table.")
