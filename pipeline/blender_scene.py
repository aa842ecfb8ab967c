"""Translate a scene plan and its mesh into a Blender scene and save the .blend (imports bpy).

Only ``pipeline.build_scene`` calls this, in its own process (bpy leaks
across scenes). Uses the data API only (no ``bpy.ops`` besides saving).

The Blender objects carry exactly the exported mesh, split per plan object,
with the same vertex colours (sRGB-encoded albedo) as a byte colour
attribute ``Col``; each
material's shader reads that attribute as its base colour (the procedural
pattern, evaluated in ``pipeline.materials``, is thereby baked) and adds the
material's roughness. Ceiling lights and window daylight are area lights,
visible to the camera like the emitters of the Mitsuba scene. The view transform is "Standard" so
a surface under unit exposure renders as its PLY colour, as in the fast
renderer. Cameras are left for the
rendering stage to add.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from aclkit import fileio
from aclkit.recipe import RenderParams
from pipeline.meshing import SceneMesh
from pipeline.scene_plan import ScenePlan

COLOR_ATTRIBUTE = "Col"


def _reset(bpy) -> None:
    for coll in (bpy.data.objects, bpy.data.meshes, bpy.data.lights, bpy.data.cameras, bpy.data.materials,
                 bpy.data.collections):
        for block in list(coll):
            coll.remove(block)


def _material(bpy, name: str, roughness: float):
    mat = bpy.data.materials.new(name)
    tree = mat.node_tree
    tree.nodes.clear()
    out = tree.nodes.new("ShaderNodeOutputMaterial")
    colour = tree.nodes.new("ShaderNodeVertexColor")
    colour.layer_name = COLOR_ATTRIBUTE
    bsdf = tree.nodes.new("ShaderNodeBsdfPrincipled")
    bsdf.inputs["Roughness"].default_value = roughness
    tree.links.new(colour.outputs["Color"], bsdf.inputs["Base Color"])
    tree.links.new(bsdf.outputs["BSDF"], out.inputs["Surface"])
    return mat


def _mesh_object(bpy, name: str, sub: SceneMesh, materials: dict, collection):
    me = bpy.data.meshes.new(name)
    n_v, n_f = len(sub.vertices), len(sub.faces)
    me.vertices.add(n_v)
    me.vertices.foreach_set("co", sub.vertices.astype(np.float32).ravel())
    me.loops.add(3 * n_f)
    me.loops.foreach_set("vertex_index", sub.faces.astype(np.int32).ravel())
    me.polygons.add(n_f)
    me.polygons.foreach_set("loop_start", (3 * np.arange(n_f)).astype(np.int32))
    used = sorted(set(int(i) for i in np.unique(sub.face_material)))
    for mi in used:
        me.materials.append(materials[sub.material_names[mi]])
    slot = {mi: k for k, mi in enumerate(used)}
    me.polygons.foreach_set("material_index", np.array([slot[int(i)] for i in sub.face_material], np.int32))
    # The PLY's colours are sRGB-encoded albedo: a byte colour attribute keeps them bit-exact and
    # hands the shader the linear albedo.
    attr = me.color_attributes.new(COLOR_ATTRIBUTE, "BYTE_COLOR", "POINT")
    rgba = np.concatenate([sub.colors.astype(np.float32) / 255.0, np.ones((n_v, 1), np.float32)], axis=1)
    attr.data.foreach_set("color_srgb", rgba.ravel())
    me.update()
    obj = bpy.data.objects.new(name, me)
    collection.objects.link(obj)
    return obj


def build_blend(plan: ScenePlan, mesh: SceneMesh, render: RenderParams, blend_path: Path | str,
                properties: dict[str, str | int | float]) -> dict[str, int]:
    """Build the Blender scene and save it to ``blend_path``; returns counts of what was made."""
    import bpy

    _reset(bpy)
    scene = bpy.context.scene
    for key, value in properties.items():
        scene[key] = value
    colls = {}
    for cname in ("architecture", "furniture", "lights"):
        colls[cname] = bpy.data.collections.new(cname)
        scene.collection.children.link(colls[cname])
    materials = {name: _material(bpy, name, m.roughness) for name, m in sorted(plan.materials.items())}
    furniture = {o.name for o in plan.objects}
    for i, name in enumerate(mesh.object_names):
        sub = mesh.object_slice(i)
        if len(sub.faces) == 0:
            continue
        obj = _mesh_object(bpy, name, sub, materials, colls["furniture" if name in furniture else "architecture"])
        if name in furniture:
            o = next(p for p in plan.objects if p.name == name)
            obj["aclkit_kind"], obj["aclkit_template"], obj["aclkit_room"] = o.kind, o.template, o.room
    from mathutils import Matrix

    for i, lt in enumerate(plan.lights):
        data = bpy.data.lights.new(f"{lt.kind}-light-{i}", type="AREA")
        data.shape = "RECTANGLE"
        data.size, data.size_y = lt.u_len, lt.v_len
        data.energy = lt.power_w
        obj = bpy.data.objects.new(f"{lt.kind}-light-{i}", data)
        # A Blender area light emits along its local -z: local x = u, z = -(u x v), y = z x x.
        u, n = np.asarray(lt.u_axis), np.cross(lt.u_axis, lt.v_axis)
        z = -n
        y = np.cross(z, u)
        m = np.eye(4)
        m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = u, y, z, lt.center
        obj.matrix_world = Matrix(m.tolist())
        obj.visible_camera = True
        colls["lights"].objects.link(obj)
    world = bpy.data.worlds.new("indoor") if scene.world is None else scene.world
    scene.world = world
    world.color = (0.02, 0.02, 0.02)

    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = render.samples
    scene.cycles.use_adaptive_sampling = True
    scene.cycles.adaptive_threshold = render.adaptive_threshold
    scene.cycles.use_denoising = render.denoise
    scene.render.resolution_x, scene.render.resolution_y = render.width, render.height
    scene.render.resolution_percentage = 100
    scene.render.use_persistent_data = True
    scene.view_settings.view_transform = "Standard"
    scene.unit_settings.system = "METRIC"

    bpy.context.preferences.filepaths.save_version = 0  # no .blend1 backups beside the scene
    blend_path = Path(blend_path)
    with fileio.atomic_path(blend_path) as tmp:
        tmp.unlink()  # Blender writes the file itself
        bpy.ops.wm.save_as_mainfile(filepath=str(tmp), check_existing=False, compress=True)
    return {"objects": len(bpy.data.objects), "materials": len(bpy.data.materials), "lights": len(bpy.data.lights)}
