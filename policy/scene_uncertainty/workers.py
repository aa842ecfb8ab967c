"""The ``uncertainty`` stage's worker processes: each loads the renderer and the relocaliser once.

They are spawned, not forked: a fork would copy the parent's numba (OpenMP),
Dr.Jit and Open3D thread pools, which is unsafe; so a script calling
``build_uncertainty`` with more than one worker needs the usual
``if __name__ == "__main__":`` guard. A task function run by the pool
(``camera_driven._cd_task``, ``stage._wd_task``) must be importable at module
level and finds its process's ``SceneWorker`` with ``current_worker()``.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import multiprocessing
import os
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from aclkit import uncertainty_format as uf
from aclkit.conventions import Intrinsics
from aclkit.scene_format import SceneLayout


class SceneWorker:
    """What one process needs: the fast renderer, the relocaliser, and lazily the leaf examples, the
    scene model's renderer, the camera-uncertainty estimator and the U_wd points."""

    def __init__(self, scene_dir: Path | str, intr: Intrinsics, threads: int = 1, own_process: bool = False):
        """``threads``: numba threads of the relocaliser's kernels. Few threads per process: a query runs
        ~25 short parallel kernels that each wait for their slowest thread, so on a shared machine one
        thread is several times faster (measured 62 ms against 390 ms at 320x240 under load). A worker
        process (``own_process``) also sets its Dr.Jit and numba thread pools to ``threads``."""
        from policy.relocaliser.relocaliser import FAST_QUERY, Relocaliser
        from policy.scene.renderer import scene_renderer

        self.scene_dir = Path(scene_dir)
        self.intr = intr
        self.threads = threads
        self.renderer = scene_renderer(self.scene_dir, intr)
        if own_process:
            import numba

            self.renderer.dr.set_thread_count(threads)
            numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
        loaded = Relocaliser.load(SceneLayout(self.scene_dir).relocaliser)
        # FAST_QUERY's query side on the model's own adaptation settings (with_query_settings insists on those).
        query = dataclasses.replace(loaded.config, query_keypoint_step=FAST_QUERY.query_keypoint_step,
                                    max_modes_per_pixel=FAST_QUERY.max_modes_per_pixel, ransac=FAST_QUERY.ransac,
                                    num_threads=threads)
        self.reloc = loaded.with_query_settings(query)
        self._examples = None
        self._model_renderer = None
        self._icp = None
        self._stop_checker = None
        self._wd: tuple[Any, np.ndarray] | None = None

    @property
    def examples(self):
        from policy.scene_uncertainty.world_driven import LeafExamples

        if self._examples is None:
            self._examples = LeafExamples.from_relocaliser(self.reloc)
        return self._examples

    @property
    def model_renderer(self):
        """The scene model D_scene (``model/mesh.ply``) rendered at the stream's intrinsics: U_cd's frames."""
        if self._model_renderer is None:
            from policy.camera_uncertainty.estimator import model_renderer
            from policy.scene.model import MESH_NAME

            self._model_renderer = model_renderer(SceneLayout(self.scene_dir).scene_model / MESH_NAME, self.intr)
        return self._model_renderer

    @property
    def icp(self):
        if self._icp is None:
            from policy.camera_uncertainty.estimator import CameraUncertaintyEstimator

            self._icp = CameraUncertaintyEstimator(self.scene_dir, self.intr)
        return self._icp

    @property
    def stop_checker(self):
        """Measures the stop-rule evidence of candidates (refined U_cu, the other hypotheses' checks)."""
        if self._stop_checker is None:
            from policy.camera_uncertainty.estimator import CameraUncertaintyEstimator
            from policy.camera_uncertainty.stop_rules import AMBIGUITY_RULE, REFINE_ICP, StopRuleChecker

            self._stop_checker = StopRuleChecker(AMBIGUITY_RULE, self.icp,
                                                 CameraUncertaintyEstimator(self.scene_dir, self.intr, REFINE_ICP))
        return self._stop_checker

    def wd_points(self):
        """A k-d tree over the scene's U_wd points and their U_wd, read once (the stage writes the
        points before any lattice task asks for them)."""
        from scipy.spatial import cKDTree

        if self._wd is None:
            pts = uf.read_world_driven(self.scene_dir)
            self._wd = (cKDTree(pts[:, :3]), pts[:, 3].astype(np.float64))
        return self._wd


_WORKER: SceneWorker | None = None


def current_worker() -> SceneWorker | None:
    """This process's worker: set by ``_init_worker`` in a pool process, by ``WorkerPool.run`` in this one."""
    return _WORKER


def _init_worker(scene_dir: str, intr: dict, threads: int) -> None:
    global _WORKER
    _WORKER = SceneWorker(scene_dir, Intrinsics(**intr), threads, own_process=True)


class WorkerPool:
    """Runs work items in spawned worker processes (or in this process when ``workers == 1``)."""

    def __init__(self, scene_dir: Path, intr: Intrinsics, workers: int):
        self.scene_dir, self.intr, self.workers = scene_dir, intr, workers
        self._executor: cf.ProcessPoolExecutor | None = None

    def run(self, fn, tasks: list[dict], desc: str, unit_of=lambda r: 1, total: int | None = None) -> list[dict]:
        global _WORKER
        if not tasks:
            return []
        results = []
        bar = tqdm(total=total or len(tasks), desc=desc, unit="frame" if total else "item", leave=False)
        try:
            if self.workers == 1:
                if _WORKER is None or _WORKER.scene_dir != self.scene_dir or _WORKER.intr != self.intr:
                    _WORKER = SceneWorker(self.scene_dir, self.intr, 1)
                for t in tasks:
                    results.append(fn(t))
                    bar.update(unit_of(results[-1]))
            else:
                if self._executor is None:
                    threads = max(1, available_cores() // self.workers)
                    self._executor = cf.ProcessPoolExecutor(
                        self.workers, mp_context=multiprocessing.get_context("spawn"), initializer=_init_worker,
                        initargs=(str(self.scene_dir), dataclasses.asdict(self.intr), threads))
                futures = [self._executor.submit(fn, t) for t in tasks]
                for fut in cf.as_completed(futures):
                    results.append(fut.result())
                    bar.update(unit_of(results[-1]))
        finally:
            bar.close()
        return results

    def close(self) -> None:
        global _WORKER
        if self._executor is not None:
            self._executor.shutdown(cancel_futures=True)
            self._executor = None
        _WORKER = None


def available_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1
