"""Test helper, run in a subprocess: a box room .blend whose mesh equals a PLY written beside it.

usage: python tests/blender_box_scene.py <scene folder>
"""

import sys
from pathlib import Path

import bpy
import numpy as np

from aclkit.fileio import write_mesh_ply
from aclkit.scene_format import SceneLayout
from aclkit.synthetic import box_room, checker_color

layout = SceneLayout(Path(sys.argv[1]))
verts, tris, cols = box_room((4.0, 3.0, 2.5), spacing=0.1, color_fn=checker_color(0.35))
write_mesh_ply(layout.mesh, verts, tris, cols)

bpy.ops.wm.read_factory_settings(use_empty=True)
scene = bpy.context.scene
me = bpy.data.meshes.new("room")
me.from_pydata(verts.tolist(), [], tris.tolist())
attr = me.color_attributes.new("Col", "FLOAT_COLOR", "POINT")
attr.data.foreach_set("color", np.concatenate([cols / 255.0, np.ones((len(cols), 1))], axis=1).ravel())
me.update()
obj = bpy.data.objects.new("room", me)
scene.collection.objects.link(obj)
mat = bpy.data.materials.new("room")
tree = mat.node_tree
bsdf = tree.nodes["Principled BSDF"]
vc = tree.nodes.new("ShaderNodeVertexColor")
vc.layer_name = "Col"
tree.links.new(vc.outputs["Color"], bsdf.inputs["Base Color"])
me.materials.append(mat)
light = bpy.data.lights.new("ceiling", "AREA")
light.energy = 40.0
light.size = 1.0
lamp = bpy.data.objects.new("ceiling", light)
lamp.location = (2.0, 1.5, 2.45)
scene.collection.objects.link(lamp)
scene.view_settings.view_transform = "Standard"
layout.blend.parent.mkdir(parents=True, exist_ok=True)
bpy.ops.wm.save_as_mainfile(filepath=str(layout.blend))
