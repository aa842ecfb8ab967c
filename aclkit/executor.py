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

Where Ray listens. Ray on Linux binds its gRPC servers (GCS, the raylet's
node and object managers, every worker's and the driver's core-worker
server) on all interfaces and its runtime-env agent on the machine's network
address, and advertises that address; it rewrites a node IP of 127.0.0.1 / localhost / ::1 (in
``ray.init(_node_ip_address=...)`` and ``ray start --node-ip-address``) to
it. Only its single-machine mode, the default on macOS and Windows and chosen
on Linux with ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``, keeps 127.0.0.1: every
process then binds 127.0.0.1 only (measured with Ray 2.60; such a head
accepts no other machine). So:

* "local" starts Ray in that mode with ``_node_ip_address="127.0.0.1"`` and
  ``address="local"`` (a bare ``ray.init()`` would instead join a cluster named
  by ``RAY_ADDRESS`` or the last ``ray start`` on the machine), and refuses to
  run if Ray reports any other node address;
* an address on loopback (``127.0.0.1:port``, ``localhost:port``) is
  connected to in that mode, so the driver dials 127.0.0.1 rather than the
  machine's address. A head for that is started with
  ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 ray start --head --node-ip-address=127.0.0.1``;
  a head started plainly should still take the connection (its GCS listens
  on loopback too; from Ray's code, not measured here);
* any other address is used as given.
"""

from __future__ import annotations

import logging
import os
from contextlib import contextmanager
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


# Ray's switch for its single-machine mode (ray._private.ray_constants.ENABLE_RAY_CLUSTERS_ENV_VAR): "0" makes
# the node address 127.0.0.1, and every Ray process then binds 127.0.0.1 only.
RAY_SINGLE_MACHINE_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"
LOOPBACK = "127.0.0.1"


def _is_loopback_host(address: str) -> bool:
    host = address.rsplit(":", 1)[0] if address.count(":") == 1 or address.startswith("[") else address
    return host.strip("[]").lower() in ("127.0.0.1", "localhost", "::1")


@contextmanager
def _ray_on_loopback():
    """Ray's single-machine mode while a driver starts or connects (see the module docstring).

    Ray reads the switch when it is first imported, so the module constant is set too; the processes
    ``ray.init`` starts inherit the environment variable. Both are restored afterwards, so that a later
    connection of this process to a real cluster advertises the machine's address again (once connected,
    Ray takes the driver's address from the node it joined, not from the switch).
    """
    from ray._private import ray_constants

    saved_env, saved_flag = os.environ.get(RAY_SINGLE_MACHINE_ENV), ray_constants.ENABLE_RAY_CLUSTER
    os.environ[RAY_SINGLE_MACHINE_ENV] = "0"
    ray_constants.ENABLE_RAY_CLUSTER = False
    try:
        yield
    finally:
        ray_constants.ENABLE_RAY_CLUSTER = saved_flag
        if saved_env is None:
            os.environ.pop(RAY_SINGLE_MACHINE_ENV, None)
        else:
            os.environ[RAY_SINGLE_MACHINE_ENV] = saved_env


def _init_ray(address: str, config: ExecutorConfig) -> None:
    import ray

    if address == "local":
        with _ray_on_loopback():
            ray.init(address="local", _node_ip_address=LOOPBACK, num_cpus=max(1, config.workers),
                     include_dashboard=False, log_to_driver=False)
        node_ip = ray.util.get_node_ip_address()
        if node_ip != LOOPBACK:
            ray.shutdown()
            raise RuntimeError(f"--ray-address local: Ray put its private cluster on {node_ip}, not {LOOPBACK}; "
                               f"refusing to run on a non-loopback address (has {RAY_SINGLE_MACHINE_ENV} stopped "
                               "working in this Ray version?)")
    elif _is_loopback_host(address):
        with _ray_on_loopback():
            ray.init(address=address, log_to_driver=False)
    else:
        ray.init(address=address, log_to_driver=False)


def _run_ray(fn, items, config: ExecutorConfig, address: str, bar: dict) -> list[Any]:
    import ray

    started = not ray.is_initialized()
    if started:
        _init_ray(address, config)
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
