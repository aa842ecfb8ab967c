"""Dataset recipes: typed configuration with every default in this one file.

A recipe is a YAML file in ``datasets/recipes/`` (or any path) whose keys
mirror the dataclasses below. Unknown keys and wrongly typed values are
errors that name the file and the key. ``scene_specs`` turns a recipe into the
deterministic list of scenes to build.
"""

from __future__ import annotations

import dataclasses
import enum
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Union

import numpy as np

from aclkit import fileio
from aclkit.fileio import FormatError

REPO_ROOT = Path(__file__).resolve().parents[1]
RECIPE_DIR = REPO_ROOT / "datasets" / "recipes"


@dataclass
class SceneParams:
    """Procedural floor plan and furnishing (``pipeline.scene_plan``). Metres, square metres.

    The total floor area of a split's scenes is drawn from a Beta distribution
    on [area_min_m2, area_max_m2] with the split's mean, stratified over the
    split's scenes so that a split's mean area lands close to its target.
    """

    rooms_min: int = 1
    rooms_max: int = 3
    area_min_m2: float = 25.0  # total floor area of a scene
    area_max_m2: float = 75.0
    area_mean_train_m2: float = 38.0  # target mean floor area of the train split (paper: 37.89)
    area_mean_test_m2: float = 43.0  # target mean floor area of the test split (paper: 43.17)
    area_concentration: float = 4.0  # Beta alpha + beta: larger gives areas closer to the mean
    min_room_area_m2: float = 6.0  # fewer rooms are made when the area cannot give each this much
    wall_height_min: float = 2.5
    wall_height_max: float = 3.0
    wall_thickness_m: float = 0.12  # interior walls; doorways are cut through them
    doorway_width_min: float = 0.8
    doorway_width_max: float = 1.2
    doorway_height_m: float = 2.1
    extra_door_probability: float = 0.3  # a door beyond the spanning tree between two adjacent rooms
    small_exit_probability: float = 0.0  # a room whose only exit is a minimum-width door
    # Layouts beyond rectangles (pipeline.floorplan): a room made of two cells joined through their shared
    # wall line is L-shaped; an open-plan living/kitchen room keeps a wall stub between its two parts; a
    # corridor (flats of 3+ rooms and 35+ m^2) is a strip every room beside it opens onto.
    l_shaped_room_probability: float = 0.3  # per room: it is made of two cells whose union is an L
    open_plan_probability: float = 0.3  # per scene: one room is an open-plan living/kitchen area
    corridor_probability: float = 0.5  # per scene with 3+ rooms: the rooms open off a corridor
    corridor_width_min_m: float = 1.1  # clear width of a corridor (the agent needs 2 x its radius)
    corridor_width_max_m: float = 1.5
    window_probability: float = 0.5  # per exterior wall of a room: a window (a daylight area light)
    textureless_wall_fraction: float = 0.7  # fraction of wall area in plain paint
    # Painted surfaces are not one flat colour: a slow +-3 % shade over about a metre (pipeline.materials
    # Material.variation). Centimetre-scale features see none of it, so plain paint stays textureless.
    paint_variation: float = 0.03
    repetition: float = 0.5  # 0..1: how often furniture comes in identical rows/grids
    similar_rooms_probability: float = 0.3  # two rooms share the same furniture set
    clutter: float = 0.5  # 0..1: density of small objects
    furniture_clearance_m: float = 0.6  # free gap kept around free-standing pieces (agent needs 2 x radius)
    doorway_clearance_m: float = 0.9  # depth in front of a doorway (each side) kept free of furniture
    texture_spacing_m: float = 0.02  # vertex spacing on textured surfaces (colour detail survives)
    plain_spacing_m: float = 0.5  # vertex spacing on plain-paint surfaces
    max_attempts: int = 10  # regenerations (next derived seed) before giving up


@dataclass
class MapParams:
    """Traversable map for a camera on the agent's 1 m plane (``pipeline.traversable``)."""

    resolution_m: float = 0.02  # metres per cell (1-5 cm)
    agent_radius_m: float = 0.2  # obstacles are dilated by this
    body_height_m: float = 2.0  # anything from the floor to this height is an obstacle
    step_height_m: float = 0.05  # geometry lower than this above the floor (rugs) is stepped over
    floor_tolerance_m: float = 0.05  # a cell has floor if an up-facing surface lies this close to floor level
    floor_fill_radius_m: float = 0.0  # holes in the observed floor up to this radius count as floor (scans)
    min_traversable_m2: float = 8.0  # scenes with less free area are rejected
    min_room_free_m2: float = 1.0  # each room needs this much free area in the reachable component


@dataclass
class ScanParams:
    """SLAM-like basis scan and its keyframes."""

    keyframe_translation_m: float = 0.5
    keyframe_rotation_deg: float = 60.0
    camera_height: str = "agent"  # "agent" (1 m plane) or "standing" (~1.5 m)
    # Per room: share of its observable surface (pipeline.coverage) some keyframe should see; a room below it
    # is rescanned with its skipped viewpoints restored (recorded in scan.json). The tour is never cut.
    coverage_target: float = 0.6
    sparse: bool = True  # also write the every-other-keyframe variant
    # How the operator walks (pipeline.scan_trajectory): every room (or traversable region) is entered.
    viewpoint_spacing_m: float = 1.5  # places the tour visits: every free cell of a room this close (geodesic)
    skip_probability: float = 0.3  # chance that a room's viewpoint other than its most open one is skipped
    far_radius_m: float = 2.0  # skips keep all but far_area_max_share of the traversable area
    far_area_max_share: float = 0.1  # within far_radius_m (geodesic) of some keyframe; checked on the result
    # Frame budget (0: none): fewer keyframes than min_keyframes replan with closer viewpoints; more than
    # max_keyframes skip more viewpoints inside rooms (never a room, never past the far-area bound).
    # acl-synthetic asks for 48-62, the paper's 58.0 / 54.45 keyframes per train / test scene.
    min_keyframes: int = 0
    max_keyframes: int = 0
    region_core_clearance_m: float = 0.45  # rooms of a map without a plan: open places split at narrows
    min_region_m2: float = 1.0  # smaller traversable regions join a neighbour
    clearance_m: float = 0.35  # preferred distance of the path from obstacles
    planning_resolution_m: float = 0.1  # grid of the shortest-path planner
    smoothing_m: float = 0.3  # Gaussian smoothing of the walked path (arc length)
    sweep_amplitude_deg: float = 35.0  # the gaze swings left and right of the walking direction
    sweep_period_m: float = 3.0  # one left-right swing per this much walking
    look_around_deg: float = 150.0  # extra turn made at every viewpoint
    height_jitter_m: float = 0.03  # slow vertical wobble of the camera
    pitch_jitter_deg: float = 5.0  # slow tilt up and down
    sample_step_m: float = 0.02  # spacing of the continuous trajectory before keyframing
    # How coverage is measured (pipeline.coverage).
    coverage_samples: int = 20000  # surface points sampled by area
    coverage_range_m: float = 5.0  # a depth sensor's useful range
    coverage_depth_tolerance_m: float = 0.03  # a point is seen when its depth matches the rendered depth


@dataclass
class RenderParams:
    """Cycles rendering of the basis stream (pinhole, OpenCV intrinsics)."""

    width: int = 640
    height: int = 480
    focal_px: float = 480.0
    # Measured (benchmarks/results/basis_render.json, 640x480, 2 cores): 2 spp + FAST prefilter 2.8 s per
    # frame, keeping 73% of the SIFT matches a 64-spp render repeats; 4 spp + ACCURATE ~7.5 s, 86%. What
    # matters, relocalisation accuracy, is the 64-spp reference's within noise (-1.6 points, 95% interval
    # [-8.8, +5.0]; benchmarks/results/basis_relocalisation.json).
    samples: int = 2
    adaptive_threshold: float = 0.05
    denoise: bool = True  # OpenImageDenoise with albedo and normal guides
    denoise_prefilter: str = "FAST"  # "FAST" or "ACCURATE" (prefilters the guides too: about +4 s per frame)
    max_depth_m: float = 10.0  # farther surfaces are written as invalid (0)
    seed: int = 0  # Cycles' sampling seed (same seed, same noise: renders are reproducible)


@dataclass
class QAParams:
    """Dataset QA of a posed stream with pycolmap (``aclkit.qa``): settings and pass thresholds.

    Pixels, centimetres and degrees; "fraction" values lie in [0, 1]. The
    thresholds are loose enough for real captured data (7-Scenes: KinectFusion
    poses of the depth camera, approximate colour intrinsics) and far from
    what a convention error gives (few triangulated points, rotations 180
    degrees off, centres that no similarity transform fits).
    """

    max_num_features: int = 4096  # SIFT keypoints per colour frame
    match_overlap: int = 5  # each frame is matched with this many following frames
    init_min_tri_angle_deg: float = 8.0  # mapper's initial pair (COLMAP's 16 is too strict for video)
    seed: int = 0  # pycolmap's RANSAC and mapper seed
    max_mean_reprojection_error_px: float = 2.0  # triangulation with the given poses
    min_triangulated_fraction: float = 0.15  # median over frames of triangulated / verified-matched keypoints
    min_frame_triangulated_fraction: float = 0.02  # a frame below this disagrees with its neighbours' poses
    max_depth_ratio_error: float = 0.25  # |median triangulated / measured depth - 1| (7-Scenes: 0.13, unregistered)
    min_registered_fraction: float = 0.9  # frames in the largest incremental-mapping model
    sim3_inlier_threshold_m: float = 0.1  # robust alignment of SfM camera centres to the given ones
    max_ate_cm: float = 10.0  # RMSE of camera centres after the similarity alignment
    max_frame_position_error_cm: float = 25.0  # any single frame's centre after alignment
    max_rotation_error_deg: float = 20.0  # any single frame's orientation after alignment
    max_rpe_translation_cm: float = 5.0  # mean over consecutive registered pairs
    max_rpe_rotation_deg: float = 5.0  # mean over consecutive registered pairs
    min_pair_inliers: int = 50  # verified matches between consecutive frames ("trackable")
    # SfM can vouch for poses only where it reconstructs the stream (matchable texture, overlap, and
    # min_registered_fraction registered). Plain walls and periodic patterns 60 degrees apart (what our
    # scenes are made of) defeat it; then the SfM checks are reported as warnings and the texture-free
    # depth check (aclkit.depth_consistency) decides.
    sfm_min_matched_keypoints: int = 30  # a frame with fewer verified-matched keypoints cannot be checked by SfM
    sfm_min_frames_fraction: float = 0.5  # SfM verdicts count when at least this fraction of frames can be checked
    depth_stride: int = 4  # every 4th pixel of each frame is projected into the others
    # Same surface when |projected - measured depth| <= max(tolerance_m, tolerance_rel * depth): loose enough
    # for Kinect depth noise and KinectFusion pose error (7-Scenes: agreement 0.92, see-through 0.02).
    depth_tolerance_m: float = 0.05
    depth_tolerance_rel: float = 0.03
    depth_max_pair_distance_m: float = 3.0  # pairs of frames with centres farther apart are not compared
    depth_min_projected: int = 200  # pairs with fewer co-visible points do not overlap
    # Medians over overlapping pairs. Right poses: see-through 0.000 (ours) / 0.020 (7-Scenes), same-surface
    # >= 0.92; a Blender camera, mirrored world or feet-for-metres: see-through >= 0.33, same-surface <= 0.08.
    max_depth_violation_median: float = 0.1
    min_depth_agreement_median: float = 0.5
    min_frame_depth_agreement: float = 0.5  # a frame must agree this well with at least one overlapping frame
    min_consecutive_overlap: float = 0.05  # consecutive keyframes re-observing less of each other are flagged
    # The tracking stream (aclkit.qa_tracking): where the scene has a mesh, pycolmap maps the keyframes together
    # with a rig of cameras rendered by the fast renderer at instants along the scan path, as a SLAM tracker
    # would have seen it between keyframes. Four 100-degree cameras see around an instant that faces a plain wall.
    tracking: bool = True  # False: the keyframe-only checks and the depth check, as for a stream without a mesh
    tracking_step_m: float = 0.15  # an instant at least every 15 cm ...
    # ... and every 15 degrees of the path through the keyframes. Coarser paths map faster but less surely:
    # at 20 cm / 20 deg mini-test-00's mapping misplaces a keyframe by 27 cm, at 30 cm / 30 deg a third of the path.
    tracking_step_deg: float = 15.0
    tracking_cameras: int = 4  # rig cameras per instant, 360 / tracking_cameras degrees apart about the vertical
    tracking_hfov_deg: float = 100.0  # horizontal field of view of each rig camera
    tracking_width: int = 320  # rig image size (pixels); 320 x 240 keeps the stage well under 2 min a scene
    tracking_height: int = 240
    tracking_max_num_features: int = 512  # SIFT keypoints per rig image (fewer points: faster bundle adjustment)
    tracking_overlap: int = 5  # each rig image is matched with its camera's next 5 instants
    # The mapper must reconstruct the path, or pycolmap cannot vouch: min_registered_fraction of the instants and
    # their centres within this of the path after a Sim3.
    max_tracking_ate_cm: float = 10.0
    # Keyframes registered by their own colour images; one filling its view with a plain wall is placed by no
    # image method (acl-synthetic test-00: 27 of 36 registered, mini-test-00: 15 of 32), and the depth check
    # judges it. Keyframe images that do not show the planned views (a render-stage error) register none.
    min_keyframes_registered_fraction: float = 0.25
    # |scale of the given poses / the path's metric scale - 1|: poses in other units (a Sim3 alone hides them).
    max_scale_error: float = 0.05


@dataclass
class SensorParams:
    """Optional sensor realism of the basis stream (pipeline.sensor_model); off by default."""

    enabled: bool = False
    noise_a_m: float = 0.0012  # axial depth noise sigma_z(z) = a + b (z - 0.4)^2, metres
    noise_b_per_m: float = 0.0019
    quantisation: float = 2.85e-3  # step of 1/z in 1/m: a 2.85 mm depth step at 1 m, growing as z^2
    min_range_m: float = 0.4
    max_range_m: float = 4.5
    edge_jump_ratio: float = 0.1  # jumps larger than this fraction of the depth lose their far side
    edge_width_px: int = 2
    grazing_deg: float = 78.0  # surfaces seen more obliquely than this return nothing
    dropout: float = 0.002  # fraction of random missing pixels
    drift_translation_per_m: float = 0.005  # std of centre drift added per metre travelled
    drift_rotation_deg_per_rad: float = 0.3  # std (deg) of rotation drift added per radian turned


@dataclass
class UncertaintyParams:
    """Scene-uncertainty maps and test starts (``policy.scene_uncertainty.stage``, the ``uncertainty`` stage).

    Metres, centimetres, degrees, counts. The paper's values: N_cd = 12 headings,
    lambda_cd = 5 cm / 5 deg, N_wd_r = 1000 frames, lambda_wd = 5 cm,
    N_wd_p = 16384 points, 100 test starts at least 1 m from every position with
    U_cd <= 0.5. Test starts are written for every scene (train scenes too: it costs milliseconds).
    """

    # U_cd is computed on a square lattice of traversable positions; the environment's cached mode snaps
    # poses to it. 0.25 m: about one node per 20 cm forward step, and the stage fits 10 min per scene.
    lattice_spacing_m: float = 0.25
    n_cd: int = 12  # headings per lattice node, 360 / n_cd degrees apart (12: the agent's 30-degree turn)
    lambda_cd_cm: float = 5.0  # a lattice frame is localised when hypothesis 0 is within both
    lambda_cd_deg: float = 5.0
    n_wd_r: int = 1000  # random traversable frames rendered for U_wd
    lambda_wd_m: float = 0.05  # routing test radius and pixel-to-point association radius
    n_wd_p: int = 16384  # points of the world-driven map
    wd_pixel_step: int = 8  # every 8th pixel (rows and columns) of a U_wd frame: the FAST_QUERY keypoint grid
    wd_candidate_factor: int = 2  # the scene-model points are subsampled to this x n_wd_p before aggregation
    test_starts: int = 100  # start poses per scene
    test_start_min_distance_m: float = 1.0  # from every position with U_cd <= test_start_max_uncertainty
    test_start_max_uncertainty: float = 0.5
    workers: int = 0  # processes (0: one per available core)
    cd_chunk_nodes: int = 8  # lattice nodes per work item (each is cached: an interrupted stage resumes)
    wd_chunk_frames: int = 50  # U_wd frames per work item
    seed_stream: int = 6  # the stage's random draws are seeded with (scene seed, seed_stream, part)


def validate_uncertainty(u: UncertaintyParams, where: Path | str) -> UncertaintyParams:
    """Range checks of the uncertainty-stage settings."""

    def need(ok: bool, key: str, msg: str) -> None:
        if not ok:
            raise FormatError(where, f"key 'uncertainty.{key}': {msg}")

    need(0.05 <= u.lattice_spacing_m <= 2.0, "lattice_spacing_m", "must lie in [0.05, 2] m")
    for key in ("n_cd", "n_wd_r", "n_wd_p", "wd_pixel_step", "wd_candidate_factor", "test_starts",
                "cd_chunk_nodes", "wd_chunk_frames"):
        need(getattr(u, key) >= 1, key, "must be >= 1")
    for key in ("lambda_cd_cm", "lambda_cd_deg", "lambda_wd_m"):
        need(getattr(u, key) > 0, key, "must be > 0")
    need(u.test_start_min_distance_m >= 0, "test_start_min_distance_m", "must be >= 0")
    need(0.0 <= u.test_start_max_uncertainty <= 1.0, "test_start_max_uncertainty", "must lie in [0, 1]")
    need(u.workers >= 0, "workers", "must be >= 0 (0: one per core)")
    need(u.seed_stream >= 0, "seed_stream", "must be >= 0")
    return u


@dataclass
class ShadeParams:
    """Lit vertex colours for the fast renderer (``pipeline.vertex_lighting``, the ``shade`` stage).

    Metres and counts. Measured on the mini and acl-synthetic scenes: the two
    exposure factors come out near 1 (direct 0.99-1.01, indirect 1.09-1.18)
    and the grey specular term near 0.03, i.e. the model is close to Cycles.
    """

    max_edge_m: float = 0.1  # lighting resolution: longer edges are split (plain walls are meshed at 0.5 m)
    light_samples: int = 4  # shadow rays per light and vertex: a light_samples^2 stratified grid
    penumbra_samples: int = 8  # a further penumbra_samples^2 where the first pass is neither all lit nor all dark
    indirect_spacing_m: float = 0.12  # indirect light is gathered at one point per voxel of this side per surface
    indirect_rays: int = 256  # cosine-distributed gather rays per such point (rounded to a square)
    bounces: int = 4  # diffuse interreflections (Cycles' default Diffuse bounces is 4)
    calibrate: bool = True  # fit the exposure to the scene's Cycles basis frames (else the physical model as is)
    calibration_stride_px: int = 3  # every n-th pixel of every n-th row of each basis frame
    calibration_max_pixels: int = 150_000  # at most this many pixels in one fit (drawn with the stage's seed)
    seed_stream: int = 11  # the stage's random draws are seeded with (scene seed, seed_stream)


def validate_shade(p: ShadeParams, where: Path | str) -> ShadeParams:
    """Range checks of the shade-stage settings."""

    def need(ok: bool, key: str, msg: str) -> None:
        if not ok:
            raise FormatError(where, f"key 'shade.{key}': {msg}")

    need(0.01 <= p.max_edge_m <= 2.0, "max_edge_m", "must lie in [0.01, 2] m")
    need(p.light_samples >= 1, "light_samples", "must be >= 1")
    need(p.penumbra_samples >= 0, "penumbra_samples", "must be >= 0")
    need(p.indirect_spacing_m >= 0.01, "indirect_spacing_m", "must be >= 0.01 m")
    need(p.indirect_rays >= 1, "indirect_rays", "must be >= 1")
    need(p.bounces >= 0, "bounces", "must be >= 0")
    need(p.calibration_stride_px >= 1, "calibration_stride_px", "must be >= 1")
    need(p.calibration_max_pixels >= 100, "calibration_max_pixels", "must be >= 100")
    need(p.seed_stream >= 0, "seed_stream", "must be >= 0")
    return p


# The splits of a dataset, in build order. "val" is for every choice tuned on data (thresholds, stop-rule
# settings, rewards, checkpoints); "test" is touched only for final numbers. A val scene is drawn like a test
# scene (the test split's area target), so what is tuned on val carries to test.
SPLITS = ("train", "val", "test")


@dataclass
class Splits:
    train: int = 1
    val: int = 0
    test: int = 1

    def count(self, split: str) -> int:
        """Scenes in ``split`` (one of ``SPLITS``)."""
        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
        return getattr(self, split)


@dataclass
class Recipe:
    """A named, seeded description of a whole dataset."""

    name: str
    description: str = ""
    seed: int = 0
    splits: Splits = field(default_factory=Splits)
    scene: SceneParams = field(default_factory=SceneParams)
    map: MapParams = field(default_factory=MapParams)
    scan: ScanParams = field(default_factory=ScanParams)
    render: RenderParams = field(default_factory=RenderParams)
    shade: ShadeParams = field(default_factory=ShadeParams)
    sensor: SensorParams = field(default_factory=SensorParams)
    qa: QAParams = field(default_factory=QAParams)
    uncertainty: UncertaintyParams = field(default_factory=UncertaintyParams)


@dataclass(frozen=True)
class SceneSpec:
    """One scene to build: its id, split and seed (derived from the recipe's seed)."""

    scene_id: str
    split: str
    index: int
    seed: int


# ------------------------------------------------------------------ loading


def _convert(value: Any, tp: Any, where: Path | str, key: str) -> Any:
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise FormatError(where, f"key '{key}': expected a mapping, got {type(value).__name__}")
        return from_dict(tp, value, where, prefix=f"{key}.")
    if origin in (Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None and len(args) < len(typing.get_args(tp)):
            return None
        if len(args) == 1:  # X | None: X's own error names the key (a nested dataclass' the nested key)
            return _convert(value, args[0], where, key)
        errors = []
        for arg in args:
            try:
                return _convert(value, arg, where, key)
            except FormatError as e:
                errors.append(e.problem)
        raise FormatError(where, f"key '{key}': {value!r} matches none of {tp}")
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise FormatError(where, f"key '{key}': expected a list, got {type(value).__name__}")
        (item_tp, *_) = typing.get_args(tp) or (Any,)
        items = [_convert(v, item_tp, where, f"{key}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, dict):
            raise FormatError(where, f"key '{key}': expected a mapping, got {type(value).__name__}")
        return dict(value)
    if tp is Any:
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise FormatError(where, f"key '{key}': expected a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise FormatError(where, f"key '{key}': expected an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise FormatError(where, f"key '{key}': expected true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise FormatError(where, f"key '{key}': expected a string, got {value!r}")
        return value
    if isinstance(tp, type) and issubclass(tp, enum.Enum):  # an option: one of the enum's values
        try:
            return tp(value)
        except ValueError:
            raise FormatError(where, f"key '{key}': expected one of {[m.value for m in tp]}, got {value!r}") from None
    raise TypeError(f"recipe field type {tp} is not supported")


def coerce_option(owner: Any, name: str, kind: type[enum.Enum]) -> None:
    """Store field ``name`` of the frozen dataclass ``owner`` as a member of the option enum ``kind`` (YAML, the
    command line and overrides give its value as a string); ValueError naming the class and field otherwise.
    For a dataclass' ``__post_init__``."""
    value = getattr(owner, name)
    try:
        object.__setattr__(owner, name, kind(value))
    except ValueError:
        raise ValueError(f"{type(owner).__name__}.{name} must be one of {[m.value for m in kind]}, "
                         f"got {value!r}") from None


def from_dict(cls: type, data: dict[str, Any], where: Path | str, prefix: str = "") -> Any:
    """Build dataclass ``cls`` from ``data``, rejecting unknown keys and wrong types."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise FormatError(where, f"unknown key(s) {[prefix + k for k in unknown]}; known: {sorted(names)}")
    kwargs = {k: _convert(v, hints[k], where, prefix + k) for k, v in data.items()}
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as e:  # a required field is missing, or a value out of its range
        if isinstance(e, FormatError):
            raise
        raise FormatError(where, f"{prefix or cls.__name__}: {e}") from e


def to_dict(obj: Any) -> dict[str, Any]:
    return dataclasses.asdict(obj)


def validate(recipe: Recipe, where: Path | str) -> Recipe:
    """Range checks that the types alone cannot express."""
    s, m, r = recipe.scene, recipe.map, recipe.render

    def need(ok: bool, key: str, msg: str) -> None:
        if not ok:
            raise FormatError(where, f"key '{key}': {msg}")

    need(recipe.name.replace("-", "").replace("_", "").isalnum(), "name", f"{recipe.name!r} must be alphanumeric with - or _")
    need(all(recipe.splits.count(sp) >= 0 for sp in SPLITS), "splits", "counts must be >= 0")
    need(sum(recipe.splits.count(sp) for sp in SPLITS) > 0, "splits", "a recipe needs at least one scene")
    need(1 <= s.rooms_min <= s.rooms_max <= 4, "scene.rooms_min", "need 1 <= rooms_min <= rooms_max <= 4")
    need(0 < s.area_min_m2 <= s.area_max_m2, "scene.area_min_m2", "need 0 < area_min_m2 <= area_max_m2")
    need(0 < s.wall_height_min <= s.wall_height_max, "scene.wall_height_min", "need 0 < min <= max")
    need(0.8 <= s.doorway_width_min <= s.doorway_width_max, "scene.doorway_width_min", "doorways are at least 0.8 m")
    for key in ("small_exit_probability", "window_probability", "textureless_wall_fraction", "repetition",
                "similar_rooms_probability", "clutter"):
        need(0.0 <= getattr(s, key) <= 1.0, f"scene.{key}", "must lie in [0, 1]")
    need(0.0 <= s.paint_variation <= 0.2, "scene.paint_variation", "must lie in [0, 0.2]")
    need(s.max_attempts >= 1, "scene.max_attempts", "must be >= 1")
    for key in ("area_mean_train_m2", "area_mean_test_m2"):
        need(s.area_min_m2 <= getattr(s, key) <= s.area_max_m2, f"scene.{key}", "must lie in [area_min_m2, area_max_m2]")
    need(s.area_concentration > 0, "scene.area_concentration", "must be > 0")
    need(s.min_room_area_m2 > 0, "scene.min_room_area_m2", "must be > 0")
    need(0.05 <= s.wall_thickness_m <= 0.5, "scene.wall_thickness_m", "must be 5-50 cm")
    need(1.9 <= s.doorway_height_m < s.wall_height_min, "scene.doorway_height_m", "must be >= 1.9 m and below the walls")
    need(s.doorway_width_max <= 2.0, "scene.doorway_width_max", "doorways are at most 2 m wide")
    need(0.0 <= s.extra_door_probability <= 1.0, "scene.extra_door_probability", "must lie in [0, 1]")
    need(s.furniture_clearance_m >= 0 and s.doorway_clearance_m >= 0, "scene.furniture_clearance_m", "must be >= 0")
    need(0.005 <= s.texture_spacing_m <= s.plain_spacing_m <= 2.0, "scene.texture_spacing_m",
         "need 0.005 <= texture_spacing_m <= plain_spacing_m <= 2")
    need(0.01 <= m.resolution_m <= 0.05, "map.resolution_m", "must be 1-5 cm")
    need(m.agent_radius_m >= 0 and m.body_height_m > 0, "map.agent_radius_m", "must be non-negative")
    need(0 <= m.step_height_m < m.body_height_m, "map.step_height_m", "must lie in [0, body_height_m)")
    need(m.floor_tolerance_m > 0, "map.floor_tolerance_m", "must be > 0")
    need(0 <= m.floor_fill_radius_m <= 2.0, "map.floor_fill_radius_m", "must lie in [0, 2] m")
    need(m.min_traversable_m2 >= 0 and m.min_room_free_m2 >= 0, "map.min_traversable_m2", "must be >= 0")
    need(recipe.scan.camera_height in ("agent", "standing"), "scan.camera_height", "must be 'agent' or 'standing'")
    c = recipe.scan
    need(0.0 < c.coverage_target <= 1.0, "scan.coverage_target", "must lie in (0, 1]")
    need(c.keyframe_translation_m > 0 and c.keyframe_rotation_deg > 0, "scan.keyframe_translation_m",
         "keyframe thresholds must be positive")
    need(c.viewpoint_spacing_m > 0 and c.planning_resolution_m > 0 and c.sample_step_m > 0,
         "scan.viewpoint_spacing_m", "spacings must be positive")
    need(c.clearance_m >= 0 and c.smoothing_m >= 0 and c.height_jitter_m >= 0, "scan.clearance_m",
         "must be non-negative")
    need(c.coverage_samples >= 100 and c.coverage_range_m > 0, "scan.coverage_samples", "need >= 100 samples")
    need(0.0 <= c.skip_probability < 1.0, "scan.skip_probability", "must lie in [0, 1)")
    need(c.far_radius_m > 0 and 0.0 < c.far_area_max_share <= 1.0, "scan.far_area_max_share",
         "far_radius_m must be positive and far_area_max_share in (0, 1]")
    need(c.min_keyframes >= 0 and c.max_keyframes >= 0 and (not c.max_keyframes or c.min_keyframes <= c.max_keyframes),
         "scan.max_keyframes", "must be >= 0 (0: no budget) and not below min_keyframes")
    need(c.region_core_clearance_m > 0 and c.min_region_m2 >= 0, "scan.region_core_clearance_m",
         "must be positive (min_region_m2 non-negative)")
    need(r.width > 0 and r.height > 0 and r.focal_px > 0, "render.width", "image size and focal length must be positive")
    need(r.samples >= 1, "render.samples", "must be >= 1")
    need(r.denoise_prefilter in ("FAST", "ACCURATE"), "render.denoise_prefilter", "must be FAST or ACCURATE")
    n = recipe.sensor
    need(0 <= n.min_range_m < n.max_range_m, "sensor.min_range_m", "need 0 <= min_range_m < max_range_m")
    need(0 <= n.dropout < 1 and 0 < n.grazing_deg <= 90, "sensor.dropout", "dropout in [0, 1), grazing in (0, 90]")
    need(min(n.noise_a_m, n.noise_b_per_m, n.quantisation, n.drift_translation_per_m,
             n.drift_rotation_deg_per_rad) >= 0, "sensor.noise_a_m", "noise and drift must be non-negative")
    validate_qa(recipe.qa, where)
    validate_uncertainty(recipe.uncertainty, where)
    return recipe


def validate_qa(q: QAParams, where: Path | str) -> QAParams:
    """Range checks of the QA settings (also used by ``aclkit qa`` without a recipe)."""

    def need(ok: bool, key: str, msg: str) -> None:
        if not ok:
            raise FormatError(where, f"key 'qa.{key}': {msg}")

    need(q.max_num_features >= 100, "max_num_features", "must be >= 100")
    need(q.match_overlap >= 1, "match_overlap", "must be >= 1")
    need(0.0 < q.init_min_tri_angle_deg < 90.0, "init_min_tri_angle_deg", "must lie in (0, 90) degrees")
    need(q.seed >= 0, "seed", "must be >= 0")
    need(q.max_mean_reprojection_error_px > 0, "max_mean_reprojection_error_px", "must be > 0")
    need(0.0 < q.max_depth_ratio_error < 1.0, "max_depth_ratio_error", "must lie in (0, 1)")
    for key in ("min_triangulated_fraction", "min_frame_triangulated_fraction", "min_registered_fraction"):
        need(0.0 <= getattr(q, key) <= 1.0, key, "must lie in [0, 1]")
    for key in ("sim3_inlier_threshold_m", "max_ate_cm", "max_frame_position_error_cm",
                "max_rpe_translation_cm"):
        need(getattr(q, key) > 0, key, "must be > 0")
    for key in ("max_rotation_error_deg", "max_rpe_rotation_deg"):
        need(0.0 < getattr(q, key) <= 180.0, key, "must lie in (0, 180] degrees")
    need(q.min_pair_inliers >= 0, "min_pair_inliers", "must be >= 0")
    need(q.sfm_min_matched_keypoints >= 0, "sfm_min_matched_keypoints", "must be >= 0")
    need(q.depth_stride >= 1, "depth_stride", "must be >= 1")
    for key in ("tracking_step_m", "tracking_step_deg", "max_tracking_ate_cm", "max_scale_error"):
        need(getattr(q, key) > 0, key, "must be > 0")
    need(1 <= q.tracking_cameras <= 12, "tracking_cameras", "must lie in [1, 12]")
    need(10.0 <= q.tracking_hfov_deg <= 150.0, "tracking_hfov_deg", "must lie in [10, 150] degrees (pinhole)")
    need(q.tracking_width >= 64 and q.tracking_height >= 48, "tracking_width", "rig images must be >= 64 x 48")
    need(q.tracking_max_num_features >= 100, "tracking_max_num_features", "must be >= 100")
    need(q.tracking_overlap >= 1, "tracking_overlap", "must be >= 1")
    need(0.0 <= q.min_keyframes_registered_fraction <= 1.0, "min_keyframes_registered_fraction", "must lie in [0, 1]")
    need(q.depth_min_projected >= 1, "depth_min_projected", "must be >= 1")
    for key in ("depth_tolerance_m", "depth_tolerance_rel", "depth_max_pair_distance_m"):
        need(getattr(q, key) > 0, key, "must be > 0")
    for key in ("sfm_min_frames_fraction", "max_depth_violation_median", "min_depth_agreement_median",
                "min_frame_depth_agreement",
                "min_consecutive_overlap"):
        need(0.0 <= getattr(q, key) <= 1.0, key, "must lie in [0, 1]")
    return q


def available_recipes() -> list[str]:
    return fileio.yaml_names(RECIPE_DIR)


def recipe_path(name_or_path: str | Path) -> Path:
    """A recipe name (``mini``) or a path to a YAML file."""
    return fileio.named_yaml(name_or_path, RECIPE_DIR, "recipe")


def load_recipe(name_or_path: str | Path) -> Recipe:
    path = recipe_path(name_or_path)
    data = fileio.read_yaml(path)
    if not isinstance(data, dict):
        raise FormatError(path, "a recipe must be a mapping")
    return validate(from_dict(Recipe, data, path), path)


# ---------------------------------------------------------------- scene list

# Seed stream of each split: a scene's seed is derived from the recipe's seed, its split's stream and its index.
SPLIT_STREAMS = {"train": 0, "test": 1, "val": 2}


def derive_seed(*parts: int) -> int:
    """A 31-bit seed determined by the integers ``parts`` (stable across platforms)."""
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(1, dtype=np.uint32)[0] >> 1)


def scene_specs(recipe: Recipe) -> list[SceneSpec]:
    """The recipe's scenes in a fixed order: train, val, test."""
    specs = []
    for split in SPLITS:
        for i in range(recipe.splits.count(split)):
            specs.append(SceneSpec(f"{recipe.name}-{split}-{i:02d}", split, i,
                                   derive_seed(recipe.seed, SPLIT_STREAMS[split], i)))
    return specs
