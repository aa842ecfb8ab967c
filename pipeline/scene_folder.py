"""Writing the renderer-independent part of a scene folder (no bpy).

Shared by the procedural builder and the scan importer: the vertex-coloured
PLY, the Mitsuba scene next to it, the traversable map and the preview.
The caller writes ``scene.yaml`` and then the manifest, last.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

from aclkit import fileio
from aclkit.scene_format import SceneLayout, write_traversable_map
from pipeline.mesh_export import AreaEmitter, mitsuba_scene_xml
from pipeline.preview import write_preview
from pipeline.scene_plan import Light
from pipeline.traversable import MapResult

GENERATOR = "aclkit.pipeline 0.1.0"


def emitters_from_lights(lights: Sequence[Light]) -> list[AreaEmitter]:
    """The plan's lights as Mitsuba emitters of the same power: radiance P / (pi A) (one-sided Lambertian)."""
    return [AreaEmitter(lt.center, lt.u_axis, lt.v_axis, lt.u_len, lt.v_len,
                        lt.power_w / (math.pi * lt.u_len * lt.v_len)) for lt in lights]


def write_mesh_map_preview(layout: SceneLayout, vertices: np.ndarray, colors: np.ndarray, faces: np.ndarray,
                           emitters: Sequence[AreaEmitter], result: MapResult,
                           preview_z: float, title: str, comment: str, preview_faces: np.ndarray | None = None) -> None:
    """Write mesh/scene.ply, mesh/scene.xml (with ``emitters``), maps/traversable.{yaml,png} and preview.png.

    ``preview_faces`` (default: all) are the triangles the top view shows (e.g. without ceiling fittings).
    """
    fileio.write_mesh_ply(layout.mesh, vertices, faces, colors, comment)
    xml = mitsuba_scene_xml(layout.mesh.name, emitters)
    fileio.write_text(layout.mitsuba_scene, xml)
    write_traversable_map(layout.traversable_map, result.tmap)
    write_preview(layout.preview, vertices, colors, faces if preview_faces is None else preview_faces, result.tmap,
                  preview_z, title)


def plain(value: Any) -> Any:
    """``value`` with numpy scalars and arrays turned into Python numbers and lists (for YAML)."""
    if isinstance(value, dict):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return plain(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    return value


def map_statistics(result: MapResult) -> dict[str, float | list[float] | list[int]]:
    t = result.tmap
    h, w = t.free.shape
    return {
        "traversable_area_m2": round(float(t.free.sum()) * t.resolution ** 2, 4),
        "map_resolution_m": t.resolution,
        "map_shape": [int(h), int(w)],
        "map_origin": [float(t.origin[0]), float(t.origin[1])],
        "map_floor_z": float(result.floor_z),
    }
