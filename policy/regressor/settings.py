"""Every setting of the scene-coordinate regressor, with its default, in one place.

Typed, frozen dataclasses; options with a fixed set of values are ``enum.StrEnum``
(YAML gives strings: they are converted and checked in ``__post_init__``, so a
typo is an error naming the field, never a silent default). ``from_mapping``
builds any of them from a YAML mapping and rejects unknown keys, naming the
file and the key.

Units: metres, pixels, seconds; learning rates per Adam step.
"""

from __future__ import annotations

import dataclasses
import enum
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from aclkit.fileio import FormatError
from aclkit.recipe import coerce_option
from policy.relocaliser.ransac import RansacConfig


class InputMode(enum.StrEnum):
    """What the encoder sees of a frame."""

    GRAY = "gray"  # luminance (ACE's choice: robust to colour changes)
    RGB = "rgb"  # the three channels


class RobustLoss(enum.StrEnum):
    """The per-pixel loss on the Euclidean distance d (metres) between predicted and true scene coordinate."""

    SOFT_CLAMP = "soft-clamp"  # d below tau, sqrt(tau * d) above: outliers pull with a vanishing gradient
    EUCLIDEAN = "euclidean"  # plain d (an L2 norm, not squared)


def _need(ok: bool, owner: object, name: str, what: str) -> None:
    if not ok:
        raise ValueError(f"{type(owner).__name__}.{name}: {what}, got {getattr(owner, name)!r}")


# ------------------------------------------------------------------ network


@dataclass(frozen=True)
class EncoderConfig:
    """The scene-agnostic convolutional encoder: frame -> (feature_dim, H/8, W/8) features.

    widths: channels of the four 3x3 convolutions; the 2nd to 4th halve the resolution (stride 8).
    res_blocks: residual 3x3 convolutions at stride 8 (each widens the receptive field by 16 pixels).
    neck: channels of the 1x1 convolution between them and the output.
    feature_dim: channels of the final 1x1 convolution (the features the head reads).
    image_height: frames are resized to this height (aspect kept) before encoding; every
        encoder is trained for, and must be used at, its own height.
    """

    input_mode: InputMode = InputMode.GRAY
    widths: tuple[int, ...] = (16, 32, 64, 128)
    res_blocks: int = 3
    neck: int = 256
    feature_dim: int = 512
    image_height: int = 240

    def __post_init__(self) -> None:
        coerce_option(self, "input_mode", InputMode)
        object.__setattr__(self, "widths", tuple(int(w) for w in self.widths))
        _need(len(self.widths) == 4 and min(self.widths) >= 1, self, "widths", "need four positive widths")
        _need(self.res_blocks >= 0, self, "res_blocks", "must be >= 0")
        _need(self.neck >= 1 and self.feature_dim >= 1, self, "feature_dim", "neck and feature_dim must be >= 1")
        _need(self.image_height >= 16 and self.image_height % 8 == 0, self, "image_height",
              "must be a multiple of 8, at least 16")

    @property
    def in_channels(self) -> int:
        return 1 if self.input_mode == InputMode.GRAY else 3

    @property
    def receptive_field(self) -> int:
        """Side in pixels (at the working height) of the input window one output cell sees."""
        return 17 + 16 * self.res_blocks


@dataclass(frozen=True)
class HeadConfig:
    """The per-scene head: 1x1 convolutions feature_dim -> hidden... -> 3 (ReLU between), plus the scene's centre."""

    hidden: tuple[int, ...] = (256, 256)

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        _need(len(self.hidden) >= 1 and min(self.hidden) >= 1, self, "hidden", "need at least one positive width")


@dataclass(frozen=True)
class LossConfig:
    """The robust 3-D loss and its threshold schedule: tau falls linearly from tau_start to tau_end (metres)."""

    kind: RobustLoss = RobustLoss.SOFT_CLAMP
    tau_start_m: float = 1.0
    tau_end_m: float = 0.1

    def __post_init__(self) -> None:
        coerce_option(self, "kind", RobustLoss)
        _need(0 < self.tau_end_m <= self.tau_start_m, self, "tau_end_m", "need 0 < tau_end_m <= tau_start_m")

    def tau(self, progress: float) -> float:
        """The threshold at ``progress`` in [0, 1] of the run."""
        p = min(1.0, max(0.0, progress))
        return self.tau_start_m + (self.tau_end_m - self.tau_start_m) * p


@dataclass(frozen=True)
class AugmentConfig:
    """Augmentation of training frames (encoder pretraining, and the head-fitting passes after the first)."""

    scale_min: float = 0.8  # the frame is resized by a factor in [scale_min, scale_max] of the working height
    scale_max: float = 1.25
    brightness: float = 0.2  # intensities (in [0, 1]) multiplied by a factor in [1 - b, 1 + b] ...
    gamma: float = 0.3  # ... and raised to a power in [1 - gamma, 1 + gamma]
    noise_std: float = 0.02  # Gaussian noise added to the normalised image

    def __post_init__(self) -> None:
        _need(0 < self.scale_min <= self.scale_max, self, "scale_min", "need 0 < scale_min <= scale_max")
        _need(0 <= self.brightness < 1, self, "brightness", "must lie in [0, 1)")
        _need(0 <= self.gamma < 1, self, "gamma", "must lie in [0, 1)")
        _need(self.noise_std >= 0, self, "noise_std", "must be >= 0")


# ------------------------------------------------------------------ encoder pretraining


@dataclass(frozen=True)
class PretrainData:
    """Which scenes' basis streams the encoder is pretrained on.

    dataset: a dataset folder (``splits.yaml``, ``scenes/``), relative to the repository root or absolute.
    split: its split whose scenes are used, in their order.
    max_scenes: use at most this many (0: all) of the scenes whose basis stream is completely rendered; a
        scene still being built (its hidden partial folder) counts once its render stage has finished.
    """

    dataset: str = "data/acl-synthetic"
    split: str = "train"
    max_scenes: int = 0

    def __post_init__(self) -> None:
        _need(self.max_scenes >= 0, self, "max_scenes", "must be >= 0 (0: all)")


@dataclass(frozen=True)
class PretrainConfig:
    """Encoder pretraining: a shared encoder and one head per scene, trained together on random crops.

    name: the run's name; the exported encoder is ``policy/artifacts/regressor-encoder-<name>.pt``.
    steps, batch_size: Adam steps; crops per step (drawn from all scenes' frames, uniformly).
    crop_width, crop_height: crop size in pixels at the working height (multiples of 8).
    lr, lr_end: Adam learning rate, decayed linearly to lr_end.
    checkpoint_every: steps between resumable checkpoints (and curve rows).
    threads: torch CPU threads (this machine has 2 shared cores).
    """

    name: str = "acl3"
    data: PretrainData = field(default_factory=PretrainData)
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    head: HeadConfig = field(default_factory=HeadConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    steps: int = 6000
    batch_size: int = 8
    crop_width: int = 192
    crop_height: int = 144
    lr: float = 1e-3
    lr_end: float = 1e-4
    checkpoint_every: int = 100
    threads: int = 2
    seed: int = 0

    def __post_init__(self) -> None:
        _need(self.name.replace("-", "").replace("_", "").isalnum(), self, "name", "letters, digits, - and _ only")
        _need(self.steps >= 1 and self.batch_size >= 1, self, "steps", "steps and batch_size must be >= 1")
        _need(self.crop_width % 8 == 0 and self.crop_height % 8 == 0 and min(self.crop_width, self.crop_height) >= 16,
              self, "crop_width", "crop sides must be multiples of 8, at least 16")
        _need(0 < self.lr_end <= self.lr, self, "lr_end", "need 0 < lr_end <= lr")
        _need(self.checkpoint_every >= 1 and self.threads >= 1, self, "checkpoint_every",
              "checkpoint_every and threads must be >= 1")


# ------------------------------------------------------------------ head fitting


@dataclass(frozen=True)
class HeadFitConfig:
    """Fitting one scene's head on its posed RGB-D frames (ACE's recipe: a buffer of encoder features, then
    many small steps on random samples of it).

    buffer_size: at most this many (feature, scene coordinate) pairs, drawn uniformly from the valid cells of
        every frame and augmentation pass; stored as float16 features.
    passes: how often each frame is encoded (the first at the working height, the others augmented).
    steps, batch_size: Adam steps on random buffer samples.
    """

    head: HeadConfig = field(default_factory=HeadConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    buffer_size: int = 400_000
    passes: int = 2
    steps: int = 2000
    batch_size: int = 4096
    lr: float = 3e-3
    lr_end: float = 1e-4
    threads: int = 2
    seed: int = 0

    def __post_init__(self) -> None:
        _need(self.buffer_size >= 1 and self.passes >= 1, self, "buffer_size", "buffer_size and passes must be >= 1")
        _need(self.steps >= 1 and self.batch_size >= 1, self, "steps", "steps and batch_size must be >= 1")
        _need(0 < self.lr_end <= self.lr, self, "lr_end", "need 0 < lr_end <= lr")
        _need(self.threads >= 1, self, "threads", "must be >= 1")

    def key(self, encoder_sha256: str) -> str:
        """12 hex digits naming these settings together with the encoder they fit on (the cache file's name)."""
        text = json.dumps({"fit": plain(self), "encoder": encoder_sha256}, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:12]


# ------------------------------------------------------------------ localisation


def _regressor_ransac() -> RansacConfig:
    # One mode per cell; colour is not checked (the mode's "colour" is the query pixel's own); batches of 256
    # because a 320x240 working frame has at most 1200 cells.
    return RansacConfig(check_colour=False, batch_size=256, first_cull=64, max_hypotheses=512,
                        max_generation_attempts=2000)


@dataclass(frozen=True)
class LocaliserConfig:
    """From per-cell scene coordinates to ranked poses with ``policy.relocaliser.ransac.preemptive_ransac``.

    mode_sigma_m: each cell's prediction is one isotropic Gaussian mode of this standard deviation (the
        energy and the refinement's Mahalanobis distances).
    max_depth_m: cells with deeper (or invalid, 0) depth are not used.
    threads: torch threads for the encoder and head at query time.
    """

    mode_sigma_m: float = 0.05
    max_depth_m: float = 10.0
    threads: int = 2
    ransac: RansacConfig = field(default_factory=_regressor_ransac)

    def __post_init__(self) -> None:
        _need(self.mode_sigma_m > 0 and self.max_depth_m > 0, self, "mode_sigma_m",
              "mode_sigma_m and max_depth_m must be positive")
        _need(self.threads >= 1, self, "threads", "must be >= 1")


# ------------------------------------------------------------------ strict loading


def plain(obj: Any) -> Any:
    """A dataclass as JSON/YAML-able nested dicts and lists (enums as their strings)."""
    if dataclasses.is_dataclass(obj):
        return {f.name: plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [plain(v) for v in obj]
    if isinstance(obj, enum.Enum):
        return obj.value
    return obj


def from_mapping(cls: type, data: Any, where: Path | str, prefix: str = "") -> Any:
    """Build dataclass ``cls`` from a mapping (``aclkit.recipe.from_dict``: unknown keys, wrong types and
    out-of-range values are a FormatError naming ``where`` and the key)."""
    from aclkit.recipe import from_dict

    if not isinstance(data, dict):
        raise FormatError(where, f"{prefix or cls.__name__}: expected a mapping, got {type(data).__name__}")
    return from_dict(cls, data, where, prefix)
