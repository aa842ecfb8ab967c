"""Evaluation protocol: episodes per second in one process against two worker processes (cached perception).

A small set: the heuristic baselines with per-step work (Random, Camera-descent t+1 and t+2, Scene-descent,
Markov and Active Markov localisation) from 16 stored test starts of one test scene, step limit 100. The scene is
the first with uncertainty outputs (a real lattice) of acl-synthetic-test-00 (the full split's kind of scene:
longer episodes, so the start-up cost weighs less) and data/mini's test scene, otherwise the rule-made oracle
scene (``policy.fixtures.oracle_scene``). Both runs must give identical episodes (seeded per start,
independent of the worker count); the ratio serial / parallel wall time is the speed-up of 2 workers, which on
a 2-core machine bounds what the full test split gains. Spawned workers pay their imports and scene loading
once (measured separately); on the full split (thousands of episodes) that cost vanishes.
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

from aclkit.recipe import REPO_ROOT
from aclkit.uncertainty_format import lattice_path
from eval import protocol as P
from eval.episodes import read_results, summarise

METHODS = ["random", "camera-descent-t1", "camera-descent-t2", "scene-descent", "markov", "active-markov"]
STARTS = 16
SCENES = [(REPO_ROOT / "data" / "acl-synthetic" / "scenes" / "acl-synthetic-test-00", "data/acl-synthetic test-00"),
          (REPO_ROOT / "data" / "mini" / "scenes" / "mini-test-00", "data/mini test scene")]


def _run(scene: tuple[str, Path], out: Path, workers: int) -> tuple[float, dict]:
    config = P.EvalConfig(workers=workers, max_starts=STARTS, chunk_episodes=2)
    units = P.plan_units({"dense": [scene]}, METHODS, config, out)
    t0 = time.perf_counter()
    facts = P.run_units(units, config, out, progress=False)
    wall = time.perf_counter() - t0
    eps = {u.method: read_results(u.path)[1] for u in units}
    return wall, {"facts": facts, "episodes": eps}


def _strip(eps) -> list[str]:
    return [json.dumps({k: v for k, v in e.to_json().items() if k not in ("wall_s", "cpu_s")}) for e in eps]


def run() -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        ready = [(d, kind) for d, kind in SCENES if lattice_path(d).is_file()]
        if ready:
            (d, kind), = ready[:1]
            scene = (d.name, d)
        else:
            from policy.fixtures.oracle_scene import build_oracle_scene

            d = build_oracle_scene(tmp / "oracle-test-00", test_starts=STARTS)
            scene, kind = (d.name, d), "oracle scene (no processed acl-synthetic or mini test scene)"
        serial_s, serial = _run(scene, tmp / "serial", 1)
        parallel_s, parallel = _run(scene, tmp / "parallel", 2)
        # What two spawned workers cost before their first episode (imports, scene loading): one tiny chunk each.
        config = P.EvalConfig(workers=2, max_starts=2, chunk_episodes=1)
        units = P.plan_units({"dense": [scene]}, ["no-movement"], config, tmp / "startup")
        t0 = time.perf_counter()
        P.run_units(units, config, tmp / "startup", progress=False)
        startup_s = time.perf_counter() - t0
    same = all(_strip(serial["episodes"][m]) == _strip(parallel["episodes"][m]) for m in METHODS)
    n = STARTS * len(METHODS)
    metrics = {
        "serial_s": {"value": round(serial_s, 2), "unit": "s"},
        "two_workers_s": {"value": round(parallel_s, 2), "unit": "s"},
        "speedup_two_workers": {"value": round(serial_s / parallel_s, 2), "unit": "x"},
        "serial_episodes_per_s": {"value": round(n / serial_s, 3), "unit": "episodes/s"},
        "two_worker_startup_s": {"value": round(startup_s, 2), "unit": "s"},
        "speedup_two_workers_without_startup": {"value": round(serial_s / max(1e-9, parallel_s - startup_s), 2),
                                                "unit": "x"},
        "identical_episodes": {"value": bool(same), "unit": "bool"},
    }
    for m in METHODS:
        s = summarise(serial["episodes"][m])
        metrics[f"{m}_cpu_s_per_episode"] = {"value": round(s["cpu_s_per_episode"], 3), "unit": "s"}
        metrics[f"{m}_cpu_ms_per_frame"] = {"value": round(s["cpu_ms_per_frame"], 2), "unit": "ms"}
    return {"name": "eval", "metrics": metrics,
            "settings": {"scene": kind, "methods": METHODS, "starts": STARTS, "max_steps": 100, "mode": "cached",
                         "episodes": n}}
