"""Run benchmarks and write ``benchmarks/results/<name>.json``.

A benchmark is a file ``benchmarks/bench_<name>.py`` with ``run() -> dict``
returning ``{"name", "metrics": {metric: {"value", "unit"}}, "settings"}``.
Where a baseline exists it is measured in the same run and reported as a
ratio, which survives a noisy machine better than absolute times.
"""

from __future__ import annotations

import importlib.util
import os
import platform
import sys
import time
import traceback
from pathlib import Path
from typing import Sequence

from aclkit import fileio
from aclkit.recipe import REPO_ROOT

# benchmarks/ is loaded by file path, not imported as a package: Dash (an
# Open3D dependency) installs an unrelated top-level package named
# `benchmarks` that would shadow ours.
BENCH_DIR = REPO_ROOT / "benchmarks"
RESULTS_DIR = BENCH_DIR / "results"


def available(bench_dir: Path = BENCH_DIR) -> list[str]:
    return sorted(p.stem.removeprefix("bench_") for p in bench_dir.glob("bench_*.py"))


def load(name: str, bench_dir: Path = BENCH_DIR):
    """The module of ``benchmarks/bench_<name>.py``."""
    path = bench_dir / f"bench_{name}.py"
    spec = importlib.util.spec_from_file_location(f"aclkit_bench_{name}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def bench_scene(patterns: Sequence[str], needs: Sequence[str], what: str) -> Path:
    """The scene folder a benchmark measures: ``$ACL_BENCH_SCENE`` when set, else the first folder matching
    ``patterns`` (globs under the repository, tried in order) that holds every file of ``needs``."""
    if os.environ.get("ACL_BENCH_SCENE"):
        return Path(os.environ["ACL_BENCH_SCENE"])
    for pattern in patterns:
        for found in sorted(REPO_ROOT.glob(pattern)):
            if all((found / n).is_file() for n in needs):
                return found
    raise FileNotFoundError(f"no {what} with {', '.join(needs)} matches {', '.join(patterns)}: build one "
                            "(`make dataset RECIPE=acl-synthetic`) or set ACL_BENCH_SCENE")


def bench_scene_id(root: Path) -> str:
    """The scene's id from its scene.yaml (a copied folder's name need not be it)."""
    yaml = root / "scene.yaml"
    return str(fileio.read_yaml(yaml).get("scene_id", root.name)) if yaml.is_file() else root.name


def machine() -> dict:
    return {"cpu_count": os.cpu_count(), "affinity_cpus": len(os.sched_getaffinity(0)),
            "processor": platform.processor() or platform.machine(), "python": platform.python_version()}


def check_result(result: dict, name: str) -> None:
    if result.get("name") != name or not isinstance(result.get("metrics"), dict) or not result["metrics"]:
        raise ValueError(f"benchmark {name}: run() must return name={name!r} and a non-empty 'metrics' dict")
    for metric, entry in result["metrics"].items():
        if not (isinstance(entry, dict) and "value" in entry and "unit" in entry):
            raise ValueError(f"benchmark {name}: metric {metric!r} needs 'value' and 'unit'")


def run_benchmarks(names: list[str] | None = None, bench_dir: Path = BENCH_DIR,
                   results_dir: Path = RESULTS_DIR) -> int:
    """Run the named benchmarks (default: all); returns a process exit code."""
    names = names or available(bench_dir)
    unknown = sorted(set(names) - set(available(bench_dir)))
    if unknown:
        print(f"unknown benchmark(s) {unknown}; available: {available(bench_dir)}", file=sys.stderr)
        return 2
    failed = 0
    for name in names:
        print(f"== benchmark {name}", flush=True)
        start = time.perf_counter()
        try:
            result = load(name, bench_dir).run()
            check_result(result, name)
        except Exception:
            traceback.print_exc()
            failed += 1
            continue
        result["machine"] = machine()
        result["wall_s"] = round(time.perf_counter() - start, 2)
        result["date"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        fileio.write_json(results_dir / f"{name}.json", result)
        for metric, entry in result["metrics"].items():
            print(f"  {metric:<40} {entry['value']!s:>12} {entry['unit']}")
    return 1 if failed else 0
