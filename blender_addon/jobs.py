"""Background stage jobs of the add-on: worker processes, progress, cancel, export (no bpy).

The add-on runs the very stages ``make dataset`` runs (``aclkit.stages.SCENE_STAGES``)
on one scene, each in its own worker process (``worker.py``), for the reasons
``orchestrate.build`` gives (bpy leaks across scenes and may crash at exit) and two
more: Blender's interface stays responsive while a stage runs, and a stage
can be cancelled by ending its process.

Folders follow ``orchestrate.build`` exactly, so the two resume each other's work:

* a resolved recipe gets a hidden work dataset ``<out>/.aclkit-work/<name>-<hash>/``
  (its ``recipe.yaml``; the hash of the resolved recipe keeps tweaked knobs
  apart, so iterating on knobs never clashes with a dataset in ``<out>``);
* a scene is built in ``scenes/.<scene_id>.partial`` there, with the
  ``.stage-<stage>.done`` markers of ``orchestrate.build``;
* Export runs every remaining stage, writes the manifest (``aclkit.stages.scene_manifest_record``,
  as ``make dataset`` does) and only then renames the folder to
  ``<out>/scenes/<scene_id>``, beside the ``recipe.yaml`` and ``splits.yaml``
  that ``make dataset`` writes. A cancelled or failed job therefore never
  leaves a scene folder under its final name.
"""

from __future__ import annotations

import collections
import json
import os
import queue
import shutil
import subprocess
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from aclkit import fileio
from aclkit.recipe import Recipe, SceneSpec
from aclkit.scene_format import SceneLayout, partial_folder, verify_manifest, write_manifest

EVENT_PREFIX = "@@aclkit "  # worker stdout lines carrying a JSON event
WORK_DIR = ".aclkit-work"
TERMINATE_GRACE_S = 10.0  # after SIGTERM (the worker cleans up between frames), then SIGKILL


def scene_stages() -> list[str]:
    """The stages ``make dataset`` runs by default, in order."""
    from aclkit.stages import SCENE_STAGES

    return list(SCENE_STAGES)


def marker(work: Path, stage: str) -> Path:
    """``orchestrate.build``'s marker of a finished stage in a partial folder (same name, so each resumes the other)."""
    return work / f".stage-{stage}.done"


def parse_stages(text: str) -> list[str]:
    """The panel's Stages field, as ``aclkit dataset --stages`` takes it: empty means all (make dataset's default)."""
    from aclkit.stages import StageListError, check_stages

    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        return scene_stages()
    try:
        return check_stages(names)
    except StageListError as e:
        raise ValueError(f"Stages: {e}") from e


def stages_through(last: str) -> list[str]:
    stages = scene_stages()
    if last not in stages:
        raise ValueError(f"unknown stage {last!r}; the stages are {stages}")
    return stages[: stages.index(last) + 1]


def writable_folder(path: Path) -> Path:
    """Create ``path`` if needed and check that files can be written there; OSError naming it if not."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".aclkit-write-test-"):
            pass
    except OSError as e:
        raise OSError(f"output folder {path} is not writable: {e.strerror or e}") from e
    return path


@dataclass
class Workspace:
    """Where one scene of one resolved recipe is built (``work``) and exported (``exported``)."""

    out: Path  # the dataset folder Export writes, like make dataset's OUT
    recipe: Recipe
    spec: SceneSpec
    digest: str  # knobs.digest(recipe)

    @property
    def work_root(self) -> Path:
        return self.out / WORK_DIR / f"{self.recipe.name}-{self.digest}"

    @property
    def recipe_file(self) -> Path:
        return self.work_root / "recipe.yaml"

    @property
    def work(self) -> Path:
        return partial_folder(self.work_root / "scenes" / self.spec.scene_id)

    @property
    def exported(self) -> Path:
        return self.out / "scenes" / self.spec.scene_id

    def prepare(self) -> None:
        """Write the work dataset's recipe.yaml and splits.yaml (what the stages read)."""
        from orchestrate.build import write_dataset_skeleton

        writable_folder(self.out)
        write_dataset_skeleton(self.recipe, self.work_root)

    def check_export_target(self) -> None:
        """FormatError now, not after the stages, when ``<out>`` holds a dataset of another recipe."""
        from aclkit import recipe as recipes

        rfile = self.out / "recipe.yaml"
        if rfile.is_file() and fileio.read_yaml(rfile) != recipes.to_dict(self.recipe):
            raise fileio.FormatError(rfile, "this folder holds a dataset of a different recipe; choose another "
                                            "Output folder, or the knobs and name of that recipe")

    def exported_complete(self) -> bool:
        """A complete exported scene of this very recipe (``<out>/recipe.yaml`` equal to it)."""
        from aclkit import recipe as recipes

        rfile = self.out / "recipe.yaml"
        if not (rfile.is_file() and self.exported.is_dir()) or verify_manifest(self.exported):
            return False
        try:
            return fileio.read_yaml(rfile) == recipes.to_dict(self.recipe)
        except fileio.FormatError:
            return False

    def done(self) -> list[str]:
        """Stages already finished for this scene (in the exported folder, else in the work folder)."""
        if self.exported_complete():
            from aclkit.stages import current_stages  # outdated stage versions count as not done

            return current_stages(self.exported)
        return [s for s in scene_stages() if marker(self.work, s).exists()]

    def scene_dir(self) -> Path | None:
        """The folder holding the scene's files now: the exported one, or the work one once its scene stage is done."""
        if self.exported_complete():
            return self.exported
        return self.work if marker(self.work, "scene").exists() else None

    def todo(self, wanted: list[str]) -> list[str]:
        done = set(self.done())
        return [s for s in wanted if s not in done]

    def reopen_exported(self, wanted: list[str]) -> bool:
        """Move a complete exported scene back to the work folder when ``wanted`` adds stages to it.

        What ``orchestrate.build.build_scene`` does to upgrade a complete scene: the
        manifest goes, the folder returns to its partial name with its stages
        marked finished, and the next export writes a new manifest.
        """
        if not self.exported_complete():
            return False
        from aclkit.stages import current_stages

        done = current_stages(self.exported)
        if set(wanted) <= set(done):
            return False
        from aclkit.scene_format import invalidate

        if self.work.exists():
            shutil.rmtree(self.work)
        self.work.parent.mkdir(parents=True, exist_ok=True)
        invalidate(self.exported)
        os.replace(self.exported, self.work)
        for stage in done:
            marker(self.work, stage).touch()
        return True


def clean_temporaries(work: Path) -> list[Path]:
    """Remove what a killed stage can leave behind, as ``make dataset`` does (``aclkit.fileio.remove_temporaries``:
    the renderer's ``.render-*`` folders and atomic-write temporaries, by their exact name patterns), so an
    exported folder equals its output."""
    from aclkit import fileio

    return fileio.remove_temporaries(work) if work.is_dir() else []


# ------------------------------------------------------------------ one worker process


@dataclass
class WorkerResult:
    ok: bool
    problem: str = ""
    cancelled: bool = False


class Worker:
    """One stage in a worker process; ``command_for(job_file)`` builds its command line."""

    def __init__(self, stage: str, ws: Workspace, command_for: Callable[[Path], list[str]], sys_path: list[str],
                 prepend: list[str]):
        self.stage = stage
        fd, name = tempfile.mkstemp(prefix=f"aclkit-job-{stage}-", suffix=".json")
        os.close(fd)
        self.job_file = Path(name)
        spec = ws.spec
        self.job_file.write_text(json.dumps({
            "stage": stage, "work": str(ws.work), "recipe_file": str(ws.recipe_file),
            "spec": {"scene_id": spec.scene_id, "split": spec.split, "index": spec.index, "seed": spec.seed},
            "sys_path_prepend": prepend, "sys_path": sys_path}))
        self.events: queue.Queue = queue.Queue()
        self.tail: collections.deque[str] = collections.deque(maxlen=30)
        self.result: WorkerResult | None = None
        self.proc = subprocess.Popen(command_for(self.job_file), stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True, errors="replace", start_new_session=True)
        self._threads = [threading.Thread(target=self._read, args=(self.proc.stdout, True), daemon=True),
                         threading.Thread(target=self._read, args=(self.proc.stderr, False), daemon=True)]
        for t in self._threads:
            t.start()

    def _read(self, stream, events: bool) -> None:
        for line in stream:
            line = line.rstrip("\n")
            if events and line.startswith(EVENT_PREFIX):
                try:
                    self.events.put(json.loads(line[len(EVENT_PREFIX):]))
                    continue
                except json.JSONDecodeError:
                    pass
            if line.strip():
                self.tail.append(line[-300:])

    def running(self) -> bool:
        return self.proc.poll() is None

    def drain(self) -> list[dict]:
        out = []
        while True:
            try:
                out.append(self.events.get_nowait())
            except queue.Empty:
                return out

    def finish(self) -> WorkerResult:
        """After the process ended: its verdict (a 'result' event; anything else is a failure)."""
        for t in self._threads:
            t.join(timeout=5)
        self.job_file.unlink(missing_ok=True)
        return self.result or WorkerResult(False, f"the {self.stage} worker exited with code {self.proc.returncode} "
                                                  f"without a result; last output: {' | '.join(list(self.tail)[-5:])}")

    def terminate(self) -> None:
        """SIGTERM (the worker stops at the next safe point), then SIGKILL after a grace period."""
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(TERMINATE_GRACE_S)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.finish()


# ------------------------------------------------------------------ a job: stages of one scene


@dataclass
class Progress:
    state: str = "pending"  # pending, running, done, failed, cancelled
    fraction: float = 0.0  # of the whole job
    text: str = ""
    problem: str = ""
    started: float = field(default_factory=time.monotonic)


class StageJob:
    """Runs ``stages`` (those not yet done) of one scene, one worker at a time; ``export`` finalises.

    ``poll()`` advances without blocking (Blender's modal timer calls it);
    ``wait()`` blocks (scripts and background mode); ``cancel()`` ends the
    running worker and leaves the partial folder as ``make dataset`` would
    after an interruption: finished stages kept, an unfinished scene stage
    removed, no temporaries.
    """

    def __init__(self, ws: Workspace, stages: list[str], command_for: Callable[[Path], list[str]],
                 sys_path: list[str], prepend: list[str], export: bool = False):
        self.ws, self.command_for, self.sys_path, self.prepend, self.export = ws, command_for, sys_path, prepend, export
        self.wanted = list(stages)
        self.todo: list[str] = []
        self.total = 1
        self.index = 0
        self.worker: Worker | None = None
        self.stage_fraction = 0.0
        self.progress = Progress()
        self.messages: list[str] = []

    # -- control
    def start(self) -> "StageJob":
        self.ws.prepare()
        if self.export:
            self.ws.check_export_target()
        self.ws.reopen_exported(self.wanted)
        if self.ws.work.exists() and not marker(self.ws.work, "scene").exists():
            shutil.rmtree(self.ws.work)  # an unfinished scene stage: start clean, as orchestrate.build does
        clean_temporaries(self.ws.work)
        self.todo = self.ws.todo(self.wanted)
        self.total = max(len(self.todo) + (1 if self.export else 0), 1)
        self.progress.state = "running"
        self._next()
        return self

    def poll(self) -> Progress:
        if self.progress.state != "running":
            return self.progress
        w = self.worker
        if w is not None:
            for ev in w.drain():
                self._event(ev)
            if not w.running():
                for ev in w.drain():
                    self._event(ev)
                result = w.finish()
                self.worker = None
                if not result.ok:
                    self._fail(w.stage, result.problem)
                    return self.progress
                marker(self.ws.work, w.stage).touch()
                self.index += 1
                self.stage_fraction = 0.0
                self._next()
        self._update_fraction()
        return self.progress

    def wait(self, poll_s: float = 0.2) -> Progress:
        while self.poll().state == "running":
            time.sleep(poll_s)
        return self.progress

    def cancel(self) -> Progress:
        if self.progress.state != "running":
            return self.progress
        w, self.worker = self.worker, None
        if w is not None:
            w.terminate()
            clean_temporaries(self.ws.work)
            if w.stage == scene_stages()[0] and self.ws.work.exists():
                shutil.rmtree(self.ws.work)  # a half-built scene stage is never kept
        self.progress.state = "cancelled"
        self.progress.text = f"cancelled during {w.stage if w else 'the last step'}"
        return self.progress

    # -- internals
    def _next(self) -> None:
        if self.index < len(self.todo):
            stage = self.todo[self.index]
            self.progress.text = self._label(stage, "starting")
            self.worker = Worker(stage, self.ws, self.command_for, self.sys_path, self.prepend)
            return
        if self.export:
            try:
                self.messages.append(export_scene(self.ws, self.wanted))
            except (OSError, RuntimeError, fileio.FormatError) as e:
                self._fail("export", str(e))
                return
        self.progress.state, self.progress.fraction = "done", 1.0
        self.progress.text = "done"

    def _label(self, stage: str, text: str) -> str:
        return f"{stage} ({self.index + 1}/{len(self.todo)}): {text}"

    def _event(self, ev: dict) -> None:
        kind = ev.get("event")
        if kind == "progress":
            total = max(int(ev.get("total", 1)), 1)
            self.stage_fraction = min(int(ev.get("done", 0)) / total, 1.0)
            self.progress.text = self._label(self.worker.stage if self.worker else "?", ev.get("text", ""))
        elif kind == "log":
            self.progress.text = self._label(self.worker.stage if self.worker else "?", ev.get("text", "")[:120])
        elif kind == "result" and self.worker is not None:
            self.worker.result = WorkerResult(bool(ev.get("ok")), ev.get("problem") or "")

    def _update_fraction(self) -> None:
        if self.progress.state == "running":
            self.progress.fraction = (self.index + self.stage_fraction) / self.total

    def _fail(self, stage: str, problem: str) -> None:
        clean_temporaries(self.ws.work)
        if stage == scene_stages()[0] and self.ws.work.exists():
            shutil.rmtree(self.ws.work)  # as orchestrate.build: a failed first stage leaves nothing
        self.progress.state = "failed"
        self.progress.problem = f"{stage}: {problem}"
        self.progress.text = f"failed in {stage}"


def export_scene(ws: Workspace, wanted: list[str]) -> str:
    """Finish the work folder as ``orchestrate.build.build_scene`` does and move it to ``<out>/scenes/<id>``.

    The manifest records ``wanted`` and any stage the work folder had already
    finished (``build_scene`` records those too). Writes ``<out>/recipe.yaml``
    and ``splits.yaml`` first (``make dataset``'s skeleton; a different recipe
    already in ``<out>`` is an error), and the dataset manifest when every
    scene of the recipe is complete, as ``build_dataset`` does.
    """
    from orchestrate.build import write_dataset_skeleton
    from aclkit.stages import scene_manifest_record
    from aclkit.recipe import scene_specs

    specs = write_dataset_skeleton(ws.recipe, ws.out)
    if ws.exported_complete():
        return f"{ws.exported} was already complete"
    work, final = ws.work, ws.exported
    stages = [s for s in scene_stages() if s in wanted or marker(work, s).exists()]
    missing = [s for s in stages if not marker(work, s).exists()]
    if missing:
        raise RuntimeError(f"{work}: stages {missing} have not finished")
    clean_temporaries(work)
    for s in stages:
        marker(work, s).unlink()
    write_manifest(work, scene_manifest_record(stages))
    final.parent.mkdir(parents=True, exist_ok=True)
    old = final.with_name(f".{final.name}.replaced")
    if final.exists():  # incomplete or damaged (a complete one returned above): make dataset rebuilds it too
        os.replace(final, old)
    os.replace(work, final)
    shutil.rmtree(old, ignore_errors=True)
    if all(not verify_manifest(ws.out / "scenes" / s.scene_id) for s in specs):
        listed = [ws.out / "recipe.yaml", ws.out / "splits.yaml"]
        listed += [SceneLayout(ws.out / "scenes" / s.scene_id).manifest for s in specs]
        write_manifest(ws.out, {"recipe": ws.recipe.name, "scenes": [s.scene_id for s in specs], "stages": stages},
                       files=listed)
    return f"exported {final}"
