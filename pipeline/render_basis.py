"""Render a scene's planned basis scan with Cycles on the CPU (imports bpy).

Run as ``python -m pipeline.render_basis --scene <dir> --recipe <yaml>`` in
its own process (bpy leaks across scenes). Reads ``basis/scan.json`` (from
``pipeline.basis_scan``), opens ``scene.blend``, and renders every keyframe in
one Blender session with persistent data, adaptive sampling and
OpenImageDenoise. Per frame it writes, via ``aclkit.scene_format``:

* colour: the display-referred render (the .blend's view transform) as 8-bit PNG;
* depth: Cycles' Depth pass, which is planar z along the optical axis (checked
  against analytic depth in the tests), metres, 0 where nothing is hit or
  beyond ``max_depth_m``; float32 EXR plus uint16 millimetre PNG;
* pose: ``world_from_cam`` (OpenCV), the Blender camera being that pose times
  ``diag(1, -1, -1, 1)``.

With the recipe's ``sensor.enabled`` (off by default), depth gets structured-
light noise and holes and the recorded poses drift (``pipeline.sensor_model``);
the true poses are then kept in ``truth.json`` beside the frames.

Frames already written (pose file present) are skipped, so an interrupted
render resumes. The sparse stream links every other keyframe of the dense one.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np
from tqdm import tqdm

from aclkit import fileio
from aclkit.conventions import Intrinsics, blender_camera_from_opencv
from aclkit.recipe import RenderParams, SensorParams, derive_seed, load_recipe
from aclkit.scene_format import Frame, SceneLayout, frame_paths, list_frames, read_intrinsics, write_frame, write_intrinsics
from pipeline.sensor_model import drifted_poses, noisy_depth

CAMERA_NAME = "basis-camera"
SENSOR_SEED_STREAM = 5  # derive_seed(scan seed, this, ...) seeds the sensor model
SENSOR_WIDTH_MM = 36.0
NO_HIT_DEPTH = 1e9  # Cycles writes a huge depth (about 1e10) where a ray meets nothing


def configure_cycles(bpy, scene, params: RenderParams) -> None:
    """CPU Cycles tuned for many frames of one scene: persistent data, adaptive sampling, OIDN."""
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = params.samples
    scene.cycles.seed = params.seed
    scene.cycles.use_adaptive_sampling = True
    scene.cycles.adaptive_threshold = params.adaptive_threshold
    scene.cycles.use_denoising = params.denoise
    if params.denoise:
        scene.cycles.denoiser = "OPENIMAGEDENOISE"
        scene.cycles.denoising_input_passes = "RGB_ALBEDO_NORMAL"
        scene.cycles.denoising_prefilter = params.denoise_prefilter
    scene.render.use_persistent_data = True  # keep the BVH and shaders between frames
    scene.render.resolution_x = params.width
    scene.render.resolution_y = params.height
    scene.render.resolution_percentage = 100
    scene.render.pixel_aspect_x = scene.render.pixel_aspect_y = 1.0
    scene.render.film_transparent = False


def add_camera(bpy, scene, intr: Intrinsics, max_depth: float):
    """A Blender camera whose projection equals the pinhole ``intr`` (fx = fy, centred principal point)."""
    if intr.fx != intr.fy:
        raise ValueError(f"Blender cameras have square pixels: fx ({intr.fx}) must equal fy ({intr.fy})")
    if intr.cx != intr.width / 2.0 or intr.cy != intr.height / 2.0:
        raise ValueError(f"the principal point must be the image centre, got ({intr.cx}, {intr.cy})")
    cam = bpy.data.cameras.new(CAMERA_NAME)
    cam.sensor_fit = "HORIZONTAL"
    cam.sensor_width = SENSOR_WIDTH_MM
    cam.lens = intr.fx * SENSOR_WIDTH_MM / intr.width
    cam.clip_start = 0.02
    cam.clip_end = max_depth * 1.5
    obj = bpy.data.objects.new(CAMERA_NAME, cam)
    scene.collection.objects.link(obj)
    scene.camera = obj
    return obj


def add_depth_output(bpy, scene, directory: Path):
    """Compositor: the Depth pass to a float32 single-channel EXR per render."""
    scene.view_layers[0].use_pass_z = True
    tree = bpy.data.node_groups.new("basis-depth", "CompositorNodeTree")
    scene.compositing_node_group = tree
    layers = tree.nodes.new("CompositorNodeRLayers")
    out = tree.nodes.new("CompositorNodeOutputFile")
    out.directory = str(directory) + os.sep
    out.file_name = "depth"
    out.format.media_type = "IMAGE"
    out.format.file_format = "OPEN_EXR"
    out.format.color_depth = "32"
    out.format.color_mode = "BW"
    out.file_output_items.clear()
    out.file_output_items.new("FLOAT", "Depth")
    tree.links.new(layers.outputs["Depth"], out.inputs["Depth"])
    return out


def _read_written_depth(directory: Path) -> np.ndarray:
    import OpenEXR

    files = sorted(directory.glob("depth*.exr"))
    if len(files) != 1:
        raise RuntimeError(f"{directory}: expected one depth EXR from the compositor, found {[f.name for f in files]}")
    channels = OpenEXR.File(str(files[0]), separate_channels=True).channels()
    (channel,) = channels.values()
    depth = np.array(channel.pixels, dtype=np.float32)
    files[0].unlink()
    return depth


def render_stream(scene_dir: Path | str, recipe_path: str,
                  progress: Callable[[int, int], None] | None = None) -> dict:
    """Render the dense basis stream of ``scene_dir`` (resuming), then link the sparse one.

    ``progress(done, total)``, when given, is called after each written frame (the
    Blender add-on shows it and cancels between frames).
    """
    import bpy
    from mathutils import Matrix

    layout = SceneLayout(Path(scene_dir))
    recipe = load_recipe(recipe_path)
    plan = fileio.read_json(layout.scan_plan)
    intr = Intrinsics(**plan["intrinsics"])
    if (intr.width, intr.height) != (recipe.render.width, recipe.render.height):
        raise fileio.FormatError(layout.scan_plan, "field 'intrinsics': image size differs from the recipe's render size")
    dense = layout.stream(plan["stream"])
    dense.mkdir(parents=True, exist_ok=True)
    fileio.remove_temporaries(dense)  # an interrupted render's work folder and half-written frame files
    write_intrinsics(dense / "intrinsics.yaml", intr)
    done = set(list_frames(dense))
    todo = [k for k in plan["keyframes"] if k["name"] not in done]
    recorded = recorded_poses(plan, recipe.sensor)
    if recipe.sensor.enabled:
        fileio.write_json(dense / "truth.json", {
            "note": "frame-*.pose.txt hold the drifted (recorded) poses; these are the true ones",
            "sensor": dataclasses.asdict(recipe.sensor),
            "world_from_cam_true": {k["name"]: k["world_from_cam"] for k in plan["keyframes"]}})

    seconds = []
    if todo:
        bpy.ops.wm.open_mainfile(filepath=str(layout.blend))
        scene = bpy.context.scene
        configure_cycles(bpy, scene, recipe.render)
        camera = add_camera(bpy, scene, intr, recipe.render.max_depth_m)
        work = fileio.temporary_folder(dense, "render")  # .render-<random>: a resumed build removes a left one
        add_depth_output(bpy, scene, work)
        colour_png = work / "colour.png"
        settings = scene.render.image_settings
        settings.media_type, settings.file_format = "IMAGE", "PNG"
        settings.color_mode, settings.color_depth = "RGB", "8"
        try:
            for key in tqdm(todo, desc=f"render {layout.name}", unit="frame"):
                pose = np.asarray(key["world_from_cam"], dtype=np.float64)
                camera.matrix_world = Matrix(blender_camera_from_opencv(pose).tolist())  # rows
                start = time.perf_counter()
                bpy.ops.render.render(write_still=False)
                bpy.data.images["Render Result"].save_render(str(colour_png), scene=scene)
                seconds.append(time.perf_counter() - start)
                depth = _read_written_depth(work)
                depth[(depth >= NO_HIT_DEPTH) | (depth > recipe.render.max_depth_m) | ~np.isfinite(depth)] = 0.0
                if recipe.sensor.enabled:
                    index = int(key["name"].split("-")[1])
                    rng = np.random.default_rng(derive_seed(plan["seed"], SENSOR_SEED_STREAM, index))
                    depth = noisy_depth(depth, intr, recipe.sensor, rng)
                color = fileio.read_color(colour_png, (intr.height, intr.width))
                write_frame(dense, Frame(key["name"], color, depth, recorded[key["name"]]))
                if progress is not None:
                    progress(len(done) + len(seconds), len(plan["keyframes"]))
        finally:
            shutil.rmtree(work, ignore_errors=True)

    if plan.get("sparse_stream"):
        link_sparse(dense, layout.stream(plan["sparse_stream"]), plan["sparse_keyframes"])
    return {"rendered": len(todo), "skipped": len(done), "seconds_per_frame": seconds}


def recorded_poses(plan: dict, sensor: SensorParams) -> dict[str, np.ndarray]:
    """The pose written for each keyframe: the true one, or with SLAM-like drift when the sensor model is on."""
    true = [np.asarray(k["world_from_cam"], dtype=np.float64) for k in plan["keyframes"]]
    if sensor.enabled:
        true = drifted_poses(true, sensor, np.random.default_rng(derive_seed(plan["seed"], SENSOR_SEED_STREAM)))
    return {k["name"]: pose for k, pose in zip(plan["keyframes"], true)}


def link_sparse(dense: Path, sparse: Path, names: list[str]) -> None:
    """The sparse stream: the listed dense frames, hard-linked (copied across file systems)."""
    sparse.mkdir(parents=True, exist_ok=True)
    fileio.write_yaml(sparse / "intrinsics.yaml", fileio.read_yaml(dense / "intrinsics.yaml"))
    read_intrinsics(sparse / "intrinsics.yaml")
    if (dense / "truth.json").is_file():
        truth = fileio.read_json(dense / "truth.json")
        truth["world_from_cam_true"] = {n: truth["world_from_cam_true"][n] for n in names}
        fileio.write_json(sparse / "truth.json", truth)
    for name in names:
        src, dst = frame_paths(dense, name), frame_paths(sparse, name)
        for kind in ("color", "depth_exr", "depth_png", "pose"):  # pose last: the frame exists when it does
            if dst[kind].exists():
                continue
            try:
                os.link(src[kind], dst[kind])
            except OSError:
                shutil.copy2(src[kind], dst[kind])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m pipeline.render_basis", description=__doc__.splitlines()[0])
    p.add_argument("--scene", required=True, help="scene folder with scene.blend and basis/scan.json")
    p.add_argument("--recipe", required=True, help="recipe name or YAML (render settings)")
    args = p.parse_args(argv)
    result = render_stream(args.scene, args.recipe)
    s = result["seconds_per_frame"]
    print(f"rendered {result['rendered']} frames, skipped {result['skipped']}"
          + (f", {np.median(s):.2f} s per frame (median)" if s else ""), flush=True)
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    # bpy can crash at interpreter exit; the caller judges success by the files written.
    code = main()
    os._exit(code)
