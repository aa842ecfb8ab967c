"""Worker process of the add-on: runs one ``make dataset`` stage on one scene folder.

Started by ``jobs.Worker`` as ``<python with bpy> -c <boot> <job.json>`` (the
bpy module) or ``blender --background --factory-startup --python-expr <boot>
-- <job.json>`` (Blender), where the boot code runs this file and calls
``main``. Self-contained on purpose (no imports from the add-on package):
``--factory-startup`` loads no extensions, so the job file carries the
parent's ``sys.path`` (the vendored ``aclkit``/``pipeline``/``policy`` and the
extension's wheels).

What each stage runs is what ``make dataset`` runs for it:

* ``scene`` and ``render`` are subprocesses in ``orchestrate.build``
  (``python -m pipeline.build_scene ...``, ``python -m pipeline.render_basis ...``);
  here they run in this process, which is already a fresh Blender, with the
  same arguments and the same success checks;
* every other stage is ``orchestrate.build``'s own stage function.

Events go to stdout as ``@@aclkit {json}`` lines: ``log``, ``progress``
(``done``/``total``) and one final ``result`` (``ok``, ``problem``). SIGTERM
interrupts at the next Python instruction, or during a render after the frame
being rendered, so ``finally`` blocks clean up; the caller escalates to SIGKILL if that takes too
long and removes leftovers itself.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import sys
import traceback

EVENT_PREFIX = "@@aclkit "


def emit(event: str, **fields) -> None:
    sys.stdout.write(EVENT_PREFIX + json.dumps({"event": event, **fields}) + "\n")
    sys.stdout.flush()


class _EventLog(logging.Handler):
    """Forward the pipeline's log lines to the add-on (its progress text)."""

    def __init__(self):
        super().__init__(logging.INFO)
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        text = record.getMessage()
        self.lines.append(text)
        emit("log", text=text)


# While Cycles renders, Python code runs inside the render engine's callbacks, and
# Blender catches (prints and drops) any exception raised there, so a signal would
# be lost. During a render the handler only records the request; the render loop
# acts on it between frames (see ``run_render``).
_defer_interrupt = False
_interrupt_pending = False


def _interrupt(signum, frame):
    global _interrupt_pending
    if _defer_interrupt:
        _interrupt_pending = True
        return
    raise KeyboardInterrupt(f"signal {signum}")


def _raise_if_interrupted() -> None:
    if _interrupt_pending:
        raise KeyboardInterrupt("signal during render")


def stage_function(stage: str):
    """``orchestrate.build``'s function for ``stage`` (a callable or a ``"module:function"`` path)."""
    import importlib

    from aclkit.stages import SCENE_STAGES

    fn = SCENE_STAGES[stage]
    if isinstance(fn, str):
        module, _, name = fn.partition(":")
        fn = getattr(importlib.import_module(module), name)
    return fn


def run_scene(spec, recipe_file: str, work: str, log: _EventLog) -> str | None:
    """``pipeline.stages.stage_scene`` with the builder in this process: its own manifest decides success."""
    from pathlib import Path

    from aclkit.scene_format import verify_manifest
    from pipeline import build_scene

    code = build_scene.main(["--recipe", recipe_file, "--scene-id", spec.scene_id, "--split", spec.split,
                             "--seed", str(spec.seed), "--out", work])
    problems = verify_manifest(work) if Path(work).is_dir() else [f"{work}: not written"]
    if problems:
        errors = [ln for ln in log.lines if ln][-3:]
        return f"exit {code}; {problems[0]}; {' | '.join(errors)}"
    return None


def run_render(spec, recipe_file: str, work: str) -> str | None:
    """``pipeline.stages.stage_render`` with the renderer in this process; every planned keyframe must exist."""
    from aclkit import fileio
    from aclkit.scene_format import SceneLayout, list_frames
    from pipeline.render_basis import render_stream

    layout = SceneLayout(work)
    plan = fileio.read_json(layout.scan_plan)
    dense = layout.stream(plan["stream"])
    emit("progress", done=len(list_frames(dense)) if dense.is_dir() else 0, total=len(plan["keyframes"]),
         text="opening the scene")

    def progress(done: int, total: int) -> None:
        emit("progress", done=done, total=total, text=f"frame {done}/{total}")
        _raise_if_interrupted()  # between two whole frames: the one just written stays

    global _defer_interrupt
    _defer_interrupt = True
    try:
        render_stream(work, recipe_file, progress=progress)
    finally:
        _defer_interrupt = False
    _raise_if_interrupted()
    wanted = [k["name"] for k in plan["keyframes"]]
    have = list_frames(layout.stream(plan["stream"]))
    return None if have == wanted else f"{len(have)}/{len(wanted)} frames rendered"


def run(job: dict, log: _EventLog) -> str | None:
    from pathlib import Path

    from aclkit.recipe import SceneSpec

    spec = SceneSpec(**job["spec"])
    stage, recipe_file, work = job["stage"], job["recipe_file"], job["work"]
    if stage == "scene":
        return run_scene(spec, recipe_file, work, log)
    if stage == "render":
        return run_render(spec, recipe_file, work)
    return stage_function(stage)(spec, Path(recipe_file), Path(work))


def main(job_file: str) -> int:
    with open(job_file) as f:
        job = json.load(f)
    for p in reversed(job.get("sys_path_prepend", [])):
        if p in sys.path:
            sys.path.remove(p)
        sys.path.insert(0, p)
    sys.path.extend(p for p in job.get("sys_path", []) if p not in sys.path)
    signal.signal(signal.SIGTERM, _interrupt)
    log = _EventLog()
    logging.basicConfig(level=logging.INFO, format="%(name)s %(levelname)s %(message)s")
    logging.getLogger().addHandler(log)
    code = 1
    try:
        problem = run(job, log)
        emit("result", ok=problem is None, problem=problem)
        code = 0 if problem is None else 1
    except KeyboardInterrupt:
        emit("result", ok=False, problem="cancelled")
        code = 130
    except Exception as e:  # reported to the add-on, which shows it as a Blender report
        traceback.print_exc()
        emit("result", ok=False, problem=f"{type(e).__name__}: {e}")
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)  # bpy can crash at interpreter exit; the verdict is already out


if __name__ == "__main__":
    main(sys.argv[-1])
