"""Operators of the add-on (bpy): generate, show the map, plan the scan, render, export, cancel.

Each stage operator resolves the knobs into a recipe and a scene
(``knobs``), then runs the ``make dataset`` stages the scene still lacks up to
its own (``jobs.StageJob``): clicked in the interface it is modal (progress in
the panel and the status bar, Esc or Cancel stops it), called from a script
or in background mode it blocks. Expected failures (invalid knobs, an
unwritable folder, a stage that fails) are Blender reports, never tracebacks.
"""

from __future__ import annotations

import sys
import tempfile
import traceback
from pathlib import Path

import bpy

ADDON_DIR = Path(__file__).resolve().parent
WORKER = ADDON_DIR / "worker.py"
_job = None  # the running jobs.StageJob: one at a time per Blender session


def code_root() -> Path:
    """Where ``aclkit``, ``pipeline`` and ``policy`` are: the bundled copy, else (a source checkout) the repository."""
    vendor = ADDON_DIR / "vendor"
    return vendor if (vendor / "aclkit").is_dir() else ADDON_DIR.parent


def worker_command(job_file: Path) -> list[str]:
    """A fresh process with bpy that runs ``worker.py`` on ``job_file``."""
    boot = f"import runpy, sys; runpy.run_path({str(WORKER)!r})['main'](sys.argv[-1])"
    if bpy.app.binary_path:  # inside Blender: a background Blender, without user settings or extensions
        return [bpy.app.binary_path, "--background", "--factory-startup", "--python-exit-code", "1",
                "--python-expr", boot, "--", str(job_file)]
    # the bpy module: the same interpreter with the same isolation flags
    flags = [flag for flag, on in (("-I", sys.flags.isolated), ("-E", sys.flags.ignore_environment),
                                   ("-s", sys.flags.no_user_site), ("-S", sys.flags.no_site)) if on]
    return [sys.executable, *flags, "-c", boot, str(job_file)]


def output_folder(settings) -> Path:
    """The Output folder as an absolute path; relative to the .blend, or to the extension's data folder when unsaved."""
    raw = settings.output_dir.strip()
    if not raw:
        raise ValueError("Output: choose a folder")
    if raw.startswith("//") and not bpy.data.filepath:
        try:
            base = Path(bpy.utils.extension_path_user(__package__, path="data", create=True))
        except Exception:  # not installed as an extension (a source checkout)
            base = Path(tempfile.gettempdir()) / "aclkit-addon"
        return base / raw[2:]
    return Path(bpy.path.abspath(raw)).resolve()


def workspace(settings):
    """The knobs as (jobs.Workspace, recipe); KnobError or OSError when they cannot be used."""
    from . import jobs, knobs

    values = {prop: getattr(settings, prop) for prop in knobs.KNOBS}
    recipe = knobs.resolve(settings.recipe, settings.name, values)
    spec = knobs.choose_scene(recipe, settings.split, settings.index)
    out = output_folder(settings)
    jobs.writable_folder(out)
    return jobs.Workspace(out, recipe, spec, knobs.digest(recipe)), recipe


def _expected_errors():
    from aclkit.fileio import FormatError

    from .knobs import KnobError

    return (KnobError, FormatError, OSError, RuntimeError, ValueError)


def _report_error(op, e: Exception) -> None:
    if not isinstance(e, _expected_errors()):
        traceback.print_exc()  # for the console; the user sees the report
        op.report({"ERROR"}, f"aclkit: unexpected {type(e).__name__}: {e}")
    else:
        op.report({"ERROR"}, f"aclkit: {e}")


def _redraw(context) -> None:
    for window in context.window_manager.windows:
        for area in window.screen.areas:
            if area.type == "VIEW_3D":
                area.tag_redraw()


class _StageOperator(bpy.types.Operator):
    """Runs the make-dataset stages up to ``last_stage`` for the scene the knobs choose."""

    bl_options = {"REGISTER", "UNDO"}  # what it adds to the file is one undo step
    last_stage = "scene"
    export = False

    @classmethod
    def poll(cls, context):
        return _job is None

    # -- the job
    def _start(self, context):
        from . import jobs

        global _job
        settings = context.scene.aclkit
        ws, recipe = workspace(settings)
        stages = jobs.parse_stages(settings.export_stages) if self.export else jobs.stages_through(self.last_stage)
        job = jobs.StageJob(ws, stages, worker_command, list(sys.path), [str(code_root())], export=self.export)
        self._ws, self._recipe = ws, recipe
        _job = job.start()
        settings.status = f"{self.bl_label}: {ws.spec.scene_id} (seed {ws.spec.seed}) ..."
        return job

    def _finish(self, context, progress) -> set[str]:
        global _job
        _job = None
        state = context.window_manager.aclkit_job
        state.running, state.cancel_requested, state.fraction, state.text = False, False, 0.0, ""
        settings = context.scene.aclkit
        if progress.state == "cancelled":
            settings.status = f"{self.bl_label} cancelled"
            self.report({"WARNING"}, f"aclkit: {self.bl_label} cancelled; no scene folder was written")
            return {"CANCELLED"}
        if progress.state != "done":
            settings.status = f"{self.bl_label} failed: {progress.problem}"[:1000]
            self.report({"ERROR"}, f"aclkit: {self.bl_label} failed: {progress.problem}")
            return {"CANCELLED"}
        self.loaded = ""
        try:
            message = self._show(context, self._ws, self._recipe)
        except Exception as e:
            _report_error(self, e)
            return {"CANCELLED"}
        if self.loaded:
            message += f" ({self.loaded})"
        settings.status = message
        self.report({"INFO"}, f"aclkit: {message}")
        return {"FINISHED"}

    def _show(self, context, ws, recipe) -> str:
        """Put the results into the open file; returns the report line."""
        from . import view

        settings = context.scene.aclkit
        scene_dir = ws.scene_dir()
        if scene_dir is None:
            raise RuntimeError(f"{ws.work}: the scene stage has not finished")
        key = f"{ws.digest}/{ws.spec.scene_id}"  # the same scene, wherever its folder is now
        loaded = [c for c in view.tagged(context.scene, "scene") if c.get("aclkit_scene_key") == key]
        if self.last_stage == "scene" or not loaded:
            counts = view.load_scene(context.scene, scene_dir, ws.spec.scene_id)
            view.tagged(context.scene, "scene")[0]["aclkit_scene_key"] = key
            view.apply_render_settings(context.scene, recipe.render.width, recipe.render.height)
            self.loaded = f"{counts['meshes']} meshes and {counts['lights']} lights added to the file"
        settings.scene_id, settings.scene_dir = ws.spec.scene_id, str(scene_dir)
        return f"{ws.spec.scene_id} (seed {ws.spec.seed}) in {scene_dir}"

    # -- blocking: scripts and background mode
    def execute(self, context):
        try:
            job = self._start(context)
        except Exception as e:
            _report_error(self, e)
            return {"CANCELLED"}
        last = None
        while job.poll().state == "running":
            if job.progress.text != last:
                last = job.progress.text
                print(f"aclkit: {last}", flush=True)
            import time

            time.sleep(0.2)
        return self._finish(context, job.progress)

    # -- modal: the interface
    def invoke(self, context, event):
        if bpy.app.background:
            return self.execute(context)
        try:
            self._job = self._start(context)
        except Exception as e:
            _report_error(self, e)
            return {"CANCELLED"}
        wm = context.window_manager
        wm.aclkit_job.running, wm.aclkit_job.cancel_requested = True, False
        self._timer = wm.event_timer_add(0.25, window=context.window)
        wm.modal_handler_add(self)
        wm.progress_begin(0, 1000)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        wm = context.window_manager
        if (event.type == "ESC" and event.value == "PRESS") or wm.aclkit_job.cancel_requested:
            self._job.cancel()
        elif event.type != "TIMER":
            return {"PASS_THROUGH"}
        progress = self._job.poll()
        wm.aclkit_job.fraction, wm.aclkit_job.text = progress.fraction, progress.text
        wm.progress_update(int(progress.fraction * 1000))
        context.workspace.status_text_set(f"aclkit {self.bl_label}: {progress.text}  (Esc to cancel)")
        _redraw(context)
        if progress.state == "running":
            return {"PASS_THROUGH"}
        self._end_modal(context)
        return self._finish(context, progress)

    def cancel(self, context):  # Blender ends the modal operator (e.g. loading another file)
        if getattr(self, "_job", None) is not None:
            self._job.cancel()
            self._end_modal(context)
            self._finish(context, self._job.progress)

    def _end_modal(self, context):
        wm = context.window_manager
        wm.event_timer_remove(self._timer)
        wm.progress_end()
        context.workspace.status_text_set(None)


class ACLKIT_OT_generate_scene(_StageOperator):
    """Build the procedural scene of the knobs (make dataset's scene stage) and append it to this file"""

    bl_idname = "aclkit.generate_scene"
    bl_label = "Generate scene"
    last_stage = "scene"


class ACLKIT_OT_plan_scan(_StageOperator):
    """Plan the basis scan (make dataset's scan stage): the path as a curve, a camera per keyframe, the coverage"""

    bl_idname = "aclkit.plan_scan"
    bl_label = "Plan scan"
    last_stage = "scan"

    def _show(self, context, ws, recipe):
        from . import view

        text = super()._show(context, ws, recipe)
        info = view.show_scan(context.scene, ws.scene_dir())
        s = context.scene.aclkit
        s.scan_keyframes, s.scan_coverage = info["keyframes"], info["coverage"]
        s.scan_coverage_target, s.scan_length_m = info["coverage_target"], info["length_m"]
        return (f"scan with {info['keyframes']} keyframes, coverage {100 * info['coverage']:.1f} % of the observable "
                f"surface (target {100 * info['coverage_target']:.0f} %), path {info['length_m']:.1f} m, of {text}")


class ACLKIT_OT_render_basis(_StageOperator):
    """Render the basis stream with Cycles (make dataset's render stage; resumes where it stopped)"""

    bl_idname = "aclkit.render_basis"
    bl_label = "Render basis stream"
    last_stage = "render"

    def _show(self, context, ws, recipe):
        from aclkit import fileio
        from aclkit.scene_format import SceneLayout, list_frames

        text = super()._show(context, ws, recipe)
        layout = SceneLayout(ws.scene_dir())
        plan = fileio.read_json(layout.scan_plan)
        n = len(list_frames(layout.stream(plan["stream"])))
        context.scene.aclkit.rendered_frames = n
        return f"{n} basis frames in basis/{plan['stream']} of {text}"


class ACLKIT_OT_export_scene(_StageOperator):
    """Run every make-dataset stage the scene lacks and write it as <Output>/scenes/<scene id>"""

    bl_idname = "aclkit.export_scene"
    bl_label = "Export scene"
    export = True

    def _show(self, context, ws, recipe):
        text = super()._show(context, ws, recipe)
        context.scene.aclkit.exported_dir = str(ws.exported)
        return f"exported {text}"


class ACLKIT_OT_show_traversable_map(bpy.types.Operator):
    """Show (or hide) the traversable map of the generated scene as green cells just above the floor"""

    bl_idname = "aclkit.show_traversable_map"
    bl_label = "Show traversable map"
    bl_options = {"REGISTER", "UNDO"}

    action: bpy.props.EnumProperty(items=[("TOGGLE", "Toggle", ""), ("SHOW", "Show", ""), ("HIDE", "Hide", "")],
                                   default="TOGGLE", options={"SKIP_SAVE"})

    def execute(self, context):
        from . import view

        settings = context.scene.aclkit
        try:
            obj = view.map_object(context.scene)
            loaded_for = obj.get("aclkit_scene_id") if obj is not None else None  # the map of that scene
            if obj is not None and loaded_for == settings.scene_id and self.action != "SHOW" \
                    and not obj.hide_get() and not obj.hide_viewport:
                obj.hide_set(True)
                obj.hide_render = True
                self.report({"INFO"}, "aclkit: traversable map hidden")
                return {"FINISHED"}
            if self.action == "HIDE":
                return {"FINISHED"}
            if not settings.scene_dir or not Path(settings.scene_dir).is_dir():
                raise RuntimeError("no scene yet: press Generate scene first")
            if obj is not None and loaded_for == settings.scene_id:
                obj.hide_set(False)
                obj.hide_viewport = obj.hide_render = False
                self.report({"INFO"}, "aclkit: traversable map shown")
                return {"FINISHED"}
            info = view.show_map(context.scene, Path(settings.scene_dir))
            view.map_object(context.scene)["aclkit_scene_id"] = settings.scene_id
        except Exception as e:
            _report_error(self, e)
            return {"CANCELLED"}
        self.report({"INFO"}, f"aclkit: traversable map shown, {info['free_m2']:.1f} m² free")
        return {"FINISHED"}


class ACLKIT_OT_load_recipe(bpy.types.Operator):
    """Load the base recipe's values into the knobs"""

    bl_idname = "aclkit.load_recipe"
    bl_label = "Load recipe"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        from . import knobs

        settings = context.scene.aclkit
        try:
            values = knobs.knob_values(knobs.load_base(settings.recipe))
        except Exception as e:
            _report_error(self, e)
            return {"CANCELLED"}
        for prop, value in values.items():
            setattr(settings, prop, value)
        self.report({"INFO"}, f"aclkit: knobs loaded from recipe {settings.recipe}")
        return {"FINISHED"}


class ACLKIT_OT_cancel(bpy.types.Operator):
    """Stop the running aclkit job (finished stages are kept; no scene folder is half-written)"""

    bl_idname = "aclkit.cancel"
    bl_label = "Cancel"

    @classmethod
    def poll(cls, context):
        return _job is not None

    def execute(self, context):
        context.window_manager.aclkit_job.cancel_requested = True
        return {"FINISHED"}


CLASSES = (ACLKIT_OT_generate_scene, ACLKIT_OT_plan_scan, ACLKIT_OT_render_basis, ACLKIT_OT_export_scene,
           ACLKIT_OT_show_traversable_map, ACLKIT_OT_load_recipe, ACLKIT_OT_cancel)


def register() -> None:
    for cls in CLASSES:
        bpy.utils.register_class(cls)


def unregister() -> None:
    global _job
    if _job is not None:  # never leave a worker running behind a disabled add-on
        _job.cancel()
        _job = None
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
