"""Run independent tasks serially, on a local process pool, or on a Ray cluster.

``make dataset`` (one task per scene) and ``make eval`` (one task per batch of
episodes) hand their tasks here. Tasks write their results to shared storage
by path and return only a small summary, so nothing large travels through a
pool's pipes or Ray's object store. Every task must be idempotent: a task
that dies is retried, and a retry must find either nothing or a complete
result of its own (the dataset stages work in a hidden partial folder and
move it into place only once its manifest is written).

Backends:

* ``workers <= 1`` and no Ray address: the calling process, in order;
* ``workers > 1``: a local ``ProcessPoolExecutor`` (spawned processes; no
  daemons). A worker that dies breaks the pool; the tasks that did not
  finish are run again in a fresh pool, up to ``retries`` times;
* a Ray address (``ray_address`` or the ``RAY_ADDRESS`` environment
  variable; "local" starts a private single-machine Ray): one Ray task per
  item, retried by Ray itself (``max_retries``) when its worker dies.
"""

from __future__ import annotations

import logging
import os
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any, Callable, Sequence

from tqdm import tqdm

log = logging.getLogger("aclkit")


@dataclass(frozen=True)
class ExecutorConfig:
    workers: int = 1  # local processes; 1 = run in this process
    ray_address: str | None = None  # None: RAY_ADDRESS from the environment, if set
    retries: int = 2  # re-runs of a task whose process died
    cpus_per_task: float = 1.0  # Ray scheduling: a scene build uses its Blender threads, an episode batch one core

    def resolved_ray_address(self) -> str | None:
        return self.ray_address or os.environ.get("RAY_ADDRESS") or None


def run_tasks(fn: Callable[..., Any], items: Sequence[Any], config: ExecutorConfig = ExecutorConfig(),
              desc: str = "tasks", unit: str = "task", progress: bool = True) -> list[Any]:
    """``[fn(item) for item in items]``, on the configured backend, results in item order."""
    if not items:
        return []
    bar = dict(desc=desc, unit=unit, disable=not progress)
    address = config.resolved_ray_address()
    if address:
        return _run_ray(fn, items, config, address, bar)
    if config.workers <= 1:
        return [fn(item) for item in tqdm(items, **bar)]
    return _run_pool(fn, items, config, bar)


def _run_pool(fn, items, config: ExecutorConfig, bar: dict) -> list[Any]:
    import multiprocessing

    results: dict[int, Any] = {}
    todo = list(range(len(items)))
    bar = tqdm(total=len(items), **bar)
    for attempt in range(config.retries + 1):
        died: list[int] = []
        # spawn, not fork: workers must not inherit Open3D / Mitsuba / numba thread pools.
        with ProcessPoolExecutor(max_workers=config.workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = {pool.submit(fn, items[i]): i for i in todo}
            for fut in as_completed(futures):
                i = futures[fut]
                try:
                    results[i] = fut.result()
                    bar.update()
                except BrokenProcessPool:
                    died.append(i)
        if not died:
            break
        log.warning("%d task(s) lost with a dead worker process; retrying (attempt %d of %d)",
                    len(died), attempt + 1, config.retries)
        todo = sorted(died)
    bar.close()
    missing = [i for i in range(len(items)) if i not in results]
    if missing:
        raise RuntimeError(f"{len(missing)} task(s) failed after {config.retries} retries: a worker process kept dying "
                           f"(out of memory?); first: {items[missing[0]]!r}")
    return [results[i] for i in range(len(items))]


def _run_ray(fn, items, config: ExecutorConfig, address: str, bar: dict) -> list[Any]:
    import ray

    started = not ray.is_initialized()
    if started:
        if address == "local":
            ray.init(num_cpus=max(1, config.workers), include_dashboard=False, log_to_driver=False)
        else:
            ray.init(address=address, log_to_driver=False)
    try:
        remote = ray.remote(num_cpus=config.cpus_per_task, max_retries=config.retries, retry_exceptions=False)(fn)
        refs = [remote.remote(item) for item in items]
        index = {ref: i for i, ref in enumerate(refs)}
        results: dict[int, Any] = {}
        pending = list(refs)
        with tqdm(total=len(items), **bar) as shown:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                for ref in done:
                    results[index[ref]] = ray.get(ref)
                    shown.update()
        return [results[i] for i in range(len(items))]
    finally:
        if started:
            ray.shutdown()
