"""What the add-on puts into the open Blender file: the scene, its traversable map, the scan (bpy).

Everything lives in collections tagged with the custom property
``aclkit_role`` ("scene", "map" or "scan"), so showing a new result removes
exactly the add-on's previous objects and data, nothing of the user's.
These objects are for looking at: the stages render ``scene.blend`` of the
scene folder in their own process, so editing them changes no output.
"""

from __future__ import annotations

from pathlib import Path

import bpy
import numpy as np

ROLE = "aclkit_role"
SCENE_COLLECTIONS = ("architecture", "furniture", "lights")  # what pipeline.blender_scene makes
MAP_NAME = "aclkit traversable map"
SCAN_PATH_NAME = "aclkit scan path"
MAP_LIFT_M = 0.02  # the map sits just above the floor, so it is not hidden by it
KEYFRAME_DISPLAY_M = 0.25  # drawn size of a keyframe's camera frustum


def tagged(scene, role: str) -> list:
    return [c for c in scene.collection.children if c.get(ROLE) == role]


def clear(scene, roles=("scene", "map", "scan")) -> int:
    """Remove the add-on's collections of these roles with their objects and data; returns how many IDs went."""
    ids = []
    for role in roles:
        for coll in tagged(scene, role):
            colls = [coll, *coll.children_recursive]
            objects = {o for c in colls for o in c.objects}
            data = {o.data for o in objects if o.data is not None}
            mats = {slot.material for o in objects for slot in o.material_slots if slot.material is not None}
            ids += [*objects, *data, *mats, *colls]
    unique = list({id(x): x for x in ids}.values())
    if unique:
        bpy.data.batch_remove(unique)
    return len(unique)


def _new_collection(scene, name: str, role: str):
    coll = bpy.data.collections.new(name)
    coll[ROLE] = role
    scene.collection.children.link(coll)
    return coll


def apply_render_settings(scene, width: int, height: int) -> None:
    """The look of the basis renders: Cycles, the recipe's image size, the Standard view transform."""
    scene.render.engine = "CYCLES"
    scene.render.resolution_x, scene.render.resolution_y = width, height
    scene.render.resolution_percentage = 100
    scene.view_settings.view_transform = "Standard"


def load_scene(scene, scene_dir: Path, scene_id: str) -> dict[str, int]:
    """Append the scene folder's ``scene.blend`` collections into ``scene`` (replacing the add-on's previous ones)."""
    from aclkit.scene_format import SceneLayout

    blend = SceneLayout(scene_dir).blend
    if not blend.is_file():
        raise FileNotFoundError(f"{blend}: not found")
    clear(scene)
    with bpy.data.libraries.load(str(blend), link=False) as (src, dst):
        missing = [c for c in SCENE_COLLECTIONS if c not in src.collections]
        dst.collections = [c for c in SCENE_COLLECTIONS if c in src.collections]
    if missing:
        raise RuntimeError(f"{blend}: collections {missing} are missing")
    parent = _new_collection(scene, f"aclkit {scene_id}", "scene")
    parent["aclkit_scene_dir"] = str(scene_dir)
    for coll in dst.collections:
        parent.children.link(coll)
    objects = [o for c in dst.collections for o in c.all_objects]
    return {"objects": len(objects), "meshes": sum(o.type == "MESH" for o in objects),
            "lights": sum(o.type == "LIGHT" for o in objects)}


def free_cell_quads(free: np.ndarray, resolution: float, origin: tuple[float, float]) -> np.ndarray:
    """(Q, 4, 2) corners (x, y, counter-clockwise) of one rectangle per horizontal run of free cells.

    ``free`` is (H, W) with row 0 at the top (largest y), as in ``TraversableMap``.
    """
    h, w = free.shape
    padded = np.zeros((h, w + 2), np.int8)
    padded[:, 1:-1] = free
    d = np.diff(padded, axis=1)
    rows, starts = np.nonzero(d == 1)
    _, ends = np.nonzero(d == -1)  # same row order as the starts: both scan row-major
    x0 = origin[0] + starts * resolution
    x1 = origin[0] + ends * resolution
    y0 = origin[1] + (h - 1 - rows) * resolution
    y1 = y0 + resolution
    return np.stack([np.stack([x0, y0], 1), np.stack([x1, y0], 1), np.stack([x1, y1], 1), np.stack([x0, y1], 1)], 1)


def _map_material():
    mat = bpy.data.materials.new(MAP_NAME)
    mat.diffuse_color = (0.1, 0.85, 0.25, 1.0)  # what the solid viewport shows
    tree = mat.node_tree
    tree.nodes.clear()
    out = tree.nodes.new("ShaderNodeOutputMaterial")
    bsdf = tree.nodes.new("ShaderNodeBsdfPrincipled")
    bsdf.inputs["Base Color"].default_value = (0.1, 0.85, 0.25, 1.0)
    bsdf.inputs["Alpha"].default_value = 0.5
    tree.links.new(bsdf.outputs["BSDF"], out.inputs["Surface"])
    mat.surface_render_method = "BLENDED"
    return mat


def show_map(scene, scene_dir: Path) -> dict[str, float]:
    """A flat mesh of the free cells of ``maps/traversable.yaml``, just above the floor."""
    from aclkit.scene_format import SceneLayout, read_metadata, read_traversable_map

    layout = SceneLayout(scene_dir)
    tmap = read_traversable_map(layout.traversable_map)
    floor_z = float(read_metadata(layout).statistics.get("map_floor_z", 0.0))
    clear(scene, ("map",))
    quads = free_cell_quads(tmap.free, tmap.resolution, tmap.origin)
    n = len(quads)
    verts = np.concatenate([quads.reshape(-1, 2), np.full((4 * n, 1), floor_z + MAP_LIFT_M)], 1)
    me = bpy.data.meshes.new(MAP_NAME)
    me.vertices.add(4 * n)
    me.vertices.foreach_set("co", verts.astype(np.float32).ravel())
    me.loops.add(4 * n)
    me.loops.foreach_set("vertex_index", np.arange(4 * n, dtype=np.int32))
    me.polygons.add(n)
    me.polygons.foreach_set("loop_start", (4 * np.arange(n)).astype(np.int32))
    me.update()
    me.materials.append(_map_material())
    obj = bpy.data.objects.new(MAP_NAME, me)
    obj["aclkit_map_resolution"] = float(tmap.resolution)
    _new_collection(scene, "aclkit map", "map").objects.link(obj)
    return {"free_m2": float(tmap.free.sum()) * tmap.resolution ** 2, "quads": n}


def map_object(scene):
    for coll in tagged(scene, "map"):
        for obj in coll.objects:
            return obj
    return None


def show_scan(scene, scene_dir: Path) -> dict:
    """The planned scan: a curve through the keyframe camera centres and a camera (frustum) per keyframe."""
    from aclkit import fileio
    from aclkit.conventions import blender_camera_from_opencv
    from aclkit.scene_format import SceneLayout
    from mathutils import Matrix

    plan = fileio.read_json(SceneLayout(scene_dir).scan_plan)
    keys = plan["keyframes"]
    if not keys:
        raise RuntimeError(f"{SceneLayout(scene_dir).scan_plan}: the scan has no keyframes")
    clear(scene, ("scan",))
    coll = _new_collection(scene, "aclkit scan", "scan")
    poses = [np.asarray(k["world_from_cam"], np.float64) for k in keys]
    # The basis stream's camera path: keyframes are at most keyframe_translation_m apart along the walk.
    curve = bpy.data.curves.new(SCAN_PATH_NAME, "CURVE")
    curve.dimensions = "3D"
    curve.bevel_depth = 0.01
    spline = curve.splines.new("POLY")
    spline.points.add(len(poses) - 1)
    co = np.concatenate([np.stack([p[:3, 3] for p in poses]), np.ones((len(poses), 1))], 1)
    spline.points.foreach_set("co", co.astype(np.float32).ravel())
    path = bpy.data.objects.new(SCAN_PATH_NAME, curve)
    coll.objects.link(path)
    intr = plan["intrinsics"]
    cam = bpy.data.cameras.new("aclkit keyframe")
    cam.sensor_fit = "HORIZONTAL"
    cam.sensor_width = 36.0
    cam.lens = float(intr["fx"]) * 36.0 / float(intr["width"])
    cam.clip_start = 0.02
    cam.display_size = KEYFRAME_DISPLAY_M
    sparse = set(plan.get("sparse_keyframes", []))
    for key, pose in zip(keys, poses):
        obj = bpy.data.objects.new(key["name"], cam)
        obj.matrix_world = Matrix(blender_camera_from_opencv(pose).tolist())
        obj["aclkit_sparse"] = key["name"] in sparse
        coll.objects.link(obj)
    apply_render_settings(scene, int(intr["width"]), int(intr["height"]))  # frustum aspect = the image's
    return {"keyframes": len(keys), "coverage": float(plan["coverage"]),
            "coverage_target": float(plan["coverage_target"]),
            "length_m": float(plan["trajectory_length_m"]), "stream": plan["stream"]}
