"""The dataset build's Blender-side stages: the procedural scene, the scan plan and the Cycles basis stream.

Each works in the scene's hidden partial folder and returns None on success or
the reason it failed (``aclkit.stages`` names them; ``orchestrate.build`` runs
them). The Blender stages run in their own subprocess (bpy leaks memory across
scenes and may crash at exit); success is judged by the files written, never by
the exit code alone.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from aclkit import fileio, recipe as recipes
from aclkit.recipe import SceneSpec
from aclkit.scene_format import SceneLayout, list_frames, verify_manifest

SCENE_BUILDER = "pipeline.build_scene"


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
    """Plan the basis scan (no bpy): rooms, trajectory, keyframes, coverage; fails when a room gets no keyframe."""
    from pipeline.basis_scan import ScanFailed, plan_basis_scan

    try:
        plan = plan_basis_scan(work, recipes.load_recipe(recipe_file), spec.seed)
    except ScanFailed as e:
        return str(e)
    return None if plan["keyframes"] else "the scan plan has no keyframes"


def stage_render(spec: SceneSpec, recipe_file: Path, work: Path) -> str | None:
    """Render the basis stream with Cycles (bpy, own process); resumes frame by frame."""
    cmd = [sys.executable, "-m", "pipeline.render_basis", "--scene", str(work), "--recipe", str(recipe_file)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    plan = fileio.read_json(SceneLayout(work).scan_plan)
    wanted = [k["name"] for k in plan["keyframes"]]
    have = list_frames(SceneLayout(work).stream(plan["stream"]))
    if have != wanted:
        return f"exit {proc.returncode}; {len(have)}/{len(wanted)} frames rendered; {_tail(proc)}"
    return None
