"""U_cu of pose estimates in one scene: the scene model rendered at the estimate, registered with the observation."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from aclkit.conventions import Intrinsics
from policy.camera_uncertainty.clouds import _check_frame, colored_cloud, strided_intrinsics
from policy.camera_uncertainty.icp import DEFAULT_ICP, ICPConfig, Registration, pixel_stride, register
from policy.camera_uncertainty.uncertainty import CameraUncertainty


def model_renderer(mesh_path: Path | str, intr: Intrinsics):
    """A ``MitsubaRenderer`` of the scene model ``<scene>/model/mesh.ply`` at ``intr``.

    The TSDF export is Open3D's PLY layout (double coordinates, normals), which
    the renderer's strict scene-mesh reader refuses, so it is rewritten in the
    scene-mesh format into a temporary file that lives only while Mitsuba loads it.
    Zero-area triangles (marching cubes leaves a few) are dropped: they hide
    nothing, and their barycentric colour interpolation is undefined.
    """
    from aclkit.fileio import write_mesh_ply
    from policy.scene.renderer import MitsubaRenderer
    from policy.scene.model import read_mesh

    mesh = read_mesh(mesh_path)
    vertices = np.asarray(mesh.vertices, dtype=np.float32)
    triangles = np.asarray(mesh.triangles, dtype=np.int32)
    v = vertices.astype(np.float64)
    area2 = np.linalg.norm(np.cross(v[triangles[:, 1]] - v[triangles[:, 0]], v[triangles[:, 2]] - v[triangles[:, 0]]),
                           axis=1)
    triangles = triangles[area2 > 0.0]
    colors = (np.rint(np.clip(np.asarray(mesh.vertex_colors), 0.0, 1.0) * 255).astype(np.uint8)
              if mesh.has_vertex_colors() else np.full(vertices.shape, 128, np.uint8))
    with tempfile.TemporaryDirectory(prefix="aclkit-model-") as tmp:
        path = Path(tmp) / "model.ply"
        write_mesh_ply(path, vertices, triangles, colors)
        return MitsubaRenderer(path, intr)


class CameraUncertaintyEstimator:
    """U_cu of pose estimates in one scene: renders the scene model at the estimate and registers.

    ``intr`` are the observed frames' intrinsics. The reference is rendered
    only at the pixels the configuration keeps, with one renderer reused for
    every call.
    """

    def __init__(self, scene_dir: Path | str, intr: Intrinsics, config: ICPConfig = DEFAULT_ICP):
        from aclkit.scene_format import SceneLayout
        from policy.scene.model import MESH_NAME

        self.intr, self.config = intr, config
        self.stride = pixel_stride(intr, config)
        self.sub_intr = strided_intrinsics(intr, self.stride)
        self.renderer = model_renderer(SceneLayout(scene_dir).scene_model / MESH_NAME, self.sub_intr)

    def reference(self, estimate_world_from_cam: np.ndarray):
        """The scene model rendered at the estimate, at the kept pixels (``self.sub_intr``)."""
        return self.renderer.render(estimate_world_from_cam)

    def register(self, observed_color: np.ndarray, observed_depth: np.ndarray,
                 estimate_world_from_cam: np.ndarray | None) -> Registration:
        """The registration of the observation onto the model at the estimate (failed without a finite one)."""
        _check_frame(observed_color, observed_depth, self.intr, "observed frame")
        if estimate_world_from_cam is None:
            return Registration(None, 0.0)
        estimate = np.asarray(estimate_world_from_cam, dtype=np.float64)
        if estimate.shape != (4, 4):
            raise ValueError(f"estimate_world_from_cam: expected a 4x4 matrix, got shape {estimate.shape}")
        if not np.all(np.isfinite(estimate)):
            return Registration(None, 0.0)
        ref = self.reference(estimate)
        src = colored_cloud(observed_color, observed_depth, self.intr, self.stride)
        tgt = colored_cloud(ref.color, ref.depth, self.sub_intr)
        return register(*src, *tgt, self.config)

    def __call__(self, observed_color: np.ndarray, observed_depth: np.ndarray,
                 estimate_world_from_cam: np.ndarray | None) -> CameraUncertainty:
        """U_cu of the estimate; ICP_FAILED when there is no (finite) estimate or ICP fails."""
        reg = self.register(observed_color, observed_depth, estimate_world_from_cam)
        return reg.uncertainty(self.config.min_reference_overlap)
