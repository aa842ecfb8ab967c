"""`make dataset` serial vs 2 local worker processes vs 2 Ray workers, on the same 4-scene recipe.

Stages scene + scan (Blender scene build in a subprocess, then the scan plan):
the per-scene work that dominates a dataset build and parallelises across
scenes. The ratios say what spreading scenes buys on this machine; on a
2-core machine each Blender build already uses both cores part of the time,
so the ideal is below 2x. The Ray run is ``--ray-address local``, which the
executor starts in Ray's single-machine mode: every Ray process listens on
127.0.0.1 only (see ``aclkit/executor.py``).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import yaml

from aclkit import fileio
from orchestrate import build
from aclkit.executor import ExecutorConfig
from aclkit.recipe import recipe_path

STAGES = ("scene", "scan")


def _recipe(folder: Path) -> Path:
    """The embedded ``tiny`` recipe with four scenes (two per worker)."""
    data = fileio.read_yaml(recipe_path("tiny"))
    data["splits"] = {"train": 4, "test": 0}
    p = folder / "tiny-4.yaml"
    p.write_text(yaml.safe_dump(data))
    return p


def _timed(recipe: Path, out: Path, executor: ExecutorConfig) -> float:
    t = time.perf_counter()
    results = build.build_dataset(recipe, out, stages=STAGES, executor=executor)
    assert all(r.status == "complete" for r in results), [r.detail for r in results]
    return time.perf_counter() - t


def run() -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        recipe = _recipe(tmp)
        serial = _timed(recipe, tmp / "serial", ExecutorConfig(workers=1))
        pool = _timed(recipe, tmp / "pool", ExecutorConfig(workers=2))
        ray_s = _timed(recipe, tmp / "ray", ExecutorConfig(workers=2, ray_address="local"))
    return {
        "name": "scale_out",
        "metrics": {
            "serial_s": {"value": round(serial, 1), "unit": "s"},
            "pool_2_workers_s": {"value": round(pool, 1), "unit": "s"},
            "ray_2_workers_s": {"value": round(ray_s, 1), "unit": "s"},
            "speedup_pool": {"value": round(serial / pool, 2), "unit": "x"},
            "speedup_ray": {"value": round(serial / ray_s, 2), "unit": "x"},
        },
        "settings": {"scenes": 4, "stages": list(STAGES),
                     "ray": "local single-machine, bound to 127.0.0.1 only (includes Ray start-up)"},
    }
