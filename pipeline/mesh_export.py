"""The Mitsuba 3 scene description of a scene mesh (``mesh/scene.xml``).

The mesh itself is ``aclkit.fileio.write_mesh_ply``'s binary PLY. Colour
convention: a vertex colour c (uint8) is the surface's sRGB-encoded diffuse
albedo, i.e. the colour it shows in a display-referred image under unit
exposure. Blender reads it as an sRGB byte colour attribute (so Cycles uses
the linear albedo); the fast renderer shows it as is. Mitsuba's
``mesh_attribute`` texture cannot decode sRGB, so this description uses
c / 255 as reflectance: path-traced Mitsuba images are lighter and less
saturated than Cycles' (up to the sRGB curve), while its albedo and
ray-cast colours are exactly the baked ones.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence
from xml.sax.saxutils import quoteattr

import numpy as np


@dataclass(frozen=True)
class AreaEmitter:
    """A one-sided rectangular Lambertian emitter: centre (world, metres), unit in-plane axes, sizes, radiance.

    It emits along ``u_axis x v_axis``.
    """

    center: tuple[float, float, float]
    u_axis: tuple[float, float, float]
    v_axis: tuple[float, float, float]
    u_len: float
    v_len: float
    radiance: float

    def to_world(self) -> np.ndarray:
        """(4, 4) map from Mitsuba's rectangle ([-1, 1]^2 in z = 0, facing +z) to this emitter."""
        u, v = np.asarray(self.u_axis, float), np.asarray(self.v_axis, float)
        m = np.eye(4)
        m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = u * self.u_len / 2, v * self.v_len / 2, np.cross(u, v), self.center
        return m


def mitsuba_scene_xml(ply_name: str, emitters: Sequence[AreaEmitter] = ()) -> str:
    """Mitsuba 3 scene: a path integrator, the PLY with a diffuse BSDF coloured by ``vertex_color``, area lights.

    A scene without emitters still loads (for AOV renders).
    """
    lines = ['<scene version="3.0.0">',
             '    <integrator type="path">',
             '        <integer name="max_depth" value="6"/>',
             '    </integrator>',
             '    <shape type="ply" id="scene">',
             f'        <string name="filename" value={quoteattr(ply_name)}/>',
             '        <boolean name="face_normals" value="true"/>',
             '        <bsdf type="twosided">',
             '            <bsdf type="diffuse">',
             '                <texture type="mesh_attribute" name="reflectance">',
             '                    <string name="name" value="vertex_color"/>',
             # Mitsuba reads uchar colours as 0-255: scale them to albedo in [0, 1].
             '                    <float name="scale" value="0.00392156862745098"/>',
             '                </texture>',
             '            </bsdf>',
             '        </bsdf>',
             '    </shape>']
    for i, e in enumerate(emitters):
        matrix = " ".join(repr(float(x)) for x in e.to_world().ravel())
        lines += [f'    <shape type="rectangle" id="light{i}">',
                  '        <transform name="to_world">',
                  f'            <matrix value="{matrix}"/>',
                  '        </transform>',
                  '        <emitter type="area">',
                  f'            <rgb name="radiance" value="{e.radiance!r}"/>',
                  '        </emitter>',
                  '    </shape>']
    lines.append("</scene>")
    return "\n".join(lines) + "\n"
