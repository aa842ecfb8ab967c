"""`make dataset`: build a recipe's scenes stage by stage, resumably.

Dataset folder::

    <out>/recipe.yaml     the recipe with every default filled in
    <out>/splits.yaml     scene ids per split
    <out>/scenes/<id>/    one scene folder each (see datasets/FORMAT.md)
    <out>/manifest.json   written when every scene is complete

Each scene goes through the stages ``aclkit.stages.SCENE_STAGES`` names, in
order: the procedural scene and its scan (``pipeline``), the lighting, the
scene model, QA, the relocaliser's adaptation and the uncertainty maps. Each
stage's code lives with the package that owns its outputs; this module only
runs them. The work happens in a hidden ``.<id>.partial`` folder; a scene
gets its final name only once every stage has finished and its manifest is
written. A complete scene is skipped on a rerun, a damaged one is rebuilt,
an interrupted one resumes at its first unfinished stage, after the
temporaries its killed writers left are removed (``fileio.remove_temporaries``).
"""

from __future__ import annotations

import importlib
import importlib.util
import logging
import os
import resource
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping, Sequence

from aclkit import fileio, recipe as recipes
from aclkit.provenance import utc_now
from aclkit.executor import ExecutorConfig, run_tasks
from aclkit.recipe import Recipe, SceneSpec
from aclkit.scene_format import (SceneLayout, clear_build_failure, invalidate, partial_folder, verify_manifest,
                                 write_build_failure, write_manifest)
from aclkit.stages import (SCENE_STAGES, STAGE_VERSIONS, check_stages, current_stages, mark_finished, marked_version,
                           recorded_stages, scene_manifest_record, stage_marker, stages_reading)
from pipeline import stages as pipeline_stages

log = logging.getLogger("aclkit")

# A stage: (scene spec, the dataset's recipe.yaml, the scene's partial folder) -> None or why it failed.
StageFn = Callable[[SceneSpec, Path, Path], "str | None"]


class StageMissing(RuntimeError):
    """A stage the dataset needs is not implemented in this version of the toolkit."""


@dataclass
class SceneResult:
    scene_id: str
    split: str
    status: str  # "complete", "upgraded" (new stages added), "skipped" (already complete) or "failed"
    detail: str = ""


BUILD_TIMES = "build.json"  # per stage: wall and CPU seconds of its last run (datasets/FORMAT.md)

# Recipe keys that change no scene: a dataset built before their text changed keeps its scenes.
COSMETIC_RECIPE_KEYS = ("description",)


def recipe_clashes(old: dict, new: dict, prefix: str = "") -> list[str]:
    """Keys set in both resolved recipes with different values.

    Keys only one side has are not clashes: a newer toolkit adds settings
    (with defaults) for new stages, and a dataset built before keeps its
    scenes; the rewritten recipe.yaml then records the new settings.
    """
    out = []
    for key in sorted(set(old) & set(new)):
        if not prefix and key in COSMETIC_RECIPE_KEYS:
            continue
        a, b = old[key], new[key]
        if isinstance(a, dict) and isinstance(b, dict):
            out += recipe_clashes(a, b, f"{prefix}{key}.")
        elif a != b:
            out.append(f"{prefix}{key}")
    return out


def write_dataset_skeleton(recipe: Recipe, out: Path) -> list[SceneSpec]:
    """Write recipe.yaml and splits.yaml; refuse to mix two recipes in one folder."""
    specs = recipes.scene_specs(recipe)
    resolved = recipes.to_dict(recipe)
    existing = out / "recipe.yaml"
    if existing.is_file():
        clashes = recipe_clashes(fileio.read_yaml(existing), resolved)
        if clashes:
            raise fileio.FormatError(existing, f"this folder holds a dataset of a different recipe (differs at "
                                     f"{', '.join(clashes[:5])}); choose another OUT or delete the folder")
    fileio.write_yaml(existing, resolved)
    splits = {split: [s.scene_id for s in specs if s.split == split] for split in recipes.SPLITS}
    fileio.write_yaml(out / "splits.yaml", splits)
    return specs


def require_stage(module: str, what: str, issue: str) -> None:
    if importlib.util.find_spec(module.split(".")[0]) is None or importlib.util.find_spec(module) is None:
        raise StageMissing(f"the {what} ({module}) is not implemented yet ({issue}); "
                           "nothing was generated beyond recipe.yaml and splits.yaml")


def stage_function(stage: str, functions: Mapping[str, "str | StageFn"] | None = None) -> StageFn:
    """The function ``functions`` (else ``SCENE_STAGES``) names for ``stage``, imported now (a test may register
    a function itself). ``functions`` fills some of the stages' slots otherwise, e.g. a real scan's
    (``pipeline.real_scene.REAL_SCENE_STAGES``)."""
    fn = (functions or {}).get(stage) or SCENE_STAGES[stage]
    if callable(fn):
        return fn
    module, _, name = fn.partition(":")
    return getattr(importlib.import_module(module), name)


def _remove_temporaries(work: Path, left_by: str) -> None:
    """Remove the temporaries (``fileio.find_temporaries``) a killed writer left in the partial folder ``work``."""
    if work.is_dir():
        removed = fileio.remove_temporaries(work)
        if removed:
            log.info("%s: removed %d temporaries left by %s: %s", work.name, len(removed), left_by,
                     ", ".join(p.relative_to(work).as_posix() for p in removed[:5]))


def build_scene(spec: SceneSpec, recipe_file: Path, scene_dir: Path, stages: Sequence[str],
                done: Sequence[str] = (), functions: Mapping[str, "str | StageFn"] | None = None,
                manifest_extra: dict | None = None) -> SceneResult:
    """Run the stages in the scene's partial folder; write the manifest and move it into place.

    ``done`` lists stages a complete ``scene_dir`` already has (current
    versions): the scene is then upgraded (moved back to its partial folder with
    those stages marked finished) instead of rebuilt. ``stages`` should include
    the stages the scene had that are not in ``done`` (outdated ones run again).
    ``functions`` overrides the functions of some stages (``stage_function``);
    ``manifest_extra`` adds to what the manifest records of the build.
    """
    work = partial_folder(scene_dir)
    if done and scene_dir.is_dir():
        if work.exists():
            shutil.rmtree(work)
        invalidate(scene_dir)
        os.replace(scene_dir, work)
        for stage in done:
            mark_finished(work, stage)
    elif scene_dir.exists():
        shutil.rmtree(scene_dir)  # a damaged or incomplete scene: rebuild
    if work.exists():
        _forget_outdated_stages(work, spec.scene_id, [s for s in SCENE_STAGES if s in set(stages) | set(done)])
    if work.exists() and not stage_marker(work, stages[0]).exists():
        shutil.rmtree(work)  # the first stage never finished: start clean
    finished = [s for s in SCENE_STAGES if s in set(stages) | set(done)]
    clear_build_failure(scene_dir)
    _remove_temporaries(work, "an interrupted run")
    for stage in finished:
        if stage_marker(work, stage).exists():
            continue
        log.info("%s: stage %s", spec.scene_id, stage)
        started = _clock()
        try:
            problem = stage_function(stage, functions)(spec, recipe_file, work)
        except OSError as e:  # a full disk, a vanished mount: the partial folder stays hidden, resumable
            problem = f"write error {e.strerror or e} ({e.filename or work})"
            try:
                write_build_failure(scene_dir, stage, problem)
            except OSError:
                pass  # the disk that failed the stage may refuse the record too; the result still says it
            return SceneResult(spec.scene_id, spec.split, "failed", f"{stage}: {problem}")
        if problem:
            if stage == stages[0] and work.exists():
                shutil.rmtree(work)
            write_build_failure(scene_dir, stage, problem)  # a long unattended build must not hide it
            return SceneResult(spec.scene_id, spec.split, "failed", f"{stage}: {problem}")
        mark_finished(work, stage)
        record_stage_time(work, stage, started)
    for stage in finished:
        stage_marker(work, stage).unlink()
    _remove_temporaries(work, "a stage's killed writer")  # e.g. a renderer killed after its last frame
    write_manifest(work, {**scene_manifest_record(finished), **(manifest_extra or {})})
    os.replace(work, scene_dir)
    return SceneResult(spec.scene_id, spec.split, "upgraded" if done else "complete")


def _clock() -> tuple[float, float]:
    """(wall seconds, CPU seconds of this process and of its finished children): a stage's subprocesses
    (Blender, the spawned worker pools) are counted once they have been waited for, which every stage does."""
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.time(), own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def record_stage_time(work: Path, stage: str, started: tuple[float, float]) -> None:
    """Add the finished stage's wall and CPU seconds to the scene's ``build.json`` (``BUILD_TIMES``): what
    each stage cost when it last ran, kept when a later upgrade reruns only some stages."""
    wall0, cpu0 = started
    wall1, cpu1 = _clock()
    path = work / BUILD_TIMES
    record = fileio.read_json(path) if path.is_file() else {}
    stages = record.get("stages") if isinstance(record.get("stages"), dict) else {}
    stages[stage] = {"version": STAGE_VERSIONS[stage], "wall_s": round(wall1 - wall0, 3),
                     "cpu_s": round(cpu1 - cpu0, 3), "finished_utc": utc_now(), "cpus": os.cpu_count()}
    fileio.write_json(path, {"stages": {k: stages[k] for k in SCENE_STAGES if k in stages}})


def _forget_outdated_stages(work: Path, scene_id: str, stages: Sequence[str]) -> None:
    """A partial folder left by older code resumes only from stages that are still current: the first stage
    whose marker records another version (or none: the marker predates the record) and every later stage
    run again, as they do in a complete scene (``aclkit.stages.current_stages``)."""
    for i, stage in enumerate(stages):
        version = marked_version(work, stage)
        if version is not None and version != STAGE_VERSIONS[stage]:
            log.info("%s: the interrupted build's stage %s was version %s, now %s: it and later stages run again",
                     scene_id, stage, version, STAGE_VERSIONS[stage])
            for later in stages[i:]:
                stage_marker(work, later).unlink(missing_ok=True)
            return


@dataclass(frozen=True)
class SceneTask:
    """One scene's work for ``run_scene_task``: small and picklable (it travels to pool or Ray workers)."""

    spec: SceneSpec
    recipe_file: Path
    scene_dir: Path
    stages: tuple[str, ...]


def run_scene_task(task: SceneTask) -> SceneResult:
    """Skip, upgrade or (re)build one scene; safe to run again after a crash (idempotent)."""
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")  # pool/Ray workers
    done: list[str] = []
    stages = tuple(task.stages)
    if task.scene_dir.is_dir() and not verify_manifest(task.scene_dir):
        done = current_stages(task.scene_dir)
        # Outdated stages the scene has run again even when not asked for: its outputs must agree.
        stages += tuple(s for s in recorded_stages(task.scene_dir) if s not in done and s not in stages)
        # A stage the scene lacks (say "shade", added to an older scene) makes the stages it has that read
        # its outputs stale: they run again, or the scene would mix outputs with and without it.
        readers = stages_reading([s for s in stages if s not in done])
        stale = [s for s in done if s in readers]
        if stale:
            log.info("%s: %s read the output of stages it is now given; they run again",
                     task.spec.scene_id, ", ".join(stale))
            done = [s for s in done if s not in stale]
            stages += tuple(s for s in stale if s not in stages)
        if set(stages) <= set(done):
            return SceneResult(task.spec.scene_id, task.spec.split, "skipped")
    return build_scene(task.spec, task.recipe_file, task.scene_dir, stages, done)


def build_dataset(recipe_name: str | Path, out: Path | str, stages: Sequence[str] = tuple(SCENE_STAGES),
                  split: str | None = None, executor: ExecutorConfig | None = None) -> list[SceneResult]:
    """Build (or resume) the dataset of ``recipe_name`` in ``out`` through ``stages``.

    ``split`` ("train" or "test") builds only that split's scenes; the
    dataset manifest is written once every scene of the recipe is complete.
    ``executor`` spreads the scenes over local processes or a Ray cluster
    (``aclkit.executor``); by default they are built one after another here.
    """
    if split not in (None, *recipes.SPLITS):
        raise ValueError(f"split must be one of {recipes.SPLITS}, got {split!r}")
    out = Path(out)
    stages = check_stages(stages)
    recipe = recipes.load_recipe(recipe_name)
    specs = write_dataset_skeleton(recipe, out)
    log.info("recipe %s: %d scenes (%d train, %d val, %d test) -> %s", recipe.name, len(specs),
             recipe.splits.train, recipe.splits.val, recipe.splits.test, out)
    require_stage(pipeline_stages.SCENE_BUILDER, "procedural scene generator", "issue #3")
    tasks = [SceneTask(spec, out / "recipe.yaml", out / "scenes" / spec.scene_id, tuple(stages))
             for spec in specs if split in (None, spec.split)]
    results = run_tasks(run_scene_task, tasks, executor or ExecutorConfig(), desc="scenes", unit="scene")
    if all(not verify_manifest(out / "scenes" / s.scene_id) for s in specs):
        listed = [out / "recipe.yaml", out / "splits.yaml"]
        listed += [SceneLayout(out / "scenes" / s.scene_id).manifest for s in specs]
        write_manifest(out, {"recipe": recipe.name, "scenes": [s.scene_id for s in specs],
                             "stages": list(stages)}, files=listed)
    return results


def verify_dataset(out: Path | str) -> list[str]:
    """Problems with a dataset folder: its own manifest and every scene's."""
    out = Path(out)
    problems = verify_manifest(out)
    if problems:
        return problems
    for scene_id in fileio.read_json(out / "manifest.json").get("scenes", []):
        problems += verify_manifest(out / "scenes" / scene_id)
    return problems


def summary_table(results: list[SceneResult]) -> str:
    rows = [f"{'scene':<32} {'split':<6} {'status':<9} detail", "-" * 72]
    rows += [f"{r.scene_id:<32} {r.split:<6} {r.status:<9} {r.detail}" for r in results]
    done = sum(r.status != "failed" for r in results)
    rows.append(f"{done}/{len(results)} scenes complete")
    return "\n".join(rows)
