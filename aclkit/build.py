"""`make dataset`: build a recipe's scenes stage by stage, resumably.

Dataset folder::

    <out>/recipe.yaml     the recipe with every default filled in
    <out>/splits.yaml     scene ids per split
    <out>/scenes/<id>/    one scene folder each (see datasets/FORMAT.md)
    <out>/manifest.json   written when every scene is complete

Each scene is built by ``pipeline.build_scene`` in its own subprocess (bpy
leaks memory across scenes and may crash at exit); success is judged by the
scene's manifest, never by the exit code alone. A complete scene is skipped
on a rerun; an incomplete one is rebuilt from scratch.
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

from tqdm import tqdm

from aclkit import fileio, recipe as recipes
from aclkit.recipe import Recipe, SceneSpec
from aclkit.scene_format import SceneLayout, verify_manifest, write_manifest

log = logging.getLogger("aclkit")

SCENE_BUILDER = "pipeline.build_scene"


class StageMissing(RuntimeError):
    """A stage the dataset needs is not implemented in this version of the toolkit."""


@dataclass
class SceneResult:
    scene_id: str
    split: str
    status: str  # "complete", "skipped" (already complete) or "failed"
    detail: str = ""


def write_dataset_skeleton(recipe: Recipe, out: Path) -> list[SceneSpec]:
    """Write recipe.yaml and splits.yaml; refuse to mix two recipes in one folder."""
    specs = recipes.scene_specs(recipe)
    resolved = recipes.to_dict(recipe)
    existing = out / "recipe.yaml"
    if existing.is_file() and fileio.read_yaml(existing) != resolved:
        raise fileio.FormatError(existing, "this folder holds a dataset of a different recipe; "
                                 "choose another OUT or delete the folder")
    fileio.write_yaml(existing, resolved)
    splits = {"train": [s.scene_id for s in specs if s.split == "train"],
              "test": [s.scene_id for s in specs if s.split == "test"]}
    fileio.write_yaml(out / "splits.yaml", splits)
    return specs


def require_stage(module: str, what: str, issue: str) -> None:
    if importlib.util.find_spec(module.split(".")[0]) is None or importlib.util.find_spec(module) is None:
        raise StageMissing(f"the {what} ({module}) is not implemented yet ({issue}); "
                           "nothing was generated beyond recipe.yaml and splits.yaml")


def build_scene(spec: SceneSpec, recipe_file: Path, scene_dir: Path) -> SceneResult:
    """Run the scene builder in a subprocess; the manifest decides success."""
    if scene_dir.exists():
        shutil.rmtree(scene_dir)  # incomplete leftovers: rebuild from scratch
    tmp_dir = scene_dir.with_name(f".{scene_dir.name}.partial")
    if tmp_dir.exists():
        shutil.rmtree(tmp_dir)
    cmd = [sys.executable, "-m", SCENE_BUILDER, "--recipe", str(recipe_file), "--scene-id", spec.scene_id,
           "--split", spec.split, "--seed", str(spec.seed), "--out", str(tmp_dir)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    problems = verify_manifest(tmp_dir) if tmp_dir.is_dir() else [f"{tmp_dir}: not written"]
    if problems:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-5:]
        return SceneResult(spec.scene_id, spec.split, "failed",
                           f"exit {proc.returncode}; {problems[0]}; " + " | ".join(tail))
    os.replace(tmp_dir, scene_dir)
    return SceneResult(spec.scene_id, spec.split, "complete")


def build_dataset(recipe_name: str | Path, out: Path | str) -> list[SceneResult]:
    """Build (or resume) the dataset of ``recipe_name`` in ``out``."""
    out = Path(out)
    recipe = recipes.load_recipe(recipe_name)
    specs = write_dataset_skeleton(recipe, out)
    log.info("recipe %s: %d scenes (%d train, %d test) -> %s", recipe.name, len(specs),
             recipe.splits.train, recipe.splits.test, out)
    require_stage(SCENE_BUILDER, "procedural scene generator", "issue #3")
    results = []
    for spec in tqdm(specs, desc="scenes", unit="scene"):
        layout = SceneLayout(out / "scenes" / spec.scene_id)
        if layout.root.is_dir() and not verify_manifest(layout.root):
            results.append(SceneResult(spec.scene_id, spec.split, "skipped"))
            continue
        results.append(build_scene(spec, out / "recipe.yaml", layout.root))
    if all(r.status != "failed" for r in results):
        listed = [out / "recipe.yaml", out / "splits.yaml"]
        listed += [SceneLayout(out / "scenes" / s.scene_id).manifest for s in specs]
        write_manifest(out, {"recipe": recipe.name, "scenes": [s.scene_id for s in specs]}, files=listed)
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
