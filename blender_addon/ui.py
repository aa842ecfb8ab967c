"""The sidebar panel (3D viewport, N panel, tab "aclkit") (bpy)."""

from __future__ import annotations

import bpy

_base_names: dict[str, tuple[float, str]] = {}  # recipe file -> (mtime, name): the panel redraws often


def _base_name(base: str) -> str:
    from aclkit.recipe import load_recipe, recipe_path

    path = recipe_path(base.strip())
    mtime = path.stat().st_mtime
    if _base_names.get(str(path), (None,))[0] != mtime:
        _base_names[str(path)] = (mtime, load_recipe(path).name)
    return _base_names[str(path)][1]


def _scene_label(settings) -> str:
    """``<name>-<split>-<NN> (seed S)``: the scene the knobs choose, with the seed make dataset gives it."""
    from aclkit.recipe import SPLIT_STREAMS, derive_seed

    name = settings.name.strip() or _base_name(settings.recipe)
    seed = derive_seed(settings.seed, SPLIT_STREAMS[settings.split], settings.index)
    return f"{name}-{settings.split}-{settings.index:02d} (seed {seed})"


class ACLKIT_PT_panel(bpy.types.Panel):
    bl_idname = "ACLKIT_PT_panel"
    bl_label = "aclkit scene generator"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "aclkit"

    def draw(self, context):
        layout = self.layout
        s = context.scene.aclkit
        job = context.window_manager.aclkit_job

        col = layout.column(align=True)
        row = col.row(align=True)
        row.prop(s, "recipe")
        row.operator("aclkit.load_recipe", text="", icon="FILE_REFRESH")
        col.prop(s, "name")
        col.prop(s, "seed")
        row = col.row(align=True)
        row.prop(s, "split", expand=True)
        col.prop(s, "index")
        try:
            col.label(text=_scene_label(s), icon="SCENE_DATA")
        except Exception:  # a partly typed recipe path: nothing to show yet
            pass

        box = layout.box()
        box.label(text="Knobs")
        c = box.column(align=True)
        c.prop(s, "rooms_min")
        c.prop(s, "rooms_max")
        c = box.column(align=True)
        c.prop(s, "area_min_m2")
        c.prop(s, "area_max_m2")
        c.prop(s, "area_mean_train_m2" if s.split == "train" else "area_mean_test_m2")
        c = box.column(align=True)
        c.prop(s, "textureless_wall_fraction", slider=True)
        c.prop(s, "repetition", slider=True)
        c.prop(s, "clutter", slider=True)

        layout.prop(s, "output_dir")
        layout.prop(s, "export_stages", placeholder="all stages, as make dataset")
        col = layout.column(align=True)
        col.enabled = not job.running
        col.operator("aclkit.generate_scene", icon="SCENE_DATA")
        from .view import map_object

        shown = (m := map_object(context.scene)) is not None and not m.hide_get()
        col.operator("aclkit.show_traversable_map", icon="MOD_FLUIDSIM",
                     text="Hide traversable map" if shown else "Show traversable map")
        col.operator("aclkit.plan_scan", icon="CAMERA_DATA")
        col.operator("aclkit.render_basis", icon="RENDER_ANIMATION")
        col.operator("aclkit.export_scene", icon="EXPORT")

        if job.running:
            box = layout.box()
            box.progress(factor=job.fraction, type="BAR", text=job.text or "working")
            box.operator("aclkit.cancel", icon="CANCEL")
        if s.scene_id:
            box = layout.box()
            box.label(text=s.scene_id, icon="FILE_FOLDER")
            if s.scan_keyframes:
                box.label(text=f"scan: {s.scan_keyframes} keyframes, coverage {100 * s.scan_coverage:.1f} % "
                               f"(target {100 * s.scan_coverage_target:.0f} %)")
            if s.rendered_frames:
                box.label(text=f"basis stream: {s.rendered_frames} frames")
            if s.exported_dir:
                box.label(text=f"exported: {s.exported_dir}")
        if s.status:
            layout.label(text=s.status[:200])


CLASSES = (ACLKIT_PT_panel,)


def register() -> None:
    for cls in CLASSES:
        bpy.utils.register_class(cls)


def unregister() -> None:
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
