"""From an RGB-D frame to the encoder's input and to the scene coordinates of its output cells.

The encoder sees the frame resized to a *working size* (the encoder's
``image_height`` rows, the width a multiple of 8 keeping the aspect); its
output cell (i, j) stands for the working-image pixel (8 i + 4, 8 j + 4),
whose centre maps back to the original pixel

    v = floor((8 i + 4.5) * H / h_work),   u = floor((8 j + 4.5) * W / w_work)

(``cell_grid``; with a crop offset for training crops). That original pixel's
depth and ray (``aclkit.conventions.Intrinsics.pixel_rays``, the project's
back-projection) give the cell's camera point; its pose gives the training
target, the world point (``transform_points``). Depth 0 (or non-finite, or
beyond ``max_depth_m``) marks a cell invalid. The same mapping serves
training and localisation, so a cell's prediction and its camera point
always belong to the same pixel.

Arrays: colour (H, W, 3) uint8; depth (H, W) float32 metres; poses (4, 4)
``world_from_cam``; camera and world points float64 metres.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from aclkit.conventions import Intrinsics, transform_points
from policy.regressor.network import STRIDE
from policy.regressor.settings import AugmentConfig, InputMode

_LUMA = torch.tensor([0.299, 0.587, 0.114])


def working_size(width: int, height: int, image_height: int, scale: float = 1.0) -> tuple[int, int]:
    """(width, height) in pixels of a width x height frame resized to ``image_height * scale`` rows,
    both sides rounded to multiples of 8 (at least 8)."""
    rows = image_height * scale
    w = max(STRIDE, int(round(width * rows / height / STRIDE)) * STRIDE)
    h = max(STRIDE, int(round(rows / STRIDE)) * STRIDE)
    return w, h


@dataclass(frozen=True)
class CellGrid:
    """The original pixel of every output cell: rows v and columns u, (h, w) int64 each."""

    v: np.ndarray
    u: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        return self.v.shape


def cell_grid(width: int, height: int, work: tuple[int, int], offset: tuple[int, int] = (0, 0),
              cells: tuple[int, int] | None = None) -> CellGrid:
    """Cells of a ``work`` = (w, h) resize of a width x height frame; ``offset`` (x, y) and ``cells``
    (cols, rows) select a crop of the resized image (default: all of it)."""
    ww, wh = work
    cols, rows = cells if cells is not None else (ww // STRIDE, wh // STRIDE)
    ox, oy = offset
    js = ox + STRIDE * np.arange(cols) + STRIDE // 2 + 0.5
    is_ = oy + STRIDE * np.arange(rows) + STRIDE // 2 + 0.5
    u = np.minimum(np.floor(js * width / ww).astype(np.int64), width - 1)
    v = np.minimum(np.floor(is_ * height / wh).astype(np.int64), height - 1)
    vv, uu = np.meshgrid(v, u, indexing="ij")
    return CellGrid(vv, uu)


@functools.lru_cache(maxsize=16)
def _rays(intr: Intrinsics) -> np.ndarray:
    return intr.pixel_rays()


def cell_camera_points(depth: np.ndarray, intr: Intrinsics, grid: CellGrid,
                       max_depth_m: float = np.inf) -> tuple[np.ndarray, np.ndarray]:
    """(h, w, 3) camera points (metres) of the cells and their (h, w) validity (depth > 0, finite, not beyond
    ``max_depth_m``)."""
    if depth.shape != (intr.height, intr.width):
        raise ValueError(f"depth shape {depth.shape} does not match the intrinsics' {intr.height}x{intr.width}")
    d = depth[grid.v, grid.u].astype(np.float64)
    valid = np.isfinite(d) & (d > 0) & (d <= max_depth_m)
    d = np.where(valid, d, 0.0)
    return _rays(intr)[grid.v, grid.u] * d[..., None], valid


def cell_world_points(depth: np.ndarray, world_from_cam: np.ndarray, intr: Intrinsics, grid: CellGrid,
                      max_depth_m: float = np.inf) -> tuple[np.ndarray, np.ndarray]:
    """(h, w, 3) world points (the training targets, metres) and their (h, w) validity."""
    cam, valid = cell_camera_points(depth, intr, grid, max_depth_m)
    return transform_points(np.asarray(world_from_cam, np.float64), cam.reshape(-1, 3)).reshape(cam.shape), valid


INPUT_MEAN = 0.4  # intensities in [0, 1] are normalised as (x - INPUT_MEAN) / INPUT_STD (fixed, as ACE does)
INPUT_STD = 0.25


def encoder_input(color: np.ndarray, mode: InputMode, work: tuple[int, int],
                  crop: tuple[int, int, int, int] | None = None, augment: AugmentConfig | None = None,
                  rng: np.random.Generator | None = None) -> torch.Tensor:
    """(C, h, w) float32: the colour frame resized to ``work`` = (w, h) (antialiased bilinear), optionally
    cropped to ``crop`` = (x, y, w, h), with ``augment``'s brightness, gamma and noise drawn from ``rng``,
    normalised by the fixed INPUT_MEAN and INPUT_STD."""
    if color.ndim != 3 or color.shape[2] != 3 or color.dtype != np.uint8:
        raise ValueError(f"colour must be (H, W, 3) uint8, got {color.shape} {color.dtype}")
    x = torch.from_numpy(np.array(color, copy=True)).permute(2, 0, 1).float().div_(255.0)
    if mode == InputMode.GRAY:
        x = (x * _LUMA.view(3, 1, 1)).sum(0, keepdim=True)
    ww, wh = work
    if (wh, ww) != tuple(x.shape[1:]):
        x = F.interpolate(x[None], size=(wh, ww), mode="bilinear", antialias=True, align_corners=False)[0]
    if crop is not None:
        cx, cy, cw, ch = crop
        x = x[:, cy:cy + ch, cx:cx + cw]
    if augment is not None:
        if rng is None:
            raise ValueError("encoder_input: augmentation needs a generator")
        b = float(rng.uniform(1 - augment.brightness, 1 + augment.brightness))
        g = float(rng.uniform(1 - augment.gamma, 1 + augment.gamma))
        x = (x * b).clamp(0, 1).pow(g)
    x = (x - INPUT_MEAN) / INPUT_STD
    if augment is not None and augment.noise_std > 0:
        gen = torch.Generator().manual_seed(int(rng.integers(2**62)))
        x = x + augment.noise_std * torch.randn(x.shape, generator=gen)
    return x.contiguous()
