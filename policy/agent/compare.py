"""A small comparison of a trained policy with the random and turn-around agents, and cached vs live.

``python -m policy.agent.compare --policy policy/artifacts/policy-cpu-small.zip --scenes <scene> ...``
runs every agent from the same stored test starts (``<scene>/test_starts.txt``)
with the same per-episode seeds (so the same motion noise) and prints, per
agent: success rate at 5 cm / 5 deg of the final estimate, mean steps, the
fraction stopped by the stop rule, median final errors. ``--agreement N``
also runs N starts per scene in both modes (live and cached) and reports how
close the cached episodes are to the live ones: the same statistics side by
side, the stop-step distributions, and per-step agreement of the cached
perception with the live one along the live trajectories.

Agents:

* ``policy``: ``load_policy(path).act(obs)`` (deterministic); with ``--stochastic`` also
  ``policy-sampled``: ``TrainedPolicy.sample`` with a generator seeded per episode;
* ``random``: uniform actions from a seeded generator;
* ``turn-around`` (the paper's baseline): 12 left turns of 30 deg in place; the
  episode's estimate is that of the frame with the smallest camera uncertainty
  (max of deg and cm), or the one where the stop rule fired.

The full evaluation protocol and the other baselines are ``eval/`` (issue 8);
this module is what the policy side needs to show that the policy is better.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Protocol

import numpy as np
from tqdm import tqdm

from aclkit import fileio
from policy.agent.env import ActiveLocalizationEnv, EnvConfig, perceive_cached, scene_data
from policy.agent.motion import TURN_LEFT


class Agent(Protocol):
    name: str

    def begin(self, seed: int) -> None: ...

    def act(self, obs: dict[str, np.ndarray]) -> int: ...


class RandomAgent:
    name = "random"

    def begin(self, seed: int) -> None:
        self.rng = np.random.default_rng([seed, 7])

    def act(self, obs) -> int:
        return int(self.rng.integers(3))


class TurnAroundAgent:
    name = "turn-around"
    turns = 12

    def begin(self, seed: int) -> None:
        pass

    def act(self, obs) -> int:
        return TURN_LEFT


class PolicyAgent:
    def __init__(self, policy, name: str = "policy", deterministic: bool = True):
        self.policy, self.name, self.deterministic = policy, name, deterministic

    def begin(self, seed: int) -> None:
        self.rng = np.random.default_rng([seed, 11])  # sampled actions: seeded per episode, so episodes repeat

    def act(self, obs) -> int:
        if self.deterministic:
            return self.policy.act(obs, deterministic=True)
        return self.policy.sample(obs, self.rng)


@dataclass
class Episode:
    scene: str
    start: tuple[float, float, float]
    seed: int
    steps: int
    stopped: bool  # the stop rule fired
    success: bool
    error_cm: float
    error_deg: float
    stop_step: int | None
    trace: list[dict[str, Any]] | None = None  # per step: pose, has_estimate, confident, success (agreement runs)


def _result_info(agent: Agent, infos: list[dict[str, Any]]) -> dict[str, Any]:
    """The info whose estimate is the episode's answer."""
    if isinstance(agent, TurnAroundAgent) and not infos[-1]["confident"]:
        with_est = [i for i in infos if i["estimate"] is not None]
        if with_est:
            return min(with_est, key=lambda i: max(i["cu_deg"], i["cu_cm"]))
    return infos[-1]


def run_episode(env: ActiveLocalizationEnv, agent: Agent, scene: str, start, seed: int,
                keep_trace: bool = False) -> Episode:
    obs, info = env.reset(seed=seed, options={"scene": scene, "start": tuple(start)})
    agent.begin(seed)
    infos = [info]
    limit = TurnAroundAgent.turns if isinstance(agent, TurnAroundAgent) else env.config.max_steps
    done = False
    while not done and info["step"] < limit:
        obs, _, term, trunc, info = env.step(agent.act(obs))
        infos.append(info)
        done = term or trunc
    res = _result_info(agent, infos)
    trace = None
    if keep_trace:
        trace = [{"pose": i["pose"].tolist(), "has_estimate": i["estimate"] is not None, "confident": i["confident"],
                  "frame_confident": i["frame_confident"], "success": i["success"],
                  "estimate_xy": None if i["estimate"] is None else i["estimate"][:2, 3].tolist()} for i in infos]
    return Episode(info["scene"], tuple(float(v) for v in start), seed, int(info["step"]), bool(info["confident"]),
                   bool(res["success"]), float(res["error_cm"]), float(res["error_deg"]),
                   int(info["step"]) if info["confident"] else None, trace)


def summarise(episodes: list[Episode]) -> dict[str, Any]:
    err_cm = np.array([e.error_cm for e in episodes])
    err_deg = np.array([e.error_deg for e in episodes])
    stops = [e.stop_step for e in episodes if e.stop_step is not None]
    return {"episodes": len(episodes),
            "success_rate": float(np.mean([e.success for e in episodes])),
            "steps_mean": float(np.mean([e.steps for e in episodes])),
            "stop_rate": float(np.mean([e.stopped for e in episodes])),
            "median_error_cm": float(np.median(err_cm)), "median_error_deg": float(np.median(err_deg)),
            "stop_step_histogram": np.histogram(stops, bins=[0, 5, 10, 20, 40, 60, 80, 101])[0].tolist()}


def episode_plan(scenes: list[str], per_scene: int) -> list[tuple[str, tuple[float, float, float], int]]:
    """(scene id, start, seed) for the first ``per_scene`` test starts of every scene."""
    from aclkit.uncertainty_format import read_test_starts

    plan = []
    for s_i, scene in enumerate(scenes):
        starts = read_test_starts(scene)[:per_scene]
        plan += [(Path(scene).name, (p.x, p.y, p.yaw), 1000 * s_i + i) for i, p in enumerate(starts)]
    return plan


def run_agents(scenes: list[str], agents: list[Agent], env_config: EnvConfig, per_scene: int,
               policy_env_config: EnvConfig | None = None, keep_trace: bool = False,
               progress: bool = True) -> dict[str, list[Episode]]:
    plan = episode_plan(scenes, per_scene)
    out: dict[str, list[Episode]] = {}
    for agent in agents:
        cfg = policy_env_config if isinstance(agent, PolicyAgent) and policy_env_config else env_config
        env = ActiveLocalizationEnv(scenes, config=cfg)
        eps = []
        for scene, start, seed in tqdm(plan, desc=f"{agent.name} ({cfg.mode})", disable=not progress, unit="ep"):
            eps.append(run_episode(env, agent, scene, start, seed, keep_trace))
        out[agent.name] = eps
    return out


def step_agreement(scenes: list[str], live_episodes: list[Episode], env_config: EnvConfig,
                   repeat_live: int = 0) -> dict[str, Any]:
    """Along live trajectories: does the cached perception at the same true pose agree with the live one?

    ``repeat_live``: also perceive the first that many steps live once more (another RANSAC seed): the
    live mode's agreement with itself, the most any cache could reach.
    """
    from aclkit.conventions import PlanarPose, pose_error, world_from_cam_planar
    from policy.agent.env import perceive_live

    data = {Path(s).name: scene_data(str(Path(s).resolve()), env_config.hard_start_distance_m,
                                     env_config.hard_start_ucd) for s in scenes}

    def verdicts(p, pose: PlanarPose) -> tuple[bool, bool, bool]:
        conf = p.estimate is not None and p.stop  # the stop rule's per-frame verdict, whichever rule it is
        succ = False
        if p.estimate is not None:
            d, c = pose_error(p.estimate, world_from_cam_planar(pose))
            succ = d < env_config.success_deg and c < env_config.success_cm
        return p.estimate is not None, conf, succ

    def rates(pairs: list[tuple[tuple[bool, bool, bool], tuple[bool, bool, bool]]]) -> dict[str, float]:
        n = max(len(pairs), 1)
        return {"steps": len(pairs), **{f"{k}_agreement": sum(a[i] == b[i] for a, b in pairs) / n
                                        for i, k in enumerate(("has_estimate", "stop_rule", "success"))}}

    cached_pairs, live_pairs, dxy = [], [], []
    rng = np.random.default_rng(12345)
    for ep in live_episodes:
        for step in ep.trace or []:
            pose = PlanarPose(*step["pose"])
            live_v = (step["has_estimate"], step["frame_confident"], step["success"])
            p = perceive_cached(data[ep.scene], env_config, pose)
            cached_pairs.append((live_v, verdicts(p, pose)))
            if p.estimate is not None and step["estimate_xy"] is not None:
                dxy.append(float(np.hypot(*(p.estimate[:2, 3] - np.array(step["estimate_xy"])))))
            if len(live_pairs) < repeat_live:
                again = perceive_live(data[ep.scene], dataclasses.replace(env_config, mode="live"),
                                      world_from_cam_planar(pose), rng)
                live_pairs.append((live_v, verdicts(again, pose)))
    out = {"cached_vs_live": rates(cached_pairs),
           "estimate_position_difference_m_median": float(np.median(dxy)) if dxy else None}
    if repeat_live:
        out["live_vs_live"] = rates(live_pairs)
    return out


def _ks(a: list[int], b: list[int]) -> float | None:
    """Two-sample Kolmogorov-Smirnov distance of two step lists."""
    if not a or not b:
        return None
    grid = np.arange(0, 102)
    fa = np.searchsorted(np.sort(a), grid, side="right") / len(a)
    fb = np.searchsorted(np.sort(b), grid, side="right") / len(b)
    return float(np.abs(fa - fb).max())


def main(argv: list[str] | None = None) -> int:
    from policy.agent.train import load_policy

    ap = argparse.ArgumentParser(prog="python -m policy.agent.compare", description=__doc__.split("\n\n")[0])
    ap.add_argument("--policy", type=Path, help="exported policy zip (policy.agent.train.load_policy)")
    ap.add_argument("--scenes", nargs="+", required=True, help="held-out scene folders with test_starts.txt")
    ap.add_argument("--episodes", type=int, default=100, help="test starts per scene (0: only the agreement run)")
    ap.add_argument("--mode", default="cached", choices=["cached", "live"])
    ap.add_argument("--stochastic", action="store_true", help="also run the policy with sampled actions")
    ap.add_argument("--agreement", type=int, default=0, help="also compare live and cached on this many starts per scene")
    ap.add_argument("--repeat-live", type=int, default=0,
                    help="agreement run: perceive this many live steps twice (the live mode's self-agreement)")
    ap.add_argument("--out", type=Path, help="write the results as JSON")
    ap.add_argument("--torch-threads", type=int, default=1,
                    help="one policy step is a batch of 1: more threads only spin (default 1)")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(args.torch_threads)
    scenes = [str(Path(s).resolve()) for s in args.scenes]
    policy = load_policy(args.policy) if args.policy else None
    base = policy.env_config if policy else EnvConfig()
    env_cfg = dataclasses.replace(base, mode=args.mode, max_steps=100)
    agents: list[Agent] = [RandomAgent(), TurnAroundAgent()]
    if policy:
        agents.append(PolicyAgent(policy))
        if args.stochastic:
            agents.append(PolicyAgent(policy, "policy-sampled", deterministic=False))
    t0 = time.perf_counter()
    results = ({name: summarise(eps) for name, eps in run_agents(scenes, agents, env_cfg, args.episodes).items()}
               if args.episodes > 0 else {})
    report: dict[str, Any] = {"scenes": [Path(s).name for s in scenes], "mode": args.mode,
                              "episodes_per_scene": args.episodes, "policy": str(args.policy) if args.policy else None,
                              "policy_meta": policy.meta if policy else None, "agents": results}
    if args.agreement:
        agree: dict[str, Any] = {}
        for agent in agents:
            per_mode = {}
            for mode in ("live", "cached"):
                cfg = dataclasses.replace(env_cfg, mode=mode)
                per_mode[mode] = run_agents(scenes, [agent], cfg, args.agreement, keep_trace=True)[agent.name]
            live, cached = per_mode["live"], per_mode["cached"]
            agree[agent.name] = {
                "live": summarise(live), "cached": summarise(cached),
                "same_outcome_fraction": float(np.mean([a.success == b.success for a, b in zip(live, cached)])),
                "stop_step_ks_distance": _ks([e.steps for e in live if e.stopped], [e.steps for e in cached if e.stopped]),
                "per_step": step_agreement(scenes, live, dataclasses.replace(env_cfg, mode="cached"),
                                           repeat_live=args.repeat_live),
            }
        report["agreement"] = agree
    report["seconds"] = round(time.perf_counter() - t0, 1)
    text = json.dumps(report, indent=1)
    print(text)
    if args.out:
        fileio.write_json(args.out, report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
