"""sRGB encoding and the 8-bit display of linear radiance, as Blender's "Standard" view transform does it.

The scene mesh's colours are sRGB-encoded albedo; Cycles' frames are the
sRGB encoding of the clipped linear radiance (exposure 0). The shade stage
(``pipeline.vertex_lighting``) decodes the one and encodes the other with these.
"""

from __future__ import annotations

import numpy as np


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """sRGB-encoded values in [0, 1] -> linear (IEC 61966-2-1)."""
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    """Linear radiance -> sRGB-encoded display value in [0, 1], clipped first (Blender's "Standard" view)."""
    x = np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1.0 / 2.4) - 0.055)


def display_uint8(linear: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(linear_to_srgb(linear) * 255.0), 0, 255).astype(np.uint8)
