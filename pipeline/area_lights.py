"""The scene's rectangular area lights: read from ``mesh/scene.xml``, their geometry, their exact irradiance.

The rectangles and radiances are those of the Blender area lights
(``pipeline.scene_folder.emitters_from_lights``). ``polygon_irradiance`` is
the unoccluded irradiance from such a rectangle by Lambert's polygon formula
(no noise: shadows are ``pipeline.light_transport``'s); ``emitter_vertices``
finds the mesh vertices a camera sees as the light itself (fittings, window
panes just behind it).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Sequence

import numpy as np

from aclkit.fileio import FormatError
from pipeline.mesh_export import AreaEmitter


def read_area_lights(xml_path: Path | str) -> list[AreaEmitter]:
    """The rectangular area emitters of a Mitsuba scene description (``mesh/scene.xml``).

    Mitsuba's rectangle is [-1, 1]^2 in z = 0 facing +z, so the ``to_world``
    matrix's first two columns are the half-extent axes and the third the
    emission direction. Raises ``FormatError`` naming the file for anything
    this reader cannot take: a non-rectangle emitter, a sheared or mirroring
    matrix, a coloured radiance (the scenes' lights are white).
    """
    xml_path = Path(xml_path)
    if not xml_path.is_file():
        raise FormatError(xml_path, "file not found")
    try:
        root = ET.parse(xml_path).getroot()
    except ET.ParseError as e:
        raise FormatError(xml_path, f"not valid XML: {e}") from e
    lights = []
    for shape in root.iter("shape"):
        emitter = shape.find("emitter")
        if emitter is None:
            continue
        sid = shape.get("id", "?")
        if shape.get("type") != "rectangle" or emitter.get("type") != "area":
            raise FormatError(xml_path, f"shape {sid!r}: only rectangle area emitters are supported")
        mat = shape.find("./transform[@name='to_world']/matrix")
        rad = emitter.find("./rgb[@name='radiance']")
        if mat is None or rad is None:
            raise FormatError(xml_path, f"shape {sid!r}: needs a to_world matrix and an rgb radiance")
        try:
            m = np.array([float(x) for x in mat.get("value", "").replace(",", " ").split()]).reshape(4, 4)
            rgb = [float(x) for x in rad.get("value", "").replace(",", " ").split()]
        except ValueError as e:
            raise FormatError(xml_path, f"shape {sid!r}: unreadable matrix or radiance: {e}") from e
        if len(rgb) not in (1, 3) or (len(rgb) == 3 and max(rgb) - min(rgb) > 1e-6 * max(1.0, max(rgb))):
            raise FormatError(xml_path, f"shape {sid!r}: radiance {rgb} is not grey (white lights only)")
        a, b, n = m[:3, 0], m[:3, 1], m[:3, 2]
        la, lb = np.linalg.norm(a), np.linalg.norm(b)
        if la <= 0 or lb <= 0 or abs(a @ b) > 1e-6 * la * lb:
            raise FormatError(xml_path, f"shape {sid!r}: the rectangle's axes are degenerate or not orthogonal")
        u, v = a / la, b / lb
        if np.dot(np.cross(u, v), n) <= 0:
            raise FormatError(xml_path, f"shape {sid!r}: the matrix mirrors the rectangle")
        lights.append(AreaEmitter(tuple(m[:3, 3]), tuple(u), tuple(v), 2 * la, 2 * lb, float(rgb[0])))
    return lights


def light_corners(light: AreaEmitter) -> np.ndarray:
    """(4, 3) corners, counter-clockwise seen from the side the light emits to."""
    c, u, v = (np.asarray(x, dtype=np.float64) for x in (light.center, light.u_axis, light.v_axis))
    hu, hv = 0.5 * light.u_len * u, 0.5 * light.v_len * v
    return np.stack([c - hu - hv, c + hu - hv, c + hu + hv, c - hu + hv])


def light_normal(light: AreaEmitter) -> np.ndarray:
    return np.cross(np.asarray(light.u_axis, dtype=np.float64), np.asarray(light.v_axis, dtype=np.float64))


def polygon_irradiance(points: np.ndarray, normals: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """Irradiance (N,) at ``points`` with unit ``normals`` from a unit-radiance Lambertian polygon.

    Lambert's formula: E = 1/2 sum_i theta_i (g_i . n), g_i the unit normal
    of the plane through the point and edge i, theta_i the angle the edge
    subtends. The polygon is first clipped to the point's upper hemisphere
    (Sutherland-Hodgman against the tangent plane), as the formula assumes.
    Whether the polygon emits towards the point is the caller's test.
    """
    p = np.asarray(points, dtype=np.float64)
    n = np.asarray(normals, dtype=np.float64)
    k = len(corners)
    r = corners[None, :, :] - p[:, None, :]  # (N, K, 3)
    h = np.einsum("nkc,nc->nk", r, n)
    above = h > 0
    slots, valid = [], []
    for i in range(k):
        j = (i + 1) % k
        slots.append(r[:, i])
        valid.append(above[:, i])
        denom = np.where(h[:, i] == h[:, j], 1.0, h[:, i] - h[:, j])
        t = (h[:, i] / denom)[:, None]
        slots.append(r[:, i] + t * (r[:, j] - r[:, i]))
        valid.append(above[:, i] != above[:, j])
    poly = np.stack(slots, axis=1)  # (N, 2K, 3)
    ok = np.stack(valid, axis=1)
    # Move the kept vertices to the front, in order, and repeat the last one in
    # the unused slots: the padding edges have zero length and the wrap-around
    # edge closes the polygon.
    order = np.argsort(~ok, axis=1, kind="stable")
    poly = np.take_along_axis(poly, order[:, :, None], axis=1)
    count = ok.sum(axis=1)
    idx = np.minimum(np.arange(2 * k)[None, :], np.maximum(count - 1, 0)[:, None])
    poly = np.take_along_axis(poly, idx[:, :, None], axis=1)
    a, b = poly, np.roll(poly, -1, axis=1)
    cross = np.cross(a, b)
    norm = np.linalg.norm(cross, axis=2)
    theta = np.arctan2(norm, np.einsum("nkc,nkc->nk", a, b))
    proj = np.einsum("nkc,nc->nk", cross, n) / np.where(norm > 0, norm, 1.0)
    e = 0.5 * np.abs((theta * np.where(norm > 0, proj, 0.0)).sum(axis=1))
    return np.where(count >= 3, e, 0.0)


def emitter_vertices(vertices: np.ndarray, normals: np.ndarray, lights: Sequence[AreaEmitter],
                     depth_m: float = 5e-3, margin_m: float = 2e-3) -> np.ndarray:
    """(N,) index of the light that covers each vertex as seen by a camera, or -1.

    Blender's area lights are visible to the camera and sit 1-2 mm in front
    of the mesh's light fittings and window panes, so a vertex just behind a
    light's rectangle, facing its way, shows the light's radiance.
    """
    out = np.full(len(vertices), -1, np.int64)
    for i, lt in enumerate(lights):
        c = np.asarray(lt.center, dtype=np.float64)
        n = light_normal(lt)
        d = vertices - c
        behind = -(d @ n)
        su, sv = d @ np.asarray(lt.u_axis), d @ np.asarray(lt.v_axis)
        hit = ((behind >= -1e-4) & (behind <= depth_m) & (np.abs(su) <= 0.5 * lt.u_len + margin_m)
               & (np.abs(sv) <= 0.5 * lt.v_len + margin_m) & (normals @ n > 0.9))
        out[hit & (out < 0)] = i
    return out
