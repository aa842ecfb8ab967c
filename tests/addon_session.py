"""Test helper, run in a subprocess with bpy: drive the Blender add-on and report what happened.

usage: python tests/addon_session.py <scenario> <args.json>

The add-on is imported from this checkout (``"mode": "source"``) or
installed from a built zip through Blender's own extension installer
(``"mode": "installed"``; set BLENDER_USER_RESOURCES to a scratch folder).
The last stdout line starting with ``ADDON_REPORT`` holds a JSON report;
large arrays go to files in ``args["report_dir"]``.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import traceback
from pathlib import Path

import bpy
import numpy as np

REPO = Path(__file__).resolve().parents[1]


def load_addon(args: dict):
    """The add-on module, registered."""
    if args.get("mode", "source") == "source":
        sys.path.insert(0, str(REPO))
        import blender_addon

        blender_addon.register()
        return blender_addon
    result = bpy.ops.extensions.package_install_files(filepath=args["zip"], repo="user_default",
                                                      enable_on_install=True)
    assert result == {"FINISHED"}, result
    import importlib

    return importlib.import_module("bl_ext.user_default.aclkit")


def call(op, **kw) -> dict:
    """Run an operator; an ERROR report makes bpy raise, which is what the interface shows."""
    try:
        return {"result": sorted(op(**kw)), "error": None}
    except RuntimeError as e:
        return {"result": ["CANCELLED"], "error": str(e)}


def registered() -> dict:
    names = ["ACLKIT_OT_generate_scene", "ACLKIT_OT_plan_scan", "ACLKIT_OT_render_basis", "ACLKIT_OT_export_scene",
             "ACLKIT_OT_show_traversable_map", "ACLKIT_OT_load_recipe", "ACLKIT_OT_cancel", "ACLKIT_PT_panel"]
    return {"types": {n: hasattr(bpy.types, n) for n in names},
            "scene_prop": hasattr(bpy.types.Scene, "aclkit"), "wm_prop": hasattr(bpy.types.WindowManager, "aclkit_job")}


def scenario_register(args: dict) -> dict:
    sys.path.insert(0, str(REPO))
    import blender_addon

    path_before = list(sys.path)
    out = {"before": registered(), "cycles": []}
    for _ in range(2):
        blender_addon.register()
        on = registered()
        on["recipe"] = bpy.context.scene.aclkit.recipe
        on["poll"] = bpy.ops.aclkit.generate_scene.poll()
        blender_addon.unregister()
        off = registered()
        out["cycles"].append({"on": on, "off": off, "sys_path_same": sys.path == path_before})
    return out


class _Layout:
    """Stands in for bpy.types.UILayout when drawing the panel headless: records and checks what is drawn."""

    def __init__(self, log: list):
        self.log = log
        self.enabled = True

    def _child(self, *a, **kw):
        return _Layout(self.log)

    column = row = box = split = _child

    def prop(self, data, name, **kw):
        if not hasattr(data, name):
            raise AttributeError(f"the panel draws {name!r}, which {type(data).__name__} does not have")
        self.log.append(("prop", name))

    def operator(self, idname, **kw):
        group, _, name = idname.partition(".")
        if not hasattr(getattr(bpy.ops, group), name):
            raise AttributeError(f"the panel draws operator {idname!r}, which is not registered")
        self.log.append(("operator", idname, kw.get("text")))

    def label(self, text="", **kw):
        self.log.append(("label", text))

    def progress(self, factor=0.0, text="", **kw):
        self.log.append(("progress", factor, text))


def scenario_draw_panel(args: dict) -> dict:
    """Run the panel's draw code: idle, with a scene and scan shown, and while a job runs."""
    from types import SimpleNamespace

    load_addon(args)
    from blender_addon import ui

    draws = {}
    s = bpy.context.scene.aclkit
    for state in ("idle", "results", "running"):
        if state == "results":
            s.scene_id, s.scan_keyframes, s.scan_coverage, s.rendered_frames = "mini-train-00", 9, 0.61, 9
            s.exported_dir, s.status = "/tmp/x", "done"
        if state == "running":
            bpy.context.window_manager.aclkit_job.running = True
            bpy.context.window_manager.aclkit_job.fraction = 0.5
        log: list = []
        ui.ACLKIT_PT_panel.draw(SimpleNamespace(layout=_Layout(log)), bpy.context)
        draws[state] = log
    return {"draws": draws}


def scenario_defaults(args: dict) -> dict:
    """The knobs of a fresh scene, and whether they resolve to the mini recipe exactly."""
    load_addon(args)
    from aclkit import recipe as recipes
    from blender_addon import knobs

    s = bpy.context.scene.aclkit
    values = {p: getattr(s, p) for p in knobs.KNOBS}
    resolved = recipes.to_dict(knobs.resolve(s.recipe, s.name, values))
    mini = recipes.to_dict(recipes.load_recipe("mini"))
    diff = {k: (resolved[k], mini[k]) for k in mini if resolved[k] != mini[k]}
    return {"recipe": s.recipe, "values": values, "resolved_equals_mini": resolved == mini, "resolved_diff": diff}


def scenario_persist_save(args: dict) -> dict:
    load_addon(args)
    s = bpy.context.scene.aclkit
    s.recipe = "acl-synthetic"  # the update loads its knobs; the values below then override them
    for k, v in args["values"].items():
        setattr(s, k, v)
    bpy.context.preferences.filepaths.save_version = 0
    bpy.ops.wm.save_as_mainfile(filepath=args["blend"])
    return {"saved": args["blend"]}


def scenario_persist_open(args: dict) -> dict:
    addon = load_addon(args)
    bpy.ops.wm.open_mainfile(filepath=args["blend"])
    s = bpy.context.scene.aclkit
    values = {k: getattr(s, k) for k in args["values"]}
    from blender_addon import knobs  # source mode

    recipe = knobs.resolve(s.recipe, s.name, {p: getattr(s, p) for p in knobs.KNOBS})
    return {"recipe": s.recipe, "values": values, "addon": addon.__name__,
            "resolved": {"name": recipe.name, "seed": recipe.seed, "repetition": recipe.scene.repetition,
                         "clutter": recipe.scene.clutter, "area_mean_test_m2": recipe.scene.area_mean_test_m2,
                         "textureless_wall_fraction": recipe.scene.textureless_wall_fraction}}


def scenario_errors(args: dict) -> dict:
    load_addon(args)
    s = bpy.context.scene.aclkit
    out = {}

    def reset():
        s.recipe = "mini"
        bpy.ops.aclkit.load_recipe()
        s.output_dir = args["out"]
        s.split, s.index, s.name = "train", 0, ""

    reset()
    s.rooms_min, s.rooms_max = 3, 2
    out["rooms"] = call(bpy.ops.aclkit.generate_scene)
    reset()
    s.area_mean_train_m2 = 50.0
    out["area_mean"] = call(bpy.ops.aclkit.plan_scan)
    reset()
    s.index = 5
    out["index"] = call(bpy.ops.aclkit.render_basis)
    reset()
    s.name = "bad name!"
    out["name"] = call(bpy.ops.aclkit.export_scene)
    reset()
    s.recipe = "no-such-recipe"
    out["recipe"] = call(bpy.ops.aclkit.generate_scene)
    reset()
    s.output_dir = args["unwritable"]
    out["unwritable"] = call(bpy.ops.aclkit.generate_scene)
    reset()
    s.export_stages = "scan,render"
    out["stages"] = call(bpy.ops.aclkit.export_scene)
    s.export_stages = ""
    reset()
    foreign = Path(args["foreign"])
    foreign.mkdir(parents=True, exist_ok=True)
    (foreign / "recipe.yaml").write_text("name: another\n")
    s.output_dir = str(foreign)
    out["foreign"] = call(bpy.ops.aclkit.export_scene)
    out["foreign_listing"] = sorted(p.name for p in (foreign / ".aclkit-work").rglob("*"))
    reset()
    out["map_first"] = call(bpy.ops.aclkit.show_traversable_map)
    out["load_bad_recipe"] = None
    s.recipe = str(Path(args["out"]) / "missing.yaml")
    out["load_bad_recipe"] = call(bpy.ops.aclkit.load_recipe)
    out["out_listing"] = sorted(p.name for p in Path(args["out"]).rglob("*")) if Path(args["out"]).exists() else []
    return out


def _hashes(folder: Path) -> dict[str, str]:
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file() and not p.name.startswith(".")}


def _scene_in_file() -> dict:
    """What the add-on put into the open file (its collections only)."""
    out = {"triangles": 0, "vertices": 0, "area_lights": 0, "kinds": {}, "color_sum": [0.0, 0.0, 0.0],
           "collections": sorted(c.name for c in bpy.context.scene.collection.children)}
    for coll in bpy.context.scene.collection.children:
        if coll.get("aclkit_role") != "scene":
            continue
        for ob in coll.all_objects:
            if ob.type == "MESH":
                me = ob.data
                out["triangles"] += len(me.polygons)
                out["vertices"] += len(me.vertices)
                vals = np.zeros(4 * len(me.vertices), np.float32)
                me.color_attributes["Col"].data.foreach_get("color_srgb", vals)
                sums = vals.reshape(-1, 4)[:, :3].astype(np.float64).sum(0)  # float32 sums drift on a large mesh
                out["color_sum"] = [a + float(b) for a, b in zip(out["color_sum"], sums)]
                if "aclkit_kind" in ob:
                    out["kinds"][ob["aclkit_kind"]] = out["kinds"].get(ob["aclkit_kind"], 0) + 1
            elif ob.type == "LIGHT" and ob.data.type == "AREA":
                out["area_lights"] += 1
    return out


def scenario_pipeline(args: dict) -> dict:
    addon = load_addon(args)
    report_dir = Path(args["report_dir"])
    report_dir.mkdir(parents=True, exist_ok=True)
    s = bpy.context.scene.aclkit
    s.recipe = args["recipe"]  # loads the recipe's knobs
    s.output_dir = args["out"]
    s.export_stages = args.get("export_stages", "")
    out = {"addon": addon.__name__, "knobs": {k: getattr(s, k) for k in ("seed", "rooms_min", "rooms_max",
                                                                            "repetition", "clutter")}}
    steps = args.get("steps", ["generate", "map", "plan", "render", "export"])
    if "generate" in steps:
        out["generate"] = call(bpy.ops.aclkit.generate_scene)
        out["generate"].update(scene_dir=s.scene_dir, scene_id=s.scene_id, status=s.status,
                               files=_hashes(Path(s.scene_dir)), in_file=_scene_in_file())
        out["generate_again"] = call(bpy.ops.aclkit.generate_scene)  # replaces, does not duplicate
        out["generate_again"]["in_file"] = _scene_in_file()
    if "map" in steps:
        out["map"] = call(bpy.ops.aclkit.show_traversable_map)
        obj = bpy.data.objects["aclkit traversable map"]
        co = np.zeros(3 * len(obj.data.vertices), np.float32)
        obj.data.vertices.foreach_get("co", co)
        np.save(report_dir / "map_vertices.npy", co.reshape(-1, 3))
        out["map"]["polygons"] = len(obj.data.polygons)
        out["map"]["visible"] = not obj.hide_get()
        out["map_toggle"] = call(bpy.ops.aclkit.show_traversable_map)
        out["map_toggle"]["visible"] = not obj.hide_get()
        call(bpy.ops.aclkit.show_traversable_map)  # shown again
    if "plan" in steps:
        out["plan"] = call(bpy.ops.aclkit.plan_scan)
        from aclkit.conventions import opencv_from_blender_camera

        scan = next(c for c in bpy.context.scene.collection.children if c.get("aclkit_role") == "scan")
        cams = sorted((o for o in scan.objects if o.type == "CAMERA"), key=lambda o: o.name)
        np.save(report_dir / "camera_poses.npy",
                np.stack([opencv_from_blender_camera(np.array(o.matrix_world)) for o in cams]))
        curve = bpy.data.objects["aclkit scan path"].data
        pts = np.zeros(4 * len(curve.splines[0].points), np.float32)
        curve.splines[0].points.foreach_get("co", pts)
        np.save(report_dir / "curve_points.npy", pts.reshape(-1, 4)[:, :3])
        out["plan"].update(camera_names=[o.name for o in cams], lens=cams[0].data.lens, status=s.status,
                           keyframes=s.scan_keyframes, coverage=s.scan_coverage,
                           resolution=[bpy.context.scene.render.resolution_x, bpy.context.scene.render.resolution_y])
    if "render" in steps:
        out["render"] = call(bpy.ops.aclkit.render_basis)
        out["render"].update(frames=s.rendered_frames, status=s.status, scene_dir=s.scene_dir)
    if "export" in steps:
        out["export"] = call(bpy.ops.aclkit.export_scene)
        out["export"].update(exported=s.exported_dir, scene_dir=s.scene_dir, status=s.status)
        out["export_again"] = call(bpy.ops.aclkit.export_scene)  # already complete: nothing to do
        out["export_again"]["status"] = s.status
    out["collections"] = sorted(c.name for c in bpy.context.scene.collection.children)
    # Where the workers' imports resolve (they get this process's sys.path).
    import importlib

    out["modules"] = {m: importlib.import_module(m).__file__ for m in args.get("report_modules", [])}
    if args.get("import_stage_modules"):
        # Each make-dataset stage's module, imported in a worker-like process: this one has the workers' sys.path.
        import subprocess

        code = ("import importlib, json, sys; from aclkit.stages import SCENE_STAGES; out = {}\n"
                "for k, f in SCENE_STAGES.items():\n"
                "    m = f.partition(':')[0] if isinstance(f, str) else f.__module__\n"
                "    try:\n        importlib.import_module(m); out[k] = 'ok'\n"
                "    except Exception as e:\n        out[k] = f'{type(e).__name__}: {e}'\n"
                "print('STAGES ' + json.dumps(out))")
        flags = ["-S"] if sys.flags.no_site else []
        proc = subprocess.run([sys.executable, *flags, "-c", code], capture_output=True, text=True,
                              env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
        line = next((ln for ln in proc.stdout.splitlines() if ln.startswith("STAGES ")), None)
        out["stage_modules"] = json.loads(line[7:]) if line else {"probe": proc.stderr[-2000:]}
    return out


def scenario_blend_digest(args: dict) -> dict:
    """A structural digest of .blend files: what they hold, not how Blender happened to lay out the bytes."""
    out = {}
    for path in args["blends"]:
        bpy.ops.wm.open_mainfile(filepath=path)
        d = {"objects": {}, "materials": {}}
        for ob in sorted(bpy.data.objects, key=lambda o: o.name):
            e = {"type": ob.type, "matrix": np.round(np.array(ob.matrix_world), 6).tolist(),
                 "props": {k: ob[k] for k in ob.keys() if isinstance(ob[k], (int, float, str))},
                 "collections": sorted(c.name for c in ob.users_collection)}
            if ob.type == "MESH":
                me = ob.data
                co = np.zeros(3 * len(me.vertices), np.float32)
                me.vertices.foreach_get("co", co)
                idx = np.zeros(len(me.loops), np.int32)
                me.loops.foreach_get("vertex_index", idx)
                col = np.zeros(4 * len(me.vertices), np.float32)
                me.color_attributes["Col"].data.foreach_get("color_srgb", col)
                mi = np.zeros(len(me.polygons), np.int32)
                me.polygons.foreach_get("material_index", mi)
                e["mesh"] = [hashlib.sha256(a.tobytes()).hexdigest() for a in (co, idx, col, mi)]
                e["materials"] = [m.name for m in me.materials]
            elif ob.type == "LIGHT":
                lt = ob.data
                e["light"] = [lt.type, round(lt.energy, 6), round(lt.size, 6), round(lt.size_y, 6)]
            d["objects"][ob.name] = e
        for m in sorted(bpy.data.materials, key=lambda m: m.name):
            nodes = sorted(n.bl_idname for n in m.node_tree.nodes)
            rough = next((n.inputs["Roughness"].default_value for n in m.node_tree.nodes
                          if n.bl_idname == "ShaderNodeBsdfPrincipled"), None)
            d["materials"][m.name] = [nodes, round(rough, 6) if rough is not None else None]
        sc = bpy.context.scene
        d["scene"] = {"engine": sc.render.engine, "samples": sc.cycles.samples, "denoise": sc.cycles.use_denoising,
                      "resolution": [sc.render.resolution_x, sc.render.resolution_y],
                      "view": sc.view_settings.view_transform,
                      "props": {k: sc[k] for k in sc.keys() if isinstance(sc[k], (int, float, str))},
                      "collections": sorted(c.name for c in sc.collection.children)}
        out[path] = d
    return out


if __name__ == "__main__":
    scenario, args = sys.argv[1], json.loads(Path(sys.argv[2]).read_text())
    try:
        report = {"ok": True, **globals()[f"scenario_{scenario}"](args)}
    except Exception as e:
        report = {"ok": False, "error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc()}
    print("ADDON_REPORT " + json.dumps(report, default=str), flush=True)
    sys.stderr.flush()
    os._exit(0)  # bpy may crash at interpreter exit; the report is out
