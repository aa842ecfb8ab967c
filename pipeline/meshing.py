"""Scene plan -> vertex-coloured triangle mesh (numpy, no bpy).

Every panel becomes a grid of vertices whose colours are the panel material
evaluated at the vertex's texture coordinates: textured materials on a fine
grid (``texture_spacing_m``) so their detail survives as vertex colours,
plain paint on a coarse one (``plain_spacing_m``). Vertices are not shared
between panels (hard edges); triangles wind counter-clockwise seen from the
panel's visible side.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.geometry import Panel
from pipeline.materials import Material, evaluate, to_uint8
from pipeline.shapes import Patch


@dataclass
class SceneMesh:
    """Triangle mesh, world frame (z up, metres).

    vertices (N, 3) float32; colors (N, 3) uint8 sRGB albedo; faces (M, 3) int32;
    face_object / face_material (M,) int32 indices into ``object_names`` /
    ``material_names``.
    """

    vertices: np.ndarray
    colors: np.ndarray
    faces: np.ndarray
    face_object: np.ndarray
    face_material: np.ndarray
    object_names: list[str]
    material_names: list[str]

    def object_slice(self, index: int) -> "SceneMesh":
        """The sub-mesh of one object, with its own compact vertex numbering."""
        sel = self.face_object == index
        faces = self.faces[sel]
        used, inverse = np.unique(faces, return_inverse=True)
        return SceneMesh(self.vertices[used], self.colors[used], inverse.reshape(-1, 3).astype(np.int32),
                         self.face_object[sel], self.face_material[sel], self.object_names, self.material_names)


def panel_grid(panel: Panel, spacing: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Grid of a panel: vertices (N, 3) float64, texture coordinates (N, 2) metres, faces (M, 3)."""
    nu = max(1, int(np.ceil(panel.u_len / spacing - 1e-9)))
    nv = max(1, int(np.ceil(panel.v_len / spacing - 1e-9)))
    s = np.linspace(0.0, panel.u_len, nu + 1)
    t = np.linspace(0.0, panel.v_len, nv + 1)
    ss, tt = np.meshgrid(s, t)  # (nv + 1, nu + 1), row j is t[j]
    ss, tt = ss.ravel(), tt.ravel()
    verts = (np.asarray(panel.origin)[None, :] + ss[:, None] * np.asarray(panel.u_axis)[None, :]
             + tt[:, None] * np.asarray(panel.v_axis)[None, :])
    uv = np.stack([ss + panel.uv_offset[0], tt + panel.uv_offset[1]], axis=1)
    j, i = np.meshgrid(np.arange(nv), np.arange(nu), indexing="ij")
    v00 = (j * (nu + 1) + i).ravel()
    v10, v01 = v00 + 1, v00 + nu + 1
    v11 = v01 + 1
    faces = np.concatenate([np.stack([v00, v10, v11], 1), np.stack([v00, v11, v01], 1)])
    return verts, uv, faces


def build_mesh(object_panels: dict[str, list[Panel | Patch]], materials: dict[str, Material],
               texture_spacing: float, plain_spacing: float) -> SceneMesh:
    """Mesh every object's panels and curved patches (``pipeline.shapes``), in the dict's order (deterministic)."""
    if not (0 < texture_spacing <= plain_spacing):
        raise ValueError(f"need 0 < texture_spacing <= plain_spacing, got {texture_spacing}, {plain_spacing}")
    material_names = sorted(materials)
    mat_index = {m: i for i, m in enumerate(material_names)}
    verts, cols, faces, f_obj, f_mat = [], [], [], [], []
    offset = 0
    for oi, (name, panels) in enumerate(object_panels.items()):
        for p in panels:
            if p.material not in materials:
                raise ValueError(f"object {name!r}: unknown material {p.material!r}")
            m = materials[p.material]
            spacing = texture_spacing if m.textured else plain_spacing
            v, uv, f = p.mesh(spacing) if isinstance(p, Patch) else panel_grid(p, spacing)
            verts.append(v)
            cols.append(to_uint8(evaluate(m, uv[:, 0], uv[:, 1], v)))
            faces.append(f + offset)
            f_obj.append(np.full(len(f), oi, np.int32))
            f_mat.append(np.full(len(f), mat_index[p.material], np.int32))
            offset += len(v)
    return SceneMesh(np.concatenate(verts).astype(np.float32), np.concatenate(cols),
                     np.concatenate(faces).astype(np.int32), np.concatenate(f_obj), np.concatenate(f_mat),
                     list(object_panels), material_names)
