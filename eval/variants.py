"""Scene variants for the dense-versus-sparse comparison (the paper's supplement, "sparse data").

The sparse variant of a scene is what an agent would have with only the
sparse basis stream (every other keyframe): its scene model fused from that
stream, the forest adapted to it, and its uncertainty maps (pose lattice,
U_cd, U_wd) computed with that relocaliser. The episodes start from the dense
scene's stored test starts, so both streams are run from the same poses.

A variant is a folder beside the others under ``root``::

    <root>/<scene_id>/   scene.yaml, mesh/, maps/ and the sparse stream linked to the dense scene's files;
                         basis/scan.json naming the sparse stream as the one the stages read;
                         model/, relocaliser/, uncertainty/ and test_starts.txt built here
                         (test_starts.txt is the dense scene's)

It is built stage by stage and each finished stage is recorded in
``variant.json``, so an interrupted build resumes; a variant whose source
files changed (checksums in ``variant.json``) is rebuilt.
"""

from __future__ import annotations

import logging
import os
import shutil
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

from aclkit import fileio
from aclkit.fileio import FormatError
from aclkit.scene_format import SceneLayout

log = logging.getLogger("aclkit.eval")

VARIANT_FILE = "variant.json"


def _source_record(scene: SceneLayout, sparse: str) -> dict[str, Any]:
    stream = scene.stream(sparse)
    poses = sorted(stream.glob("*.pose.txt"))
    return {"source": str(scene.root.resolve()), "stream": sparse, "frames": len(poses),
            "scan_plan": fileio.sha256_file(scene.scan_plan), "mesh": fileio.sha256_file(scene.mesh),
            "test_starts": fileio.sha256_file(scene.test_starts)}


def _link(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    if dst.is_symlink() or dst.exists():
        return
    os.symlink(src.resolve(), dst)


def sparse_variant(scene_dir: Path | str, root: Path | str, uncertainty_params=None, workers: int | None = None) -> Path:
    """The sparse variant of ``scene_dir`` under ``root`` (built or resumed when needed); returns its folder."""
    from aclkit.recipe import UncertaintyParams
    from aclkit.scene_format import read_metadata

    scene = SceneLayout(scene_dir)
    plan = fileio.read_json(scene.scan_plan)
    sparse = plan.get("sparse_stream")
    if not sparse or not scene.stream(sparse).is_dir():
        raise FormatError(scene.scan_plan, "no sparse basis stream: the scene has no 'sparse_stream'")
    out = SceneLayout(Path(root) / scene.root.name)
    record = _source_record(scene, sparse)
    state_path = out.root / VARIANT_FILE
    state = fileio.read_json(state_path) if state_path.is_file() else {}
    if state.get("source_record") != record:
        if out.root.exists():
            log.info("%s: sparse variant out of date, rebuilding", out.root)
            shutil.rmtree(out.root)
        state = {"source_record": record, "done": []}
    out.root.mkdir(parents=True, exist_ok=True)
    for name in ("scene.yaml",):
        _link(scene.root / name, out.root / name)
    _link(scene.mesh.parent, out.mesh.parent)
    _link(scene.traversable_map.parent, out.traversable_map.parent)
    _link(scene.stream(sparse), out.stream(sparse))
    if not out.scan_plan.is_file():
        # The stages read the stream named "stream": here, the sparse one.
        fileio.write_json(out.scan_plan, {**plan, "stream": sparse, "keyframes": [
            k for k in plan.get("keyframes", []) if k["name"] in set(plan.get("sparse_keyframes", []))],
            "variant_of": str(scene.root.resolve())})
    seed = int(read_metadata(scene).seed) if scene.metadata.is_file() else int(plan.get("seed", 0))
    timings = dict(state.get("timings_s", {}))

    def stage(name: str, fn) -> None:
        if name in state["done"]:
            return
        t0 = time.perf_counter()
        fn()
        timings[name] = time.perf_counter() - t0
        state["done"].append(name)
        state["timings_s"] = timings
        fileio.write_json(state_path, state)

    def model() -> None:
        from policy.scene.model import build_scene_model_from_folder

        info = build_scene_model_from_folder(out.stream(sparse), out.scene_model)
        if info["triangles"] <= 0:
            raise RuntimeError(f"{out.root}: the sparse scene model has no triangles")

    def relocaliser() -> None:
        from policy.relocaliser.tool import stage_relocaliser

        problem = stage_relocaliser(SimpleNamespace(seed=seed), Path(), out.root)
        if problem:
            raise RuntimeError(f"{out.root}: {problem}")

    def uncertainty() -> None:
        from policy.scene_uncertainty.stage import build_uncertainty

        build_uncertainty(out.root, uncertainty_params or _recipe_params(scene) or UncertaintyParams(), seed=seed,
                          workers=workers)
        # Same starts as the dense scene (the stage wrote its own from the sparse U_cd).
        shutil.copyfile(scene.test_starts, out.test_starts)

    stage("model", model)
    stage("relocaliser", relocaliser)
    stage("uncertainty", uncertainty)
    return out.root


def _recipe_params(scene: SceneLayout):
    """The uncertainty settings the dense scene was processed with (its ``uncertainty/info.json``), else those of
    the dataset's recipe (``<dataset>/recipe.yaml``), else None."""
    import dataclasses

    from aclkit.recipe import UncertaintyParams, load_recipe

    info = scene.uncertainty / "info.json"
    if info.is_file():
        try:
            params = fileio.read_json(info)["params"]
            known = {f.name for f in dataclasses.fields(UncertaintyParams)}
            return UncertaintyParams(**{k: v for k, v in params.items() if k in known})
        except (FormatError, KeyError, TypeError):
            pass
    recipe = scene.root.parent.parent / "recipe.yaml"
    if recipe.is_file():
        try:
            return load_recipe(recipe).uncertainty
        except (FormatError, ValueError, AttributeError):
            return None
    return None
