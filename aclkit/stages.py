"""The scene stages of a dataset build, by name: order, what each reads, versions, manifests' record.

The registry names each stage's function as a ``"module:function"`` path: the
core only knows the names, and each stage's code lives with the package that
owns its outputs (``pipeline.stages``, ``policy.scene.model``, ``pipeline.qa_stage``,
...). ``orchestrate.build`` imports and runs them. To add a stage: write
``stage_<name>(spec, recipe_file, work) -> str | None`` (None on success,
else the reason it failed) in its package, add it to ``SCENE_STAGES``,
``STAGE_NEEDS`` and ``STAGE_VERSIONS``, and document its files in
``datasets/FORMAT.md``.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Sequence

from aclkit import fileio
from aclkit.scene_format import SceneLayout

log = logging.getLogger("aclkit")


class StageListError(ValueError):
    """A --stages list that cannot be built as asked (unknown, out of order or missing what a stage reads)."""


# Build order; each stage's function, imported only when the stage runs (the
# later stages pull in heavy imports).
SCENE_STAGES: dict[str, str] = {
    "scene": "pipeline.stages:stage_scene",
    "scan": "pipeline.stages:stage_scan",
    "render": "pipeline.stages:stage_render",
    "shade": "pipeline.vertex_lighting:stage_shade",
    "model": "policy.scene.model:stage_model",
    "qa": "pipeline.qa_stage:stage_qa",
    "relocaliser": "policy.relocaliser.tool:stage_relocaliser",
    "uncertainty": "policy.scene_uncertainty.stage:stage_uncertainty",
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
    "qa": ("render", "shade"),  # the tracking stream is rendered from the lit mesh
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
    "scene": 4,  # 2: curved, bevelled furniture at natural angles; 3: L/open-plan rooms, corridors, room_footprints;
    # 4: painted surfaces vary slowly in shade (scene.paint_variation)
    "scan": 3,  # 2: every room entered, per-room records; 3: rooms read from scene.yaml's room_footprints
    "render": 1,
    "shade": 1,
    "model": 2,  # 2: canonical vertex and point order (byte-deterministic), duplicate vertices merged
    "qa": 3,  # 3: pycolmap maps the keyframes with a tracking stream rendered along the scan path; vouched_by
    "relocaliser": 1,
    "uncertainty": 3,  # 2: lattice format 2 with the stop rules' evidence; 3: U_cd from the scene model
}


def scene_manifest_record(stages: Sequence[str]) -> dict:
    """What a complete scene's manifest says of how it was built (besides its files' checksums)."""
    return {"stages": list(stages), "stage_versions": {s: STAGE_VERSIONS[s] for s in stages}}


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


def stage_marker(work: Path, stage: str) -> Path:
    """The hidden marker of a finished stage in a scene's partial folder (a rerun resumes after it)."""
    return work / f".stage-{stage}.done"


def mark_finished(work: Path, stage: str) -> None:
    """Mark ``stage`` finished in the partial folder ``work``, with the version of the stage that ran."""
    stage_marker(work, stage).write_text(f"{STAGE_VERSIONS[stage]}\n")


def marked_version(work: Path, stage: str) -> int | None:
    """The version a finished stage's marker records; None without a marker; 1 for an empty (older) one."""
    path = stage_marker(work, stage)
    if not path.exists():
        return None
    text = path.read_text().strip()
    return int(text) if text.isdigit() else 1
