"""Lit vertex colours for the fast renderer: the "shade" dataset stage (no bpy).

The scene mesh (``mesh/scene.ply``) carries sRGB *albedo*; Cycles renders the
scene *lit* by its area lights (ceiling panels, window daylight). So that the
fast renderer stays a pure ray cast and still shows what Cycles shows, this
stage computes, once per scene, the display-referred outgoing radiance of
every vertex of a finer copy of the mesh and writes it as
``mesh/scene_lit.ply`` (``SceneLayout.lit_mesh``), with the settings, the
fitted exposure and its held-out errors in ``mesh/scene_lit.json``.

Model (Lambertian surfaces: radiance ``rho / pi * E``):

* **Resolution.** Lighting varies over tens of centimetres (soft shadows,
  fall-off near a light, darkening in corners) while plain walls are meshed
  at 0.5 m. Edges longer than ``max_edge_m`` are split at their midpoints
  (per edge, so neighbours agree: no T-junctions, no cracks) until none is;
  textured surfaces (2-3 cm) are left alone, so their colour detail is kept
  vertex for vertex. The surface itself does not move (depth is unchanged).
  Facing comes from the winding (counter-clockwise seen from the visible side,
  as the scene format's meshes are written).
* **Direct light.** The lights are read from ``mesh/scene.xml``: the same
  rectangles at the same radiance as the Blender area lights (see
  ``pipeline.scene_folder.emitters_from_lights``; Cycles' area light of power
  P has radiance P / (pi A), and the fitted direct factor of ~1.0 confirms
  it). Each vertex's unoccluded irradiance from each rectangle is *exact*
  (Lambert's polygon formula, the rectangle clipped to the vertex's
  hemisphere), so fall-off and cosines carry no noise; visibility is the
  integrand-weighted fraction of unblocked shadow rays to a stratified grid
  on the rectangle (Open3D / Embree). Vertices in a penumbra get a second,
  denser grid. One pattern serves every vertex of a light, so what noise
  remains is smooth banding, not speckle on textured surfaces.
* **Indirect light.** Interreflection is smooth: it is gathered at one point
  per ``indirect_spacing_m`` voxel of each connected surface and normal
  direction, with ``indirect_rays`` cosine-distributed rays, and interpolated
  to that surface's vertices with a Gaussian kernel. The hits are kept, so a
  bounce is a gather over the last bounce's vertex radiance (per channel:
  colour bleeds); ``bounces`` follows Cycles' default of 4 diffuse bounces.
  In a closed room the gathered energy is rho times the reflected energy to
  within 1 % per bounce (tested).
* **Display.** Cycles' frames use the "Standard" view transform (sRGB
  encoding of the clipped linear radiance, exposure 0); so does this. A
  vertex just behind a light (the fitting, the window pane) shows the light's
  radiance, as Blender's camera-visible area lights do.
* **Calibration.** Blender's Principled BSDF is not Lambertian: its
  dielectric coat (IOR 1.5) reflects a few per cent of the light whatever
  the albedo, which shows on dark materials, and Cycles clamps indirect
  samples. So radiance = (rho + s) / pi * (a E_direct + b E_indirect) with
  three constants (``Exposure``) fitted by robust least squares in display
  space to the scene's Cycles basis frames (the stage runs after "render"):
  pixels are matched by ray casting at the frames' true poses and kept where
  the depths agree, away from depth edges and unsaturated. A fit on the even
  frames is scored on the odd ones (``scene_lit.json``, beside the errors of
  the unlit albedo and of the uncalibrated model). On the mini and
  acl-synthetic scenes a ~ 1.00-1.05, b ~ 1.07-1.16, s ~ 0.03, and the
  held-out error falls from 30-55 levels (unlit albedo) and ~10 (uncalibrated)
  to ~4 (mean absolute, 8-bit).

Measured (2 shared cores): ~13 s of CPU for a mini scene (170k vertices
after subdivision), ~1 min for a 640x480 acl-synthetic scene (1.1 M
triangles); see ``benchmarks/bench_relocaliser_synthetic.py`` for what it
does to the relocaliser.

Code: ``pipeline.srgb`` (display encoding), ``pipeline.area_lights`` (the
lights and their exact irradiance), ``pipeline.shading_mesh`` (subdivision,
normals, ray casting), ``pipeline.light_transport`` (direct and indirect
light, ``Exposure``), ``pipeline.lighting_calibration`` (the fit to the
Cycles frames); this module runs them as the stage.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from aclkit import fileio
from aclkit.conventions import Intrinsics
from aclkit.fileio import FormatError
from aclkit.recipe import ShadeParams, validate_shade
from pipeline.area_lights import read_area_lights
from pipeline.light_transport import PHYSICAL, light_mesh
from pipeline.lighting_calibration import calibrate
from pipeline.mesh_export import AreaEmitter
from pipeline.srgb import display_uint8

log = logging.getLogger("aclkit")


@dataclass
class ShadeResult:
    vertices: np.ndarray  # (N, 3) float32
    triangles: np.ndarray  # (M, 3) int32
    colors: np.ndarray  # (N, 3) uint8 display-referred sRGB
    info: dict  # settings, counts, fitted exposure and errors: deterministic (written to scene_lit.json)
    seconds: dict  # timings of the steps (not written: a rebuild must give the same bytes)


def shade_mesh(vertices: np.ndarray, triangles: np.ndarray, albedo_srgb: np.ndarray,
               lights: Sequence[AreaEmitter], settings: ShadeParams, rng: np.random.Generator,
               intr: Intrinsics | None = None,
               frames: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]] = ()) -> ShadeResult:
    """Lit display colours of a (subdivided) copy of the mesh; calibrated on ``frames`` when given.

    ``albedo_srgb`` (N, 3) uint8; ``frames`` are (colour uint8, depth m, true
    world_from_cam) at ``intr``, rendered by Cycles. Without frames (or with
    ``settings.calibrate`` off) the physical model is used as is (``PHYSICAL``).
    """
    timings: dict[str, float] = {}
    lit = light_mesh(vertices, triangles, albedo_srgb, lights, settings, rng, timings)
    info: dict[str, Any] = {"settings": dataclasses.asdict(settings), "lights": len(lights),
                            "vertices_in": int(len(vertices)), "triangles_in": int(len(triangles)),
                            "vertices": int(len(lit.vertices)), "triangles": int(len(lit.triangles)),
                            "emitter_vertices": int((lit.emitter >= 0).sum()),
                            "indirect_representatives": lit.representatives,
                            "view_transform": "Standard (sRGB, exposure 0)", "calibration": None,
                            "exposure": PHYSICAL.to_dict()}
    exposure = PHYSICAL
    t0 = time.perf_counter()
    if settings.calibrate and len(frames):
        if intr is None:
            raise ValueError("calibration frames need their intrinsics")
        exposure, report = calibrate(lit, intr, frames, settings, rng)
        info.update(report, exposure=exposure.to_dict())
    timings["calibrate_s"] = time.perf_counter() - t0
    return ShadeResult(lit.vertices.astype(np.float32), lit.triangles, display_uint8(lit.linear(exposure)), info,
                       {k: round(x, 2) for k, x in timings.items()})


class _StreamFrames:
    """The dense basis stream as (colour, depth, true pose) tuples, read one at a time (a 640x480 scene has
    hundreds of frames: holding them all would cost more memory than the rest of the stage)."""

    def __init__(self, layout, plan: dict):
        from aclkit.scene_format import list_frames, read_intrinsics

        self.stream = layout.stream(plan["stream"])
        self.intr = read_intrinsics(self.stream / "intrinsics.yaml")
        self.names = list_frames(self.stream)
        # With the sensor model on, pose.txt holds the drifted (recorded) pose; pixels must be
        # matched at the true one.
        self.truth = {}
        if (self.stream / "truth.json").is_file():
            self.truth = fileio.read_json(self.stream / "truth.json").get("world_from_cam_true", {})

    def __len__(self) -> int:
        return len(self.names)

    def __getitem__(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        from aclkit.scene_format import read_frame

        name = self.names[i]
        f = read_frame(self.stream, name, self.intr)
        pose = np.asarray(self.truth[name], dtype=np.float64) if name in self.truth else f.world_from_cam
        return f.color, f.depth, pose


def shade_scene(scene_dir: Path | str, seed: int, settings: ShadeParams = ShadeParams()) -> dict:
    """Write ``mesh/scene_lit.ply`` and ``mesh/scene_lit.json`` of a scene folder; returns the info and timings."""
    from aclkit.scene_format import SceneLayout

    layout = SceneLayout(scene_dir)
    start = time.perf_counter()
    vertices, triangles, colors = fileio.read_mesh_ply(layout.mesh)
    lights = read_area_lights(layout.mitsuba_scene)
    if not lights:
        raise FormatError(layout.mitsuba_scene, "no area emitters: nothing to light the scene with")
    intr, frames = None, ()
    if settings.calibrate:
        if not layout.scan_plan.is_file():
            raise FormatError(layout.scan_plan, "not found: calibration needs the rendered basis stream")
        frames = _StreamFrames(layout, fileio.read_json(layout.scan_plan))
        intr = frames.intr
        if not len(frames):
            raise FormatError(layout.scan_plan, "the basis stream has no frames to calibrate with")
    rng = np.random.default_rng([int(seed), settings.seed_stream])
    result = shade_mesh(vertices, triangles, colors, lights, settings, rng, intr, frames)
    result.info["seed"] = int(seed)
    fileio.write_mesh_ply(layout.lit_mesh, result.vertices, result.triangles, result.colors,
                          f"aclkit lit mesh of {layout.name}: display-referred sRGB radiance")
    fileio.write_json(layout.lit_mesh.with_suffix(".json"), result.info)
    log.info("%s: lit mesh, %d vertices, exposure %s, %s", layout.name, result.info["vertices"],
             result.info["exposure"], result.seconds)
    return {**result.info, "seconds": {**result.seconds, "total_s": round(time.perf_counter() - start, 2)}}


def stage_shade(spec: Any, recipe_file: Path, work: Path) -> str | None:
    """Dataset stage (after "render"): the lit mesh the fast renderer shows; None on success or the reason.

    Settings are the recipe's ``shade`` section; the random draws are seeded
    by the scene's seed, so a rebuild writes the same bytes.
    """
    from aclkit.recipe import load_recipe

    try:
        settings = validate_shade(load_recipe(recipe_file).shade, recipe_file)
        info = shade_scene(work, spec.seed, settings)
    except (FormatError, ValueError) as e:
        return str(e)
    return None if info["vertices"] > 0 else "the lit mesh has no vertices"
