"""Fast RGB-D rendering of a scene mesh at any pose (the training side's instant frames).

The scene mesh carries its appearance in per-vertex colours (``mesh/scene.ply``,
see ``datasets/FORMAT.md``), so a frame is pure ray casting: one ray per
pixel centre, the hit's z-depth and its interpolated vertex colour. No
lighting is computed here; the mesh's colours are what the scene looks like.
For a procedural scene those of ``mesh/scene.ply`` are the unlit albedo; the
"shade" stage (``pipeline.vertex_lighting``) bakes the Cycles-like lighting
into ``mesh/scene_lit.ply``, which ``scene_renderer`` prefers.

``MitsubaRenderer`` casts with Mitsuba 3 / Dr.Jit (``llvm_ad_rgb`` on the CPU,
``cuda_ad_rgb`` on a GPU); the pose enters the kernel as opaque variables, so
one loaded scene renders any number of poses with a single compiled kernel.
``Open3DRenderer`` does the same with Open3D's Embree ray casting and serves
as the cross-check and fallback.

Output of ``render(world_from_cam)``: colour (H, W, 3) uint8 and planar depth
(H, W) float32 metres with 0 where no surface is hit (or beyond ``max_depth``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from aclkit.conventions import Intrinsics, check_rigid
from aclkit.fileio import read_mesh_ply


@dataclass
class RenderedFrame:
    color: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 metres, 0 = no hit


def _camera_rays(intr: Intrinsics, supersample: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit camera-frame ray directions, (S*S, H*W, 3), and their z components (S*S, H*W).

    Sub-pixel samples sit on a regular S x S grid inside each pixel; with
    S = 1 the single ray goes through the pixel centre.
    """
    if supersample < 1:
        raise ValueError(f"supersample must be >= 1, got {supersample}")
    offsets = (np.arange(supersample) + 0.5) / supersample
    rays = []
    for oy in offsets:
        for ox in offsets:
            u = np.arange(intr.width) + ox
            v = np.arange(intr.height) + oy
            uu, vv = np.meshgrid(u, v)
            d = np.stack([(uu - intr.cx) / intr.fx, (vv - intr.cy) / intr.fy, np.ones_like(uu)], -1).reshape(-1, 3)
            rays.append(d / np.linalg.norm(d, axis=1, keepdims=True))
    rays = np.stack(rays)
    return rays, rays[..., 2]


def _centre_sample(supersample: int) -> int:
    """Index of the sub-pixel sample nearest the pixel centre (exactly on it for odd S)."""
    return (supersample // 2) * supersample + supersample // 2


def _assemble(color: np.ndarray, hit_t: np.ndarray, z_of_unit_ray: np.ndarray, intr: Intrinsics,
              supersample: int, max_depth: float) -> RenderedFrame:
    """Per-sample colours (S*S*H*W, 3) in 0-255 and hit distances (S*S*H*W,), 0 = no hit -> a frame.

    Colour is averaged over the pixel's samples; depth is the centre sample's
    ray distance times its z component (planar depth).
    """
    s2, h, w = supersample ** 2, intr.height, intr.width
    col = color.reshape(s2, h, w, 3).mean(axis=0)
    c = _centre_sample(supersample)
    depth = hit_t.reshape(s2, h, w)[c] * z_of_unit_ray.reshape(s2, h, w)[c]
    depth[depth > max_depth] = 0.0
    # Rarely, a valid hit's interpolated vertex colour comes back NaN (seen in the lattice of one scene whose
    # mesh has no degenerate triangle): black, stated here rather than left to the float-to-uint8 cast
    # (which gives 0 on x86 too, but warns and is undefined).
    col = np.nan_to_num(col, nan=0.0)
    return RenderedFrame(np.clip(np.rint(col), 0, 255).astype(np.uint8), depth.astype(np.float32))


class MitsubaRenderer:
    """Colour and planar depth of a vertex-coloured PLY mesh, by Mitsuba 3 ray casting.

    ``supersample`` S averages colour over S x S rays per pixel (anti-aliasing,
    like a camera's pixel footprint); depth always comes from the pixel-centre
    ray when S is odd, else from the sample nearest the centre.
    """

    def __init__(self, mesh_path: Path | str, intr: Intrinsics, supersample: int = 1,
                 max_depth: float = math.inf, variant: str | None = None):
        from aclkit.runtime import import_mitsuba

        rays, z = _camera_rays(intr, supersample)  # validates supersample
        self.mi = mi = import_mitsuba(variant)
        import drjit as dr

        self.dr = dr
        self.intr, self.supersample, self.max_depth = intr, supersample, max_depth
        mesh_path = Path(mesh_path)
        read_mesh_ply(mesh_path)  # validates the file with a clear error before Mitsuba sees it
        # The PLY loader warns that uchar colours are not in [0, 1]; we read them
        # as the 0-255 values they are, so silence that one load.
        level = mi.log_level()
        mi.set_log_level(mi.LogLevel.Error)
        try:
            self.scene = mi.load_dict({"type": "scene",
                                       "mesh": {"type": "ply", "filename": str(mesh_path), "face_normals": True}})
        finally:
            mi.set_log_level(level)
        flat = rays.reshape(-1, 3).astype(np.float32)
        self._dirs_cam = mi.Vector3f(flat[:, 0], flat[:, 1], flat[:, 2])
        self._z_of_unit_ray = z.astype(np.float32)

    def _rays(self, world_from_cam: np.ndarray):
        mi, dr = self.mi, self.dr
        pose = check_rigid(world_from_cam, "world_from_cam")
        r = [dr.opaque(mi.Float, float(v)) for v in pose[:3, :3].ravel()]
        t = [dr.opaque(mi.Float, float(v)) for v in pose[:3, 3]]
        d = self._dirs_cam
        world_dir = mi.Vector3f(r[0] * d.x + r[1] * d.y + r[2] * d.z,
                                r[3] * d.x + r[4] * d.y + r[5] * d.z,
                                r[6] * d.x + r[7] * d.y + r[8] * d.z)
        return mi.Ray3f(mi.Point3f(t[0], t[1], t[2]), world_dir)

    def render_depth(self, world_from_cam: np.ndarray) -> np.ndarray:
        """The depth of ``render(world_from_cam)`` alone, (H, W) float32, the same values: no colour is
        interpolated (about half the cost of a small frame, which the cached environment renders every step)."""
        mi, dr = self.mi, self.dr
        si = self.scene.ray_intersect(self._rays(world_from_cam), ray_flags=mi.RayFlags.Minimal, coherent=True)
        hit_t = dr.select(si.is_valid(), si.t, 0.0)
        dr.eval(hit_t)
        s2, h, w = self.supersample ** 2, self.intr.height, self.intr.width
        c = _centre_sample(self.supersample)
        depth = np.asarray(hit_t).reshape(s2, h, w)[c] * self._z_of_unit_ray.reshape(s2, h, w)[c]
        depth[depth > self.max_depth] = 0.0
        return depth.astype(np.float32)

    def render(self, world_from_cam: np.ndarray) -> RenderedFrame:
        mi, dr = self.mi, self.dr
        # Primary rays are coherent; only the fields used below are computed.
        si = self.scene.ray_intersect(self._rays(world_from_cam), ray_flags=mi.RayFlags.Minimal | mi.RayFlags.UV,
                                      coherent=True)
        valid = si.is_valid()
        color = dr.select(valid, si.shape.eval_attribute_3("vertex_color", si, valid), 0.0)
        hit_t = dr.select(valid, si.t, 0.0)
        dr.eval(color, hit_t)
        # Dr.Jit gives colours as (3, N); the PLY loader keeps uchar colours as 0-255 values.
        return _assemble(np.asarray(color).T, np.asarray(hit_t), self._z_of_unit_ray, self.intr,
                         self.supersample, self.max_depth)


class Open3DRenderer:
    """The same frames by Open3D ray casting (Embree): a cross-check and a fallback."""

    def __init__(self, mesh_path: Path | str, intr: Intrinsics, supersample: int = 1, max_depth: float = math.inf):
        self._setup(*read_mesh_ply(mesh_path), intr, supersample, max_depth)

    @classmethod
    def from_mesh(cls, mesh, intr: Intrinsics, supersample: int = 1, max_depth: float = math.inf) -> "Open3DRenderer":
        """From an Open3D legacy ``TriangleMesh`` (e.g. the fused scene model; grey where it has no colours)."""
        vertices = np.asarray(mesh.vertices)
        colors = (np.rint(np.asarray(mesh.vertex_colors) * 255).astype(np.uint8) if mesh.has_vertex_colors()
                  else np.full(vertices.shape, 128, np.uint8))
        self = cls.__new__(cls)
        self._setup(vertices, np.asarray(mesh.triangles, dtype=np.int32), colors, intr, supersample, max_depth)
        return self

    def _setup(self, vertices: np.ndarray, triangles: np.ndarray, colors: np.ndarray, intr: Intrinsics,
               supersample: int, max_depth: float) -> None:
        import open3d as o3d

        rays, z = _camera_rays(intr, supersample)  # validates supersample
        self.o3d = o3d
        self._tris = triangles
        self._colors = colors.astype(np.float32)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(triangles.astype(np.uint32)))
        self.intr, self.supersample, self.max_depth = intr, supersample, max_depth
        self._dirs_cam = rays.reshape(-1, 3).astype(np.float32)
        self._z = z.astype(np.float32)

    def render(self, world_from_cam: np.ndarray) -> RenderedFrame:
        pose = check_rigid(world_from_cam, "world_from_cam")
        dirs = self._dirs_cam @ pose[:3, :3].T.astype(np.float32)
        rays = np.concatenate([np.broadcast_to(pose[:3, 3].astype(np.float32), dirs.shape), dirs], axis=1)
        out = self.scene.cast_rays(self.o3d.core.Tensor(np.ascontiguousarray(rays)))
        t_hit = out["t_hit"].numpy()
        prim = out["primitive_ids"].numpy().astype(np.int64)
        uv = out["primitive_uvs"].numpy()
        valid = np.isfinite(t_hit)
        tri = self._tris[np.where(valid, prim, 0)]
        # Open3D's barycentrics (u, v) weight vertices 1 and 2; vertex 0 gets 1 - u - v.
        w = np.stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=1)[..., None]
        col = (self._colors[tri] * w).sum(axis=1)
        col[~valid] = 0.0
        return _assemble(col, np.where(valid, t_hit, 0.0), self._z, self.intr, self.supersample, self.max_depth)


def scene_mesh_for_rendering(scene_dir: Path | str) -> Path:
    """The mesh file ``scene_renderer`` shows: the lit mesh when the scene has one, else the albedo mesh."""
    from aclkit.scene_format import SceneLayout

    layout = SceneLayout(scene_dir)
    return layout.lit_mesh if layout.lit_mesh.is_file() else layout.mesh


def scene_renderer(scene_dir: Path | str, intr: Intrinsics, supersample: int = 1, max_depth: float = math.inf,
                   variant: str | None = None) -> MitsubaRenderer:
    """The fast renderer of a dataset scene folder at ``intr``: the one place that picks the scene's mesh file.

    It renders ``mesh/scene_lit.ply`` (the "shade" stage's lit, display-referred
    colours, which look like the scene's Cycles frames) when the scene has it.
    Without it (a scene built before that stage, or an imported scan, whose
    colours are its captured appearance) it falls back to ``mesh/scene.ply``:
    for a procedural scene that is the *unlit albedo*, brighter and flatter
    than Cycles' frames (the relocaliser localises such frames markedly worse;
    ``benchmarks/results/relocaliser_synthetic.json``). Depth is the same
    either way: the lit mesh is the same surface, finer tessellated.
    """
    return MitsubaRenderer(scene_mesh_for_rendering(scene_dir), intr, supersample, max_depth, variant)
