"""The evaluation protocol: every method from every stored test start of every test scene.

Per test scene, the stored test starts (``test_starts.txt``, 100 by the
paper's rule) are run by every method in ``ActiveLocalization-v0`` with the
same motion, stop rule (camera uncertainty below 5 cm / 5 deg, also checked
on the start frame) and step limit (100). Success is the final estimate
within 5 cm / 5 deg of the truth (and 20 cm / 90 deg for the coarse table).

Seeds: the episode from start i of scene s is seeded with
``SeedSequence([seed, crc32(s), i])``, the same for every method (common
random numbers: the methods see the same motion-noise draws as far as they
take the same actions) and independent of how episodes are spread over
processes, so a rerun with any number of workers reproduces the same
records exactly.

Layout of ``out``::

    results/<stream>/<method>/<scene>.jsonl   one file per stream x method x scene (eval.episodes)
    results/.parts/...                        finished chunks of unfinished files (resume points)
    run.json                                  the last run: settings, wall time, workers

One folder holds one stop rule (the header's ``stop_rule``; ``results_stop_rules``): ``eval.cli`` runs
several rules each in its own folder ``<out>/<rule>/``. The rule is part of every settings key (the
environment's settings), so a results file is never reused under another rule.

A results file is written atomically once all its episodes are done; a rerun
skips files whose settings key (method settings, environment settings, the
protocol's settings, the scene's uncertainty files, the starts) matches and
redoes the others. Work is spread over spawned processes in chunks of a few
episodes; finished chunks are kept, so an interrupted run resumes where it
stopped.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import shutil
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from aclkit import fileio
from aclkit.executor import ExecutorConfig, run_tasks
from aclkit.conventions import PlanarPose, planar_from_world_from_cam, pose_error, world_from_cam_planar
from aclkit.fileio import FormatError
from aclkit.recipe import SPLITS
from aclkit.scene_format import SceneLayout
from eval import methods as M
from eval.episodes import Episode, StepRecord, Thresholds, read_header, read_results, write_results

log = logging.getLogger("aclkit.eval")

STREAMS = ("dense", "sparse")


@dataclass(frozen=True)
class EvalConfig:
    """The protocol's settings, defaults in one place."""

    mode: str = "cached"  # the environment's perception: "cached" (pose lattice) or "live" (render + localise + ICP)
    # cached mode: a lattice frame the episode reads again: "frozen" (the lattice's draw again, the default) or
    # "live" (perceived live at the true pose: episode lengths then match live mode's; docs/results.md)
    revisits: str = "frozen"
    max_steps: int = 100  # the paper's step limit
    seed: int = 0
    workers: int = 0  # processes; 0: one per available core; 1: in this process
    ray_address: str | None = None  # a Ray cluster (else RAY_ADDRESS, if set): one Ray task per chunk
    chunk_episodes: int = 10  # episodes per work item (each finished item is a resume point)
    max_starts: int | None = None  # only the first N stored test starts per scene (quick runs)
    split: str = "test"  # the dataset split evaluated: "val" while tuning, "test" for final numbers only
    thresholds: Thresholds = field(default_factory=Thresholds)
    env_overrides: tuple[tuple[str, Any], ...] = ()  # extra EnvConfig fields by name, e.g. (("sigma_yaw_deg", 0),)

    def __post_init__(self) -> None:
        if self.mode not in ("cached", "live"):
            raise ValueError(f"EvalConfig.mode must be 'cached' or 'live', got {self.mode!r}")
        from aclkit.recipe import coerce_option
        from policy.agent.env import Revisits

        coerce_option(self, "revisits", Revisits)
        if self.max_steps < 1 or self.chunk_episodes < 1 or self.workers < 0:
            raise ValueError("EvalConfig: max_steps and chunk_episodes must be >= 1, workers >= 0")
        if self.max_starts is not None and self.max_starts < 1:
            raise ValueError(f"EvalConfig.max_starts must be >= 1, got {self.max_starts}")
        if self.split not in SPLITS:
            raise ValueError(f"EvalConfig.split must be one of {SPLITS}, got {self.split!r}")


def episode_seed(seed: int, scene_id: str, start_index: int) -> int:
    return int(np.random.SeedSequence([seed, zlib.crc32(scene_id.encode()), start_index]).generate_state(1)[0])


def env_config(config: EvalConfig, method: str):
    """The ``EnvConfig`` a method runs with: the protocol's settings, the method's observation settings."""
    from policy.agent.env import EnvConfig, with_overrides

    env = EnvConfig(mode=config.mode, revisits=config.revisits, max_steps=config.max_steps, start="test",
                    relocaliser_threads=1,
                    success_cm=config.thresholds.fine_cm, success_deg=config.thresholds.fine_deg)
    obs = M.observation_config(method)
    if obs is not None:
        env = dataclasses.replace(env, observation=obs)
    return with_overrides(env, dict(config.env_overrides))


# ------------------------------------------------------------------- one episode


def _record(info: dict, estimate: np.ndarray | None, action: int | None, th: Thresholds) -> StepRecord:
    pose = tuple(float(v) for v in info["pose"])
    truth = world_from_cam_planar(PlanarPose(*pose))
    if estimate is not None and np.all(np.isfinite(estimate)):
        err_deg, err_cm = pose_error(estimate, truth)
        try:
            p = planar_from_world_from_cam(estimate)
            est = (p.x, p.y, p.yaw)
        except ValueError:  # an estimate looking straight up or down: no planar heading
            est = (float(estimate[0, 3]), float(estimate[1, 3]), float("nan"))
    else:
        err_deg = err_cm = float("inf")
        est = None
    return StepRecord(step=int(info["step"]), pose=pose, estimate=est, error_deg=float(err_deg),
                      error_cm=float(err_cm), success=bool(err_deg < th.fine_deg and err_cm < th.fine_cm),
                      coarse_success=bool(err_deg < th.coarse_deg and err_cm < th.coarse_cm),
                      cu_deg=float(info["cu_deg"]), cu_cm=float(info["cu_cm"]), confident=bool(info["confident"]),
                      action=action, collided=bool(info.get("collided", False)))


def run_episode(env, policy, scene_id: str, start_index: int, start: PlanarPose, seed: int,
                thresholds: Thresholds) -> Episode:
    """One episode of ``policy`` in ``env`` (an ``ActiveLocalizationEnv`` holding ``scene_id``)."""
    t0, c0 = time.perf_counter(), time.process_time()
    obs, info = env.reset(seed=seed, options={"scene": scene_id, "start": start})
    policy.reset(env, obs, info)
    uses_stop_rule = getattr(policy, "uses_stop_rule", True)
    records = [_record(info, policy.estimate(info), None, thresholds)]
    records[-1].reported = policy.reported(records)
    end = "stop-rule" if (uses_stop_rule and info["confident"]) else None
    limit = env.config.max_steps
    while end is None:
        action = policy.act(obs, info)
        if action is None:
            end = "policy-stop"
            break
        obs, _, terminated, truncated, info = env.step(action)
        if hasattr(policy, "observe"):
            policy.observe(obs, info)
        records.append(_record(info, policy.estimate(info), int(action), thresholds))
        records[-1].reported = policy.reported(records)
        if uses_stop_rule and terminated:
            end = "stop-rule"
        elif truncated or len(records) - 1 >= limit:
            end = "step-limit"
    return Episode(policy.name, scene_id, start_index, seed, records, end, time.perf_counter() - t0,
                   time.process_time() - c0, policy.lookahead_queries, policy.extra())


# ------------------------------------------------------------------- work items

_ENVS: dict[tuple, Any] = {}
_POLICIES: dict[str, Any] = {}


def _init_worker() -> None:
    """A spawned worker: one thread for every numeric library (the workers are the parallelism)."""
    import numba

    numba.set_num_threads(1)
    from aclkit.runtime import import_mitsuba

    import_mitsuba()
    import drjit

    drjit.set_thread_count(1)  # the renderer's own pool
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass


def _env_for(scene_dir: str, env_cfg) -> Any:
    from policy.agent.env import ActiveLocalizationEnv

    key = (scene_dir, env_cfg)
    if key not in _ENVS:
        _ENVS[key] = ActiveLocalizationEnv([scene_dir], config=env_cfg)
    return _ENVS[key]


_WORKER_READY = False


def run_chunk(task: dict[str, Any]) -> dict[str, Any]:
    """Run the episodes of one work item and write them (atomically) to its part file.

    Idempotent (the executor may run it again after a lost worker): a rerun rewrites the same part file.
    """
    global _WORKER_READY
    if task["one_thread"] and not _WORKER_READY:
        _init_worker()
        _WORKER_READY = True
    config: EvalConfig = task["config"]
    env = _env_for(task["scene_dir"], task["env_config"])
    if task["method"] not in _POLICIES:
        _POLICIES[task["method"]] = M.make_policy(task["method"])
    policy = _POLICIES[task["method"]]
    episodes = []
    for index, start in zip(task["start_indices"], task["starts"]):
        seed = episode_seed(config.seed, task["scene_id"], index)
        ep = run_episode(env, policy, task["scene_id"], index, PlanarPose(*start), seed, config.thresholds)
        ep.method = task["method"]
        episodes.append(ep)
    write_results(task["part"], {"settings_key": task["key"], "part": True}, episodes)
    return {"part": task["part"], "episodes": len(episodes), "wall_s": sum(e.wall_s for e in episodes)}


# ------------------------------------------------------------------- the run


@dataclass
class Unit:
    """One results file: a method on a scene of a stream."""

    stream: str
    method: str
    scene_dir: Path
    scene_id: str
    starts: list[PlanarPose]
    key: str
    path: Path


def _file_digest(path: Path) -> str:
    return fileio.sha256_file(path) if path.is_file() else "missing"


def scene_fingerprint(scene_dir: Path) -> dict[str, str]:
    """Checksums of what the evaluation reads of a scene (the uncertainty stage's outputs)."""
    from aclkit.uncertainty_format import camera_driven_path, lattice_path

    layout = SceneLayout(scene_dir)
    return {"lattice": _file_digest(lattice_path(scene_dir)), "camera_driven": _file_digest(camera_driven_path(scene_dir)),
            "test_starts": _file_digest(layout.test_starts), "relocaliser": _file_digest(layout.relocaliser)}


# Settings added after results were first written, with the value that gives the earlier behaviour: left out
# of the key while they hold it, so adding a switch does not invalidate (and rerun) every finished result.
KEY_OMITTED_AT_DEFAULT: dict[tuple[str, ...], Any] = {
    ("env", "observation", "motion_feedback"): False,
}


def _without_late_defaults(record: dict[str, Any]) -> dict[str, Any]:
    out = json.loads(json.dumps(record, default=str))  # a deep copy in JSON form
    for path, default in KEY_OMITTED_AT_DEFAULT.items():
        parent = out
        for key in path[:-1]:
            parent = parent.get(key) if isinstance(parent, dict) else None
        if isinstance(parent, dict) and path[-1] in parent and parent[path[-1]] == default:
            del parent[path[-1]]
    return out


def settings_key(record: dict[str, Any]) -> str:
    """What a results file was computed with, as a short hash of ``record`` (method, env, protocol, scene, starts)."""
    return hashlib.sha256(json.dumps(_without_late_defaults(record), sort_keys=True).encode()).hexdigest()[:16]


def plan_units(scenes: dict[str, list[tuple[str, Path]]], methods: Sequence[str], config: EvalConfig,
               results_dir: Path, starts_from: dict[str, Path] | None = None) -> list[Unit]:
    """The results files of a run. ``scenes``: stream -> [(scene id, scene folder)]; ``starts_from``: scene id ->
    the folder whose test starts every stream uses (the dense scene: a sparse variant runs the same starts)."""
    from aclkit.uncertainty_format import read_test_starts

    units = []
    described = {m: M.describe(m) for m in methods}
    for stream, items in scenes.items():
        for scene_id, scene_dir in items:
            start_dir = (starts_from or {}).get(scene_id, scene_dir)
            starts = read_test_starts(start_dir)
            if config.max_starts is not None:
                starts = starts[:config.max_starts]
            fp = scene_fingerprint(scene_dir)
            for method in methods:
                env_cfg = env_config(config, method)
                record = {"method": described[method], "env": dataclasses.asdict(env_cfg),
                          "protocol": {k: v for k, v in dataclasses.asdict(config).items()
                                       if k not in ("workers", "ray_address", "chunk_episodes", "max_starts",
                                                    "split")},
                          "scene": fp, "starts": [[round(p.x, 6), round(p.y, 6), round(p.yaw, 6)] for p in starts]}
                units.append(Unit(stream, method, Path(scene_dir), scene_id, starts, settings_key(record),
                                  results_dir / stream / _safe(method) / f"{scene_id}.jsonl"))
    return units


def _safe(name: str) -> str:
    return name.replace(":", "=").replace("/", "_")


def _unit_done(unit: Unit) -> bool:
    if not unit.path.is_file():
        return False
    try:
        head = read_header(unit.path)
    except FormatError:
        return False
    return head.get("settings_key") == unit.key and head.get("episodes") == len(unit.starts)


def available_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def run_units(units: list[Unit], config: EvalConfig, results_dir: Path, progress: bool = True) -> dict[str, Any]:
    """Run every unfinished unit; returns timing facts. Finished units are skipped, finished chunks reused."""
    parts_dir = results_dir / ".parts"
    todo = [u for u in units if not _unit_done(u)]
    tasks, unit_parts = [], {}
    for u in todo:
        parts = []
        for c0 in range(0, len(u.starts), config.chunk_episodes):
            idx = list(range(c0, min(len(u.starts), c0 + config.chunk_episodes)))
            part = parts_dir / u.stream / _safe(u.method) / u.scene_id / f"{u.key}-{idx[0]:04d}-{idx[-1]:04d}.jsonl"
            parts.append(part)
            if part.is_file():
                try:
                    if read_header(part).get("settings_key") == u.key:
                        continue
                except FormatError:
                    pass
            tasks.append({"config": config, "env_config": env_config(config, u.method), "method": u.method,
                          "scene_dir": str(u.scene_dir.resolve()), "scene_id": u.scene_id, "start_indices": idx,
                          "starts": [(p.x, p.y, p.yaw) for p in u.starts[c0:c0 + config.chunk_episodes]],
                          "key": u.key, "part": str(part)})
        unit_parts[id(u)] = parts
    ray_address = ExecutorConfig(ray_address=config.ray_address).resolved_ray_address()
    workers = config.workers or available_cores()
    workers = max(1, min(workers, len(tasks))) if tasks else 1
    for t in tasks:  # parallel workers (processes or Ray tasks) each use one thread per numeric library
        t["one_thread"] = workers > 1 or ray_address is not None
    total = sum(len(t["start_indices"]) for t in tasks)
    t0 = time.perf_counter()
    busy_s: dict[str, float] = {}
    # Each chunk writes its part file by path; only a small summary comes back (also from a Ray cluster,
    # whose workers must see results_dir on shared storage).
    executor = ExecutorConfig(workers=workers, ray_address=ray_address, cpus_per_task=1.0)
    for t, r in zip(tasks, run_tasks(run_chunk, tasks, executor, desc=f"episodes ({total})", unit="chunk",
                                     progress=progress)):
        busy_s[t["method"]] = busy_s.get(t["method"], 0.0) + r["wall_s"]
    wall = time.perf_counter() - t0
    for u in todo:
        episodes: list[Episode] = []
        for part in unit_parts[id(u)]:
            episodes += read_results(part)[1]
        write_results(u.path, {"settings_key": u.key, "stream": u.stream, "method": u.method, "scene": u.scene_id,
                               "scene_dir": str(u.scene_dir), "stop_rule": env_config(config, u.method).stop_rule,
                               "protocol": _jsonable(dataclasses.asdict(config))},
                      episodes)
        shutil.rmtree(parts_dir / u.stream / _safe(u.method) / u.scene_id, ignore_errors=True)
    return {"wall_s": wall, "workers": workers, "ray_address": ray_address, "episodes_run": total, "units_run": len(todo),
            "units_skipped": len(units) - len(todo), "busy_s_by_method": busy_s}


def _jsonable(obj: Any) -> Any:
    return json.loads(json.dumps(obj, default=str))


def results_stop_rules(results_dir: Path) -> set[str]:
    """The stop rules of the finished results files under ``results_dir`` (empty: none yet)."""
    from eval.report_results import header_stop_rule

    rules = set()
    for path in Path(results_dir).glob("*/*/*.jsonl"):
        try:
            rules.add(header_stop_rule(read_header(path)))
        except FormatError:
            continue  # a damaged file is redone by the run anyway
    return rules


def dataset_scenes(data_dir: Path, split: str = "test", max_scenes: int | None = None) -> list[tuple[str, Path]]:
    """(scene id, folder) of a dataset's ``split`` that have their uncertainty outputs, in split order.

    Scenes of the split without ``uncertainty/lattice.npz`` or ``test_starts.txt`` are skipped with a warning
    (the dataset's uncertainty stage has not run on them yet). A ``splits.yaml`` written before the
    validation split has no ``val`` list: its val split is empty.
    """
    from aclkit.uncertainty_format import lattice_path

    splits = fileio.read_yaml(data_dir / "splits.yaml")
    if not isinstance(splits, dict) or (split != "val" and split not in splits):
        raise FormatError(data_dir / "splits.yaml", f"missing the {split!r} list")
    try:
        ids = list(splits.get(split) or [])
    except TypeError as e:
        raise FormatError(data_dir / "splits.yaml", f"the {split!r} entry is not a list") from e
    out = []
    for sid in ids:
        d = data_dir / "scenes" / sid
        if not d.is_dir():
            log.warning("%s: %s scene folder missing, skipped", d, split)
            continue
        if not lattice_path(d).is_file() or not SceneLayout(d).test_starts.is_file():
            log.warning("%s: no uncertainty outputs (lattice / test starts) yet, skipped", d)
            continue
        out.append((sid, d))
    return out[:max_scenes] if max_scenes else out
