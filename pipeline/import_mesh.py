"""Bring your own scan: turn an indoor mesh into a scene folder (no Blender needed).

``python -m pipeline.import_mesh --mesh room.ply --out data/my-scans/scenes/room --scene-id room [--up -y] [--scale 0.001]``

Reads PLY / OBJ / glTF (GLB) through Open3D, with vertex colours or a base
colour texture (sampled at the vertices), rotates the given up axis onto +z,
scales to metres, moves the floor (estimated, or ``--floor-z`` in the input
frame after rotation and scaling) to z = 0 (scene.yaml's ``world_from_input``
is that transform) and writes, like the procedural
builder: mesh/scene.ply, mesh/scene.xml, maps/traversable.{yaml,png},
preview.png, scene.yaml and manifest.json (last).
"""

from __future__ import annotations

import argparse
import logging
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from aclkit.fileio import FormatError
from aclkit.recipe import MapParams
from aclkit.scene_format import SceneLayout, SceneMetadata, write_manifest, write_metadata
from pipeline.scene_folder import GENERATOR, map_statistics, plain, write_mesh_map_preview
from pipeline.traversable import compute_map, estimate_floor_height

log = logging.getLogger("aclkit.pipeline")

NAMED_AXES = {"+x": (1, 0, 0), "-x": (-1, 0, 0), "+y": (0, 1, 0), "-y": (0, -1, 0), "+z": (0, 0, 1), "-z": (0, 0, -1)}
UNCOLOURED_GREY = 180  # vertex colour given to meshes without colours or textures


def parse_up(text: str) -> np.ndarray:
    """'+y', '-z', ... or three comma-separated numbers -> unit vector (3,)."""
    t = text.strip().lower()
    if t in NAMED_AXES or ("+" + t) in NAMED_AXES:
        v = np.array(NAMED_AXES.get(t, NAMED_AXES.get("+" + t)), np.float64)
    else:
        try:
            v = np.array([float(x) for x in t.split(",")], np.float64)
        except ValueError as e:
            raise ValueError(f"up axis {text!r}: expected +x/-x/+y/-y/+z/-z or 'ux,uy,uz'") from e
        if v.shape != (3,) or not np.all(np.isfinite(v)) or np.linalg.norm(v) < 1e-9:
            raise ValueError(f"up axis {text!r}: expected three finite numbers, not all zero")
    return v / np.linalg.norm(v)


def rotation_to_z(up: np.ndarray) -> np.ndarray:
    """The smallest rotation (3, 3) taking unit vector ``up`` to +z."""
    up = np.asarray(up, dtype=np.float64)
    if up[2] < -0.5:
        # Nearly down: first a half turn about x, so the formula below stays well conditioned.
        half = np.diag([1.0, -1.0, -1.0])
        return rotation_to_z(half @ up) @ half
    # Rodrigues with the unnormalised axis v = up x z (|v| = sin, c = cos): exact down to c = 1,
    # where normalising the axis loses precision.
    v = np.cross(up, [0.0, 0.0, 1.0])
    c = float(up[2])
    vx = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


def read_mesh(path: Path | str) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    """Vertices (N, 3) float64, colours (N, 3) uint8, faces (M, 3) int64 and where the colours came from."""
    import open3d as o3d

    path = Path(path)
    if not path.is_file():
        raise FormatError(path, "mesh file not found")
    if path.suffix.lower() not in (".ply", ".obj", ".gltf", ".glb", ".off", ".stl"):
        raise FormatError(path, "unsupported mesh format (PLY, OBJ, glTF/GLB, OFF, STL)")
    # Post-processing (assimp: OBJ, glTF) is what attaches materials' textures in Open3D 0.20.
    mesh = o3d.io.read_triangle_mesh(str(path), enable_post_processing=path.suffix.lower() != ".ply")
    v = np.asarray(mesh.vertices, np.float64)
    f = np.asarray(mesh.triangles, np.int64)
    if len(v) == 0 or len(f) == 0:
        raise FormatError(path, "no triangles read (is it a point cloud, or an unsupported variant?)")
    if mesh.has_vertex_colors():
        rgb = np.asarray(mesh.vertex_colors)
        return v, np.clip(np.rint(rgb * 255), 0, 255).astype(np.uint8), f, "vertex colours"
    if mesh.has_triangle_uvs() and any(not t.is_empty() for t in mesh.textures):
        return v, _texture_to_vertex_colors(mesh, len(v), f), f, "texture sampled at vertices"
    return v, np.full((len(v), 3), UNCOLOURED_GREY, np.uint8), f, "none (grey)"


def _texture_to_vertex_colors(mesh, n_vertices: int, faces: np.ndarray) -> np.ndarray:
    """Average of the texture (nearest texel) at each vertex's triangle corners."""
    uv = np.asarray(mesh.triangle_uvs).reshape(-1, 3, 2)
    mat_ids = np.asarray(mesh.triangle_material_ids) if mesh.has_triangle_material_ids() else np.zeros(len(faces), int)
    acc = np.zeros((n_vertices, 3))
    cnt = np.zeros(n_vertices)
    for mid in np.unique(mat_ids):
        tex = np.asarray(mesh.textures[min(int(mid), len(mesh.textures) - 1)])
        if tex.size == 0:  # a material without a texture: leave its vertices to other triangles or grey
            continue
        if tex.ndim == 2:
            tex = np.repeat(tex[..., None], 3, axis=2)
        tex = tex[..., :3].astype(np.float64)
        if tex.max() <= 1.0:
            tex = tex * 255
        h, w = tex.shape[:2]
        sel = mat_ids == mid
        corners = uv[sel].reshape(-1, 2)
        # UV origin at the lower-left of the image (OBJ / Open3D convention).
        col = np.clip(np.floor(corners[:, 0] % 1.0 * w), 0, w - 1).astype(int)
        row = np.clip(np.floor((1.0 - corners[:, 1] % 1.0) * h), 0, h - 1).astype(int)
        idx = faces[sel].ravel()
        np.add.at(acc, idx, tex[row, col])
        np.add.at(cnt, idx, 1)
    out = np.full((n_vertices, 3), float(UNCOLOURED_GREY))
    ok = cnt > 0
    out[ok] = acc[ok] / cnt[ok, None]
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def import_mesh(mesh_path: Path | str, out: Path | str, scene_id: str, up: str = "+z", scale: float = 1.0,
                floor_z: float | None = None, map_params: MapParams | None = None) -> SceneMetadata:
    """Write a scene folder for an external mesh (see the module docstring). Returns its metadata."""
    v, colors, faces, colour_source = read_mesh(mesh_path)
    return import_arrays(v, colors, faces, out, scene_id, up, scale, floor_z, map_params,
                         statistics={"source_mesh": str(Path(mesh_path).resolve()), "colour_source": colour_source})


def import_arrays(v: np.ndarray, colors: np.ndarray, faces: np.ndarray, out: Path | str, scene_id: str,
                  up: str | np.ndarray = "+z", scale: float = 1.0, floor_z: float | None = None,
                  map_params: MapParams | None = None, statistics: dict | None = None,
                  known_floor: np.ndarray | None = None, known_floor_radius_m: float = 0.0,
                  recipe: str = "import", split: str = "unassigned", seed: int = 0, rooms: int = 0,
                  title: str = "imported") -> SceneMetadata:
    """``import_mesh`` of a mesh in memory: vertices (N, 3), colours (N, 3) uint8 and faces (M, 3) in the input
    frame, ``up`` a named axis, 'ux,uy,uz' or a vector (3,).

    ``known_floor`` (K, 3), input frame: places known to be above the floor (a real scan's camera centres),
    turned and scaled like the mesh; the map counts the floor within ``known_floor_radius_m`` of their
    footprints as floor (``pipeline.traversable.compute_map``). ``statistics`` are added to scene.yaml's.
    """
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"scale must be a positive number, got {scale}")
    params = map_params or MapParams()
    rot = rotation_to_z(parse_up(up) if isinstance(up, str) else np.asarray(up, np.float64) / np.linalg.norm(up))
    v = (np.asarray(v, np.float64) @ rot.T) * scale
    fz = estimate_floor_height(v, faces) if floor_z is None else float(floor_z)
    v[:, 2] -= fz
    known_xy = None
    if known_floor is not None:
        known_xy = ((np.asarray(known_floor, np.float64).reshape(-1, 3) @ rot.T) * scale)[:, :2]
    result = compute_map(v, faces, params, floor_z=0.0, known_floor_xy=known_xy,
                         known_floor_radius_m=known_floor_radius_m)
    layout = SceneLayout(Path(out))
    vf = v.astype(np.float32)
    top = float(np.percentile(v[:, 2], 99.5))
    write_mesh_map_preview(layout, vf, colors, faces, [], result, top, f"{scene_id} ({title})",
                           f"aclkit {title} scan {scene_id}")
    res = params.resolution_m
    world_from_input = np.eye(4)
    world_from_input[:3, :3] = scale * rot
    world_from_input[2, 3] = -fz
    stats = {
        **(statistics or {}),
        "up_axis": up if isinstance(up, str) else ",".join(repr(float(x)) for x in np.ravel(up)),
        "scale": scale,
        "rotation_to_z_up": rot.tolist(),
        "floor_z_input_frame_m": fz,
        "floor_z_estimated": floor_z is None,
        "world_from_input": world_from_input.tolist(),  # input-frame points (metres after scale) to the world
        "observed_floor_area_m2": round(float(result.observed_floor.sum()) * res * res, 4),
        "vertices": int(len(v)),
        "triangles": int(len(faces)),
        **map_statistics(result),
    }
    if result.known_floor is not None:
        stats["known_floor_radius_m"] = known_floor_radius_m
        stats["floor_area_m2"] = round(float(result.has_floor.sum()) * res * res, 4)
    meta = SceneMetadata(scene_id=scene_id, seed=seed, recipe=recipe, generator=GENERATOR, split=split,
                         area_m2=stats.get("floor_area_m2", stats["observed_floor_area_m2"]), rooms=rooms,
                         bounds_min=[float(x) for x in vf.min(0)], bounds_max=[float(x) for x in vf.max(0)],
                         statistics=plain(stats))
    write_metadata(layout, meta)
    write_manifest(layout.root)
    return meta


def main(argv: list[str] | None = None) -> int:
    d = MapParams()
    ap = argparse.ArgumentParser(prog="python -m pipeline.import_mesh", description=__doc__.splitlines()[0])
    ap.add_argument("--mesh", required=True, type=Path, help="PLY / OBJ / glTF mesh")
    ap.add_argument("--out", required=True, type=Path, help="scene folder to write")
    ap.add_argument("--scene-id", required=True)
    ap.add_argument("--up", default="+z", help="the mesh's up axis: +x/-x/+y/-y/+z/-z or 'ux,uy,uz' (default +z)")
    ap.add_argument("--scale", type=float, default=1.0, help="multiplier to metres (0.001 for millimetres)")
    ap.add_argument("--floor-z", type=float, default=None, help="floor height after rotation and scaling (default: estimated)")
    ap.add_argument("--resolution", type=float, default=d.resolution_m, help="map metres per cell (0.01-0.05)")
    ap.add_argument("--agent-radius", type=float, default=d.agent_radius_m)
    ap.add_argument("--body-height", type=float, default=d.body_height_m)
    ap.add_argument("--step-height", type=float, default=d.step_height_m)
    ap.add_argument("--floor-tolerance", type=float, default=d.floor_tolerance_m,
                    help="how far below the band a floor may lie (noisy scans need more)")
    ap.add_argument("--floor-fill", type=float, default=0.3,
                    help="close holes in the observed floor up to this radius, metres (default 0.3)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    params = replace(d, resolution_m=args.resolution, agent_radius_m=args.agent_radius, body_height_m=args.body_height,
                     step_height_m=args.step_height, floor_tolerance_m=args.floor_tolerance,
                     floor_fill_radius_m=args.floor_fill)
    if not (0.01 <= params.resolution_m <= 0.05):
        log.error("--resolution must be 0.01-0.05 m")
        return 2
    try:
        meta = import_mesh(args.mesh, args.out, args.scene_id, args.up, args.scale, args.floor_z, params)
    except (FormatError, ValueError) as e:
        log.error("%s", e)
        return 2
    log.info("%s: %.2f m^2 traversable of %.2f m^2 observed floor", meta.scene_id,
             meta.statistics["traversable_area_m2"], meta.area_m2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
