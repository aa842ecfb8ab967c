"""RGB-D frames to coloured point clouds in the camera frame, on a regular pixel stride (ICP's inputs)."""

from __future__ import annotations


import numba as nb
import numpy as np

from aclkit.conventions import Intrinsics

# Depths and camera-frame coordinates beyond this are treated as invalid: they
# cannot be indoor geometry, and the hashed grids pack cell indices in 21 bits.
MAX_RANGE_M = 1000.0


def _offset(stride: int) -> int:
    return stride // 2  # the sample nearest the centre of each stride x stride block


def strided_intrinsics(intr: Intrinsics, stride: int) -> Intrinsics:
    """Intrinsics of the image ``img[o::stride, o::stride]`` (o = stride // 2): the same rays.

    A full-image pixel u = stride * u' + o has its centre at stride * u' + o + 0.5;
    the strided image's pixel u' has its centre at u' + 0.5, so its principal
    point is (c - o - 0.5) / stride + 0.5.
    """
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    if stride == 1:
        return intr
    o = _offset(stride)
    return Intrinsics(len(range(o, intr.width, stride)), len(range(o, intr.height, stride)),
                      intr.fx / stride, intr.fy / stride,
                      (intr.cx - o - 0.5) / stride + 0.5, (intr.cy - o - 0.5) / stride + 0.5)


def subsample(image: np.ndarray, stride: int) -> np.ndarray:
    """The pixels of ``image`` (H, W[, C]) that ``strided_intrinsics(intr, stride)`` describes."""
    if stride == 1:
        return image
    o = _offset(stride)
    return image[o::stride, o::stride]


@nb.njit(cache=True)
def _backproject(color, depth, stride, offset, fx, fy, cx, cy, max_range):
    h, w = depth.shape
    n = len(range(offset, h, stride)) * len(range(offset, w, stride))
    pts = np.empty((n, 3))
    cols = np.empty((n, 3))
    k = 0
    for v in range(offset, h, stride):
        ry = (v + 0.5 - cy) / fy
        for u in range(offset, w, stride):
            d = float(depth[v, u])
            if not (d > 0.0 and d < max_range):  # also drops NaN and inf
                continue
            x = (u + 0.5 - cx) / fx * d
            y = ry * d
            if abs(x) >= max_range or abs(y) >= max_range:
                continue
            pts[k, 0], pts[k, 1], pts[k, 2] = x, y, d
            for c in range(3):
                cols[k, c] = color[v, u, c] / 255.0
            k += 1
    return pts[:k], cols[:k]


def colored_cloud(color: np.ndarray, depth: np.ndarray, intr: Intrinsics,
                  stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Back-project an RGB-D image into camera-frame points (N, 3) and colours (N, 3) in [0, 1], float64.

    Only the pixels ``subsample`` keeps for ``stride`` are used. Pixels with a depth that is not
    finite, not positive or beyond ``MAX_RANGE_M`` are dropped (0 is the format's "no depth").
    """
    _check_frame(color, depth, intr, "RGB-D frame")
    return _backproject(np.asarray(color), np.asarray(depth), stride, _offset(stride), intr.fx, intr.fy, intr.cx,
                        intr.cy, MAX_RANGE_M)


def _check_frame(color: np.ndarray, depth: np.ndarray, intr: Intrinsics, what: str) -> None:
    shape = (intr.height, intr.width)
    if np.shape(depth) != shape or np.shape(color) != shape + (3,):
        raise ValueError(f"{what}: colour {np.shape(color)} / depth {np.shape(depth)} do not match the "
                         f"intrinsics {intr.height}x{intr.width}")
