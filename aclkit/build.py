"""`make dataset`: build a recipe's scenes stage by stage, resumably.

Dataset folder::

    <out>/recipe.yaml     the recipe with every default filled in
    <out>/splits.yaml     scene ids per split
    <out>/scenes/<id>/    one scene folder each (see datasets/FORMAT.md)
    <out>/manifest.json   written when every scene is complete

Each scene goes through stages (``SCENE_STAGES``): the procedural scene
(``pipeline.build_scene``), the scan plan, the Cycles basis stream and the
scene model fused from it. Blender
stages run in their own subprocess (bpy leaks memory across scenes and may
crash at exit); success is judged by the files written, never by the exit
code alone. The work happens in a hidden ``.<id>.partial`` folder; a scene
gets its final name only once every stage has finished and its manifest is
written. A complete scene is skipped on a rerun, a damaged one is rebuilt,
an interrupted one resumes at its first unfinished stage.
"""

from __future__ import annotations

import importlib.util
import logging
import os
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

from aclkit import fileio, recipe as recipes
from aclkit.executor import ExecutorConfig, run_tasks
from aclkit.recipe import Recipe, SceneSpec
from aclkit.scene_format import (SceneLayout, clear_build_failure, invalidate, partial_folder, verify_manifest,
                                 write_build_failure, write_manifest)

log = logging.getLogger("aclkit")

SCENE_BUILDER = "pipeline.build_scene"


class StageListError(ValueError):
    """A --stages list that cannot be built as asked (unknown, out of order or missing what a stage reads)."""


class StageMissing(RuntimeError):
    """A stage the dataset needs is not implemented in this version of the toolkit."""


@dataclass
class SceneResult:
    scene_id: str
    split: str
    status: str  # "complete", "upgraded" (new stages added), "skipped" (already complete) or "failed"
    detail: str = ""


def recipe_clashes(old: dict, new: dict, prefix: str = "") -> list[str]:
    """Keys set in both resolved recipes with different values.

    Keys only one side has are not clashes: a newer toolkit adds settings
    (with defaults) for new stages, and a dataset built before keeps its
    scenes; the rewritten recipe.yaml then records the new settings.
    """
    out = []
    for key in sorted(set(old) & set(new)):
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
    splits = {"train": [s.scene_id for s in specs if s.split == "train"],
              "test": [s.scene_id for s in specs if s.split == "test"]}
    fileio.write_yaml(out / "splits.yaml", splits)
    return specs


def require_stage(module: str, what: str, issue: str) -> None:
    if importlib.util.find_spec(module.split(".")[0]) is None or importlib.util.find_spec(module) is None:
        raise StageMissing(f"the {what} ({module}) is not implemented yet ({issue}); "
                           "nothing was generated beyond recipe.yaml and splits.yaml")


# ------------------------------------------------------------------ scene stages
# Each stage works in the scene's hidden ``.<id>.partial`` folder and returns
# None on success or the reason it failed. A finished stage leaves a hidden
# marker, so a rerun resumes at the first unfinished stage.


def _tail(proc: subprocess.CompletedProcess) -> str:
    return " | ".join((proc.stderr or proc.stdout).strip().splitlines()[-5:])


def stage_scene(spec: SceneSpec, recipe_file: Path, work: Path) -> str | None:
    """The procedural scene (bpy, own process): its own manifest decides success."""
    cmd = [sys.executable, "-m", SCENE_BUILDER, "--recipe", str(recipe_file), "--scene-id", spec.scene_id,
           "--split", spec.split, "--seed", str(spec.seed), "--out", str(work)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    problems = verify_manifest(work) if work.is_dir() else [f"{work}: not written"]
    return f"exit {proc.returncode}; {problems[0]}; {_tail(proc)}" if problems else None


def stage_scan(spec: SceneSpec, recipe_file: Path, work: Path) -> str | None:
    """Plan the basis scan (no bpy): trajectory, keyframes, coverage."""
    from pipeline.basis_scan import plan_basis_scan

    plan = plan_basis_scan(work, recipes.load_recipe(recipe_file), spec.seed)
    return None if plan["keyframes"] else "the scan plan has no keyframes"


def stage_render(spec: SceneSpec, recipe_file: Path, work: Path) -> str | None:
    """Render the basis stream with Cycles (bpy, own process); resumes frame by frame."""
    from aclkit.scene_format import list_frames

    cmd = [sys.executable, "-m", "pipeline.render_basis", "--scene", str(work), "--recipe", str(recipe_file)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    plan = fileio.read_json(SceneLayout(work).scan_plan)
    wanted = [k["name"] for k in plan["keyframes"]]
    have = list_frames(SceneLayout(work).stream(plan["stream"]))
    if have != wanted:
        return f"exit {proc.returncode}; {len(have)}/{len(wanted)} frames rendered; {_tail(proc)}"
    return None


def stage_model(spec: SceneSpec, recipe_file: Path, work: Path) -> str | None:
    """Fuse the scene model (TSDF mesh + point cloud) from the dense basis stream, as a user would have it."""
    from policy.scene_model import build_scene_model_from_folder

    layout = SceneLayout(work)
    plan = fileio.read_json(layout.scan_plan)
    info = build_scene_model_from_folder(layout.stream(plan["stream"]), layout.scene_model)
    return None if info["triangles"] > 0 else "the fused scene model has no triangles"


def stage_qa(spec: SceneSpec, recipe_file: Path, work: Path) -> str | None:
    """Validate the dense basis stream's poses (pycolmap + depth consistency); a failed QA fails the scene."""
    from aclkit.qa import run_qa

    layout = SceneLayout(work)
    plan = fileio.read_json(layout.scan_plan)
    report = run_qa(layout.stream(plan["stream"]), layout.qa, recipes.load_recipe(recipe_file).qa)
    return None if report.passed else "QA failed: " + "; ".join(report.reasons)


# A stage is a function or a "module:function" path, imported only when the
# stage runs (later stages live in policy/ and pull in heavier imports).
StageFn = Callable[[SceneSpec, Path, Path], "str | None"]
SCENE_STAGES: dict[str, StageFn | str] = {
    "scene": stage_scene,
    "scan": stage_scan,
    "render": stage_render,
    "shade": "pipeline.vertex_lighting:stage_shade",
    "model": stage_model,
    "qa": stage_qa,
    "relocaliser": "policy.relocalise_tool:stage_relocaliser",
    "uncertainty": "policy.uncertainty_maps:stage_uncertainty",
}


# What each stage reads of earlier stages. Asking for a stage without these would
# build a scene that quietly differs from a default build: without "shade" the
# fast renderer falls back to the unlit albedo mesh, so every lattice frame of
# the uncertainty stage (and every number evaluated on it) changes.
STAGE_NEEDS: dict[str, tuple[str, ...]] = {
    "scan": ("scene",),
    "render": ("scan",),
    "shade": ("render",),  # calibrated against the Cycles frames
    "model": ("render",),
    "qa": ("render",),
    "relocaliser": ("render",),
    "uncertainty": ("shade", "model", "relocaliser"),
}


def check_stages(stages: Sequence[str]) -> list[str]:
    """``stages`` in build order; StageListError if one is unknown, the first is not 'scene', or one lacks
    a stage it reads (``STAGE_NEEDS``)."""
    unknown = sorted(set(stages) - set(SCENE_STAGES))
    if unknown or not stages or stages[0] != "scene":
        raise StageListError(f"must start with 'scene' and name stages among {list(SCENE_STAGES)}, "
                             f"got {list(stages)}")
    asked = set(stages)
    missing = {s: [n for n in STAGE_NEEDS.get(s, ()) if n not in asked] for s in stages}
    said = "; ".join(f"{s!r} reads the outputs of {', '.join(map(repr, n))}" for s, n in missing.items() if n)
    if said:
        raise StageListError(f"{said} (asked for {','.join(stages)}); add them: stages a scene already has "
                             f"are skipped, so listing them costs nothing")
    return [s for s in SCENE_STAGES if s in asked]


def stages_reading(stages: Sequence[str]) -> set[str]:
    """Every stage that reads the outputs of one of ``stages``, directly or through another stage."""
    readers: set[str] = set()
    frontier = set(stages)
    while frontier:
        frontier = {s for s, needs in STAGE_NEEDS.items() if frontier & set(needs)} - readers
        readers |= frontier
    return readers


# The version of what each stage writes. Bump one when its outputs change meaning
# or format: a complete scene built with an older version reruns that stage (and
# every later stage it has) on the next `make dataset`, in place. Scenes whose
# manifest predates this record count as version 1.
STAGE_VERSIONS: dict[str, int] = {
    "scene": 1,
    "scan": 1,
    "render": 1,
    "shade": 1,
    "model": 1,
    "qa": 1,
    "relocaliser": 1,
    "uncertainty": 2,  # 2: lattice format 2 with the stop rules' evidence
}


def scene_manifest_record(stages: Sequence[str]) -> dict:
    """What a complete scene's manifest says of how it was built (besides its files' checksums)."""
    return {"stages": list(stages), "stage_versions": {s: STAGE_VERSIONS[s] for s in stages}}


def stage_function(stage: str) -> StageFn:
    fn = SCENE_STAGES[stage]
    if isinstance(fn, str):
        module, _, name = fn.partition(":")
        fn = getattr(importlib.import_module(module), name)
    return fn


def recorded_stages(scene_dir: Path) -> list[str]:
    """Stages a complete scene was built with (from its manifest; older manifests predate the record)."""
    manifest = fileio.read_json(scene_dir / "manifest.json")
    if "stages" in manifest:
        return list(manifest["stages"])
    legacy = ["scene", "scan", "render"]
    return legacy + (["model"] if (SceneLayout(scene_dir).scene_model / "model.json").is_file() else [])


def built_stages(scene_dir: Path) -> list[str] | None:
    """``recorded_stages`` of a scene with a manifest; None for a folder without one (assembled by hand)."""
    return recorded_stages(scene_dir) if SceneLayout(scene_dir).manifest.is_file() else None


def lacking_default_stages(scene_dir: Path) -> list[str]:
    """Stages of a default build (``SCENE_STAGES``) that a complete scene's manifest does not record.

    Non-empty for a scene built by an older toolkit or with an explicit ``--stages``; [] when the
    folder has no manifest (nothing recorded to compare).
    """
    have = built_stages(scene_dir)
    return [] if have is None else [s for s in SCENE_STAGES if s not in have]


def current_stages(scene_dir: Path) -> list[str]:
    """The recorded stages of a complete scene up to the first one built by an older stage version."""
    versions = fileio.read_json(scene_dir / "manifest.json").get("stage_versions", {})
    current = []
    for stage in recorded_stages(scene_dir):
        if versions.get(stage, 1) != STAGE_VERSIONS[stage]:
            log.info("%s: stage %s was built by version %s, now %s: it and later stages run again",
                     scene_dir.name, stage, versions.get(stage, 1), STAGE_VERSIONS[stage])
            break
        current.append(stage)
    return current


def _marker(work: Path, stage: str) -> Path:
    return work / f".stage-{stage}.done"


def build_scene(spec: SceneSpec, recipe_file: Path, scene_dir: Path, stages: Sequence[str],
                done: Sequence[str] = ()) -> SceneResult:
    """Run the stages in the scene's partial folder; write the manifest and move it into place.

    ``done`` lists stages a complete ``scene_dir`` already has (current
    versions): the scene is then upgraded (moved back to its partial folder with
    those stages marked finished) instead of rebuilt. ``stages`` should include
    the stages the scene had that are not in ``done`` (outdated ones run again).
    """
    work = partial_folder(scene_dir)
    if done and scene_dir.is_dir():
        if work.exists():
            shutil.rmtree(work)
        invalidate(scene_dir)
        os.replace(scene_dir, work)
        for stage in done:
            _marker(work, stage).touch()
    elif scene_dir.exists():
        shutil.rmtree(scene_dir)  # a damaged or incomplete scene: rebuild
    if work.exists() and not _marker(work, stages[0]).exists():
        shutil.rmtree(work)  # the first stage never finished: start clean
    finished = [s for s in SCENE_STAGES if s in set(stages) | set(done)]
    clear_build_failure(scene_dir)
    for stage in finished:
        if _marker(work, stage).exists():
            continue
        log.info("%s: stage %s", spec.scene_id, stage)
        try:
            problem = stage_function(stage)(spec, recipe_file, work)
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
        _marker(work, stage).touch()
    for stage in finished:
        _marker(work, stage).unlink()
    write_manifest(work, scene_manifest_record(finished))
    os.replace(work, scene_dir)
    return SceneResult(spec.scene_id, spec.split, "upgraded" if done else "complete")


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
    if split not in (None, "train", "test"):
        raise ValueError(f"split must be 'train' or 'test', got {split!r}")
    out = Path(out)
    stages = check_stages(stages)
    recipe = recipes.load_recipe(recipe_name)
    specs = write_dataset_skeleton(recipe, out)
    log.info("recipe %s: %d scenes (%d train, %d test) -> %s", recipe.name, len(specs),
             recipe.splits.train, recipe.splits.test, out)
    require_stage(SCENE_BUILDER, "procedural scene generator", "issue #3")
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
