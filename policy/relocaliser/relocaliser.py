"""The passive relocaliser: a pretrained forest adapted on the fly to one scene.

Usage::

    reloc = Relocaliser(load_default_forest())
    reloc.adapt(basis_frames, intr, rng)          # incremental: call again to add frames
    hyps = reloc.localise(color, depth, intr, rng)  # [] = no estimate
    pose = hyps[0].world_from_cam if hyps else NO_ESTIMATE
    reloc.save(path); reloc = Relocaliser.load(path)

Frames: ``aclkit.scene_format.Frame`` (colour (H, W, 3) uint8, depth (H, W)
float32 metres with 0 invalid, ``world_from_cam`` (4, 4) OpenCV axes).
"""

from __future__ import annotations

import contextlib
import json
import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator

import numba
import numpy as np

from aclkit import fileio
from aclkit.conventions import Intrinsics, PoseError, check_rigid, transform_points
from aclkit.fileio import FormatError
from aclkit.scene_format import Frame
from policy.relocaliser.features import grid_keypoints
from policy.relocaliser.forest import Forest
from policy.relocaliser.leaves import ModeConfig, Modes, Reservoirs, pixel_modes, update_modes
from policy.relocaliser.ransac import Hypothesis, RansacConfig, preemptive_ransac

log = logging.getLogger("aclkit.policy.relocaliser")

MODEL_FORMAT = "aclkit-adapted-relocaliser"
MODEL_FORMAT_VERSION = 1


@dataclass(frozen=True)
class RelocaliserConfig:
    """Everything but the split functions; defaults are the reference's.

    keypoint_step: grid stride in pixels for adaptation (and queries, unless
        query_keypoint_step is set).
    query_keypoint_step: a coarser query grid trades accuracy for speed
        (None: the original's, same as keypoint_step).
    reservoir_capacity: examples kept per leaf.
    max_modes_per_pixel: modes a query pixel collects over all trees (the
        original's per-pixel prediction holds at most 10).
    num_threads: numba threads for adaptation and queries (None: numba's
        default, all cores). Use 1 when other processes share the cores (e.g.
        parallel environment workers, or a renderer): a query runs ~25 short
        parallel kernels, and each waits for its slowest, possibly
        descheduled, thread.
    """

    keypoint_step: int = 4
    query_keypoint_step: int | None = None
    reservoir_capacity: int = 1024
    max_modes_per_pixel: int = 10
    num_threads: int | None = None
    modes: ModeConfig = field(default_factory=ModeConfig)
    ransac: RansacConfig = field(default_factory=RansacConfig)

    def __post_init__(self) -> None:
        if self.keypoint_step < 1 or self.reservoir_capacity < 1 or self.max_modes_per_pixel < 1:
            raise ValueError("RelocaliserConfig: keypoint_step, reservoir_capacity and max_modes_per_pixel must be >= 1")
        if self.num_threads is not None and self.num_threads < 1:
            raise ValueError("RelocaliserConfig: num_threads must be >= 1 (or None)")
        if self.query_keypoint_step is not None and self.query_keypoint_step < 1:
            raise ValueError("RelocaliserConfig: query_keypoint_step must be >= 1 (or None)")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "RelocaliserConfig":
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"RelocaliserConfig: unknown field(s) {unknown}")
        data = dict(data)
        for key, sub in (("modes", ModeConfig), ("ransac", RansacConfig)):
            if key in data and isinstance(data[key], dict):
                bad = sorted(set(data[key]) - set(sub.__dataclass_fields__))
                if bad:
                    raise ValueError(f"RelocaliserConfig.{key}: unknown field(s) {bad}")
                data[key] = sub(**data[key])
        return cls(**data)


# A faster query setting, measured against the defaults in benchmarks/bench_relocaliser.py:
# a stride-8 query grid (4800 keypoints at 640x480), 256 instead of 1024 hypotheses, and at most 1000
# instead of 6000 sampling attempts per hypothesis. The cap matters in hard frames, where most draws
# fail the checks and a query spent most of its time in draws that end without a hypothesis: on 360
# acl-synthetic lattice frames it cut the query's CPU time 2.2x with no loss (53.1 % within 5 cm / 5 deg
# against 51.7 %, 21 verdicts changed; benchmarks/results/lattice_frame.json).
FAST_QUERY = RelocaliserConfig(query_keypoint_step=8,
                               ransac=RansacConfig(max_hypotheses=256, max_generation_attempts=1000))


@contextlib.contextmanager
def numba_threads(n: int | None) -> Iterator[None]:
    """Run the enclosed numba kernels on ``n`` threads (None: leave numba's setting); thread-local."""
    if n is None:
        yield
        return
    old = numba.get_num_threads()
    numba.set_num_threads(min(n, numba.config.NUMBA_NUM_THREADS))
    try:
        yield
    finally:
        numba.set_num_threads(old)


class Relocaliser:
    """Forest relocaliser with on-the-fly leaf adaptation and preemptive RANSAC."""

    def __init__(self, forest: Forest, config: RelocaliserConfig | None = None):
        self.forest = forest
        self.config = config or RelocaliserConfig()
        self.reservoirs = Reservoirs(forest.n_leaves, self.config.reservoir_capacity)
        self.modes = Modes.empty(forest.n_leaves)
        self.frames_adapted = 0
        self.frames_skipped = 0

    # ------------------------------------------------------------- adaptation

    def add_frame(self, frame: Frame, intr: Intrinsics, rng: np.random.Generator) -> bool:
        """Offer one posed frame's keypoints to the leaf reservoirs; False if the frame was skipped.

        A frame is skipped (and counted in ``frames_skipped``) when its pose
        holds NaN/inf (a "no pose" frame) or it has no valid depth. A finite
        pose that is not rigid is an error (ValueError). Modes are not updated
        here: call ``update`` (``adapt`` does).
        """
        pose = np.asarray(frame.world_from_cam, dtype=np.float64)
        if pose.shape != (4, 4):
            raise ValueError(f"{frame.name}: pose must be 4x4, got {pose.shape}")
        if not np.all(np.isfinite(pose)):
            log.warning("%s: pose is not finite; frame skipped", frame.name)
            self.frames_skipped += 1
            return False
        try:
            check_rigid(pose, f"{frame.name} pose")
        except PoseError as e:
            raise ValueError(str(e)) from e
        kp = grid_keypoints(frame.color, frame.depth, intr, self.config.keypoint_step)
        if len(kp) == 0:
            log.warning("%s: no valid depth; frame skipped", frame.name)
            self.frames_skipped += 1
            return False
        leaves = self.forest.route(frame.color, frame.depth, kp)  # (N, T)
        world = transform_points(pose, kp.cam.astype(np.float64)).astype(np.float32)
        t = leaves.shape[1]
        # Tree-major order: each tree's leaves receive the frame's examples in raster order.
        self.reservoirs.add(leaves.T.ravel(), np.tile(world, (t, 1)), np.tile(kp.colour, (t, 1)), rng)
        self.frames_adapted += 1
        return True

    def update(self) -> None:
        """Recluster the leaves whose reservoirs changed since the last update."""
        self.modes = update_modes(self.modes, self.reservoirs, self.config.modes)

    def adapt(self, frames: Iterable[Frame], intr: Intrinsics, rng: np.random.Generator) -> int:
        """Add posed frames (incremental: earlier frames stay) and update the modes; returns frames used."""
        with numba_threads(self.config.num_threads):
            used = sum(self.add_frame(f, intr, rng) for f in frames)
            self.update()
        return used

    # ----------------------------------------------------------------- query

    def with_query_settings(self, config: RelocaliserConfig) -> "Relocaliser":
        """A view sharing this model's adapted leaves but querying with ``config``'s query settings.

        Only the query side may differ (query_keypoint_step, max_modes_per_pixel, num_threads, ransac); the
        adaptation settings must match, since the leaves were filled with them.
        """
        if (config.keypoint_step, config.reservoir_capacity, config.modes) != (
                self.config.keypoint_step, self.config.reservoir_capacity, self.config.modes):
            raise ValueError("with_query_settings: adaptation settings differ from the adapted model's")
        view = object.__new__(Relocaliser)
        view.__dict__.update(self.__dict__)
        view.config = config
        return view

    def localise(self, color: np.ndarray, depth: np.ndarray, intr: Intrinsics,
                 rng: np.random.Generator) -> list[Hypothesis]:
        """Up to 4 ranked hypotheses for one RGB-D frame, best first; [] = no estimate.

        No estimate when the frame has no more usable keypoints (valid depth
        and at least one mode) than one RANSAC batch, or no hypothesis passes
        the rejection tests.
        """
        with numba_threads(self.config.num_threads):
            return self._localise(color, depth, intr, rng)

    def _localise(self, color: np.ndarray, depth: np.ndarray, intr: Intrinsics,
                  rng: np.random.Generator) -> list[Hypothesis]:
        if np.any(self.reservoirs.dirty):
            self.update()
        step = self.config.query_keypoint_step or self.config.keypoint_step
        kp = grid_keypoints(color, depth, intr, step)
        if len(kp) <= self.config.ransac.batch_size:
            return []
        leaves = self.forest.route(color, depth, kp)
        pm, pn = pixel_modes(leaves, self.modes, self.config.max_modes_per_pixel)
        usable = pn > 0
        return preemptive_ransac(kp.cam[usable], kp.colour[usable], pm[usable], pn[usable], self.modes,
                                 self.config.ransac, rng)

    # ------------------------------------------------------------- statistics

    def stats(self) -> dict[str, Any]:
        fill = self.reservoirs.fill
        per_leaf = self.modes.per_leaf()
        return {"leaves": int(self.forest.n_leaves), "leaves_with_examples": int((fill > 0).sum()),
                "examples_stored": int(fill.sum()), "examples_offered": int(self.reservoirs.seen.sum()),
                "modes": int(per_leaf.sum()), "leaves_with_modes": int((per_leaf > 0).sum()),
                "frames_adapted": self.frames_adapted, "frames_skipped": self.frames_skipped,
                "reservoir_bytes_used": self.reservoirs.nbytes_used()}

    # ------------------------------------------------------------ persistence

    def save(self, path: Path | str) -> None:
        """Write the adapted model (forest, settings, filled reservoir slots, modes) as one ``.npz``."""
        if np.any(self.reservoirs.dirty):
            self.update()
        res = self.reservoirs
        fill = res.fill
        used = np.nonzero(fill)[0]
        slot_mask = np.arange(res.capacity)[None, :] < fill[used, None]
        meta = {"format": MODEL_FORMAT, "version": MODEL_FORMAT_VERSION, "config": self.config.to_dict(),
                "frames_adapted": self.frames_adapted, "frames_skipped": self.frames_skipped}
        arrays = {f"forest_{k}": v for k, v in self.forest.to_arrays().items()}
        arrays.update(
            meta=np.array(json.dumps(meta)), res_seen=res.seen, res_leaves=used.astype(np.int64),
            res_positions=res.positions[used][slot_mask], res_colours=res.colours[used][slot_mask],
            mode_start=self.modes.start, mode_mean=self.modes.mean, mode_inv_cov=self.modes.inv_cov,
            mode_log_norm=self.modes.log_norm, mode_colour=self.modes.colour, mode_count=self.modes.count)
        fileio.write_npz(path, arrays)

    @classmethod
    def load(cls, path: Path | str) -> "Relocaliser":
        """Read a model written by ``save``; FormatError on a wrong or damaged file."""
        with fileio.read_npz(path, "adapted relocaliser model") as z:
            meta = fileio.npz_meta(z, path, MODEL_FORMAT, (MODEL_FORMAT_VERSION,), "an adapted relocaliser model")
            forest = Forest.from_arrays({k[len("forest_"):]: z[k] for k in z.files if k.startswith("forest_")},
                                        path)
            reloc = cls(forest, RelocaliserConfig.from_dict(meta["config"]))
            res = reloc.reservoirs
            seen = z["res_seen"]
            if seen.shape != res.seen.shape:
                raise FormatError(path, "reservoir count does not match the forest's leaves")
            res.seen[:] = seen
            fill = res.fill
            used = z["res_leaves"]
            slot_mask = np.arange(res.capacity)[None, :] < fill[used, None]
            leaf_idx = np.broadcast_to(used[:, None], slot_mask.shape)[slot_mask]
            slot_idx = np.broadcast_to(np.arange(res.capacity)[None, :], slot_mask.shape)[slot_mask]
            res.positions[leaf_idx, slot_idx] = z["res_positions"]
            res.colours[leaf_idx, slot_idx] = z["res_colours"]
            reloc.modes = Modes(z["mode_start"].astype(np.int64), z["mode_mean"], z["mode_inv_cov"],
                                z["mode_log_norm"], z["mode_colour"], z["mode_count"])
            if reloc.modes.n_leaves != forest.n_leaves:
                raise FormatError(path, "mode table does not match the forest's leaves")
            reloc.frames_adapted = int(meta.get("frames_adapted", 0))
            reloc.frames_skipped = int(meta.get("frames_skipped", 0))
        return reloc
