"""Procedural surface materials, evaluated in numpy (no bpy).

A material is a named pattern over surface coordinates (u, v) in metres. The
same function colours the exported mesh's vertices and, through a colour
attribute, Blender's shader, so Cycles and Mitsuba see identical albedo.
Colours are sRGB-encoded diffuse albedo in [0, 1], stored as uint8 vertex
colours (see ``pipeline.mesh_export`` for how the renderers read them).

Patterns keep their features at least ~3 vertex spacings wide (tiles of
20-40 cm, planks of 10-20 cm, poster shapes of 5+ cm) so that baking to
vertices at 1-3 cm spacing keeps them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Kinds whose colour varies over the surface; the others are plain (textureless).
TEXTURED_KINDS = frozenset({"wood", "fabric", "tiles", "poster", "rug", "leaf", "books"})
PLAIN_KINDS = frozenset({"paint", "plastic", "metal", "emitter", "paper"})
ROUGHNESS = {"paint": 0.9, "plastic": 0.5, "metal": 0.3, "emitter": 1.0, "wood": 0.6, "fabric": 1.0,
             "tiles": 0.25, "poster": 0.7, "rug": 1.0, "leaf": 0.8, "books": 0.7, "paper": 0.8}


@dataclass(frozen=True)
class Material:
    """A procedural material. Colours are sRGB albedo in [0, 1]; ``scale_m`` is the pattern period in metres."""

    name: str
    kind: str
    base_rgb: tuple[float, float, float]
    accent_rgb: tuple[float, float, float] = (0.0, 0.0, 0.0)
    scale_m: float = 0.2
    pattern_seed: int = 0  # fixes the pattern (poster shapes, tile shades): equal seeds look identical
    # Paint only: relative amplitude of a slow shade variation over about scale_m (rolled paint, touch-ups),
    # a function of the world position so it runs on across panels without seams. Far too slow for the
    # relocaliser's centimetre-scale features: a painted wall stays textureless to them.
    variation: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in TEXTURED_KINDS | PLAIN_KINDS:
            raise ValueError(f"material {self.name!r}: unknown kind {self.kind!r}")
        if not self.scale_m > 0:
            raise ValueError(f"material {self.name!r}: scale_m must be positive, got {self.scale_m}")
        if not 0.0 <= self.variation <= 0.2 or (self.variation and self.kind != "paint"):
            raise ValueError(f"material {self.name!r}: variation must lie in [0, 0.2], and only paint varies")

    @property
    def textured(self) -> bool:
        return self.kind in TEXTURED_KINDS

    @property
    def roughness(self) -> float:
        return ROUGHNESS[self.kind]


# ------------------------------------------------------------------ noise


def _hash01(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    """Deterministic per-lattice-point value in [0, 1) (integer hash, platform independent)."""
    h = (ix.astype(np.int64) * 374761393 + iy.astype(np.int64) * 668265263 + int(seed) * 2147483647) & 0xFFFFFFFF
    h = ((h ^ (h >> 13)) * 1274126177) & 0xFFFFFFFF
    h = h ^ (h >> 16)
    return (h & 0xFFFFFF).astype(np.float64) / float(1 << 24)


def value_noise(u: np.ndarray, v: np.ndarray, seed: int) -> np.ndarray:
    """Smooth value noise in [0, 1] with unit lattice spacing."""
    iu, iv = np.floor(u), np.floor(v)
    fu, fv = u - iu, v - iv
    su, sv = fu * fu * (3 - 2 * fu), fv * fv * (3 - 2 * fv)
    iu, iv = iu.astype(np.int64), iv.astype(np.int64)
    a, b = _hash01(iu, iv, seed), _hash01(iu + 1, iv, seed)
    c, d = _hash01(iu, iv + 1, seed), _hash01(iu + 1, iv + 1, seed)
    return (a * (1 - su) + b * su) * (1 - sv) + (c * (1 - su) + d * su) * sv


def value_noise3(p: np.ndarray, seed: int) -> np.ndarray:
    """Smooth value noise in [0, 1] of (N, 3) points with unit lattice spacing (trilinear, smoothstep)."""
    i = np.floor(p)
    f = p - i
    s = f * f * (3 - 2 * f)
    i = i.astype(np.int64)
    out = np.zeros(len(p))
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                w = ((s[:, 0] if dx else 1 - s[:, 0]) * (s[:, 1] if dy else 1 - s[:, 1])
                     * (s[:, 2] if dz else 1 - s[:, 2]))
                # the z lattice index folded into x (scenes span far fewer than 10^4 lattice cells)
                out += w * _hash01(i[:, 0] + dx + 10007 * (i[:, 2] + dz), i[:, 1] + dy, seed)
    return out


def _mix(c0: tuple[float, float, float], c1: tuple[float, float, float], t: np.ndarray) -> np.ndarray:
    t = np.clip(t, 0.0, 1.0)[:, None]
    return np.asarray(c0)[None, :] * (1 - t) + np.asarray(c1)[None, :] * t


# --------------------------------------------------------------- patterns


def _wood(m: Material, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    # Planks run along u; each plank (v band) has its own shade, and grain: streaks along u a few centimetres
    # apart, bent by low-frequency noise (the growth rings of flat-sawn boards), plus a slow variation.
    plank = np.floor(v / m.scale_m)
    shade = _hash01(plank.astype(np.int64), np.zeros_like(plank, dtype=np.int64), m.pattern_seed)
    warp = value_noise(u * 2.5 + plank * 17.0, v * 6.0, m.pattern_seed + 2)
    streak = 0.5 + 0.5 * np.sin(2 * np.pi * (v / 0.045 + 2.2 * warp))  # ~4.5 cm apart: survives 1-2 cm vertices
    slow = value_noise(u * 4.0 + plank * 17.0, v * 25.0, m.pattern_seed + 1)
    seam = (v / m.scale_m - plank) < 0.06  # a darker gap between planks
    t = 0.1 + 0.45 * shade + 0.25 * streak * streak + 0.2 * slow
    rgb = _mix(m.base_rgb, m.accent_rgb, t)
    rgb[seam] *= 0.6
    return rgb


def _fabric(m: Material, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    # A weave seen from a metre or two: a heathered ground (two octaves of noise at a few centimetres, the
    # visible scale of yarn colour), and by the pattern seed plain (half of them), striped or a soft plaid.
    s = m.scale_m
    heather = 0.6 * value_noise(u / 0.04, v / 0.04, m.pattern_seed) + 0.4 * value_noise(u / 0.11, v / 0.11, m.pattern_seed + 3)
    style = m.pattern_seed % 4  # 0, 1: plain; 2: stripes; 3: plaid
    t = 0.45 * heather
    if style >= 2:  # stripes along v
        t = t + 0.4 * (np.floor(u / (s / 2)) % 2)
    if style == 3:  # crossing stripes: plaid
        t = t + 0.3 * (np.floor(v / (s / 2)) % 2)
    return _mix(m.base_rgb, m.accent_rgb, t)


def _tiles(m: Material, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    s = m.scale_m
    iu, iv = np.floor(u / s), np.floor(v / s)
    fu, fv = u / s - iu, v / s - iv
    shade = _hash01(iu.astype(np.int64), iv.astype(np.int64), m.pattern_seed)
    rgb = np.asarray(m.base_rgb)[None, :] * (0.8 + 0.35 * shade)[:, None]
    grout_w = 0.08  # fraction of a tile
    grout = (fu < grout_w) | (fv < grout_w)
    rgb[grout] = m.accent_rgb
    return rgb


def _rug(m: Material, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    # Diamond lattice in a border.
    s = m.scale_m
    d = (np.abs(((u / s) % 1.0) - 0.5) + np.abs(((v / s) % 1.0) - 0.5))
    ring = (np.floor(d * 4.0) % 2).astype(np.float64)
    noise = value_noise(u * 20.0, v * 20.0, m.pattern_seed)
    border = (np.minimum(u, v) < 0.12)  # u, v measured from the rug's corner
    t = 0.8 * ring + 0.2 * noise
    rgb = _mix(m.base_rgb, m.accent_rgb, t)
    rgb[border] = np.asarray(m.accent_rgb) * 0.7
    return rgb


def _leaf(m: Material, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    t = value_noise(u / m.scale_m, v / m.scale_m, m.pattern_seed)
    return _mix(m.base_rgb, m.accent_rgb, t)


def _books(m: Material, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    # A row of spines: each spine (u band of random width ~scale) its own colour.
    s = m.scale_m
    idx = np.floor(u / s).astype(np.int64)
    zero = np.zeros_like(idx)
    rgb = np.stack([_hash01(idx, zero, m.pattern_seed + k) for k in range(3)], axis=1)
    rgb = 0.15 + 0.7 * rgb
    band = ((v % 0.3) > 0.17) & ((v % 0.3) < 0.2)  # a label band across the spines
    rgb[band] = m.accent_rgb
    return rgb


def _poster(m: Material, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Random rectangles and discs on a background; the layout depends only on ``pattern_seed``."""
    rng = np.random.Generator(np.random.PCG64(m.pattern_seed))
    rgb = np.tile(np.asarray(m.base_rgb, dtype=np.float64), (len(u), 1))
    extent = m.scale_m  # shapes spread over a square of this side
    for _ in range(10):
        colour = rng.uniform(0.05, 0.95, 3)
        cx, cy = rng.uniform(0, extent, 2)
        size = rng.uniform(0.06, 0.3) * extent
        if rng.uniform() < 0.5:
            inside = (np.abs(u - cx) < size) & (np.abs(v - cy) < size * rng.uniform(0.4, 1.0))
        else:
            inside = (u - cx) ** 2 + (v - cy) ** 2 < size * size
        rgb[inside] = colour
    return rgb


_PATTERNS = {"wood": _wood, "fabric": _fabric, "tiles": _tiles, "rug": _rug, "leaf": _leaf,
             "books": _books, "poster": _poster}


def evaluate(material: Material, u: np.ndarray, v: np.ndarray, xyz: np.ndarray | None = None) -> np.ndarray:
    """sRGB albedo (N, 3) float64 in [0, 1] of ``material`` at surface coordinates (N,) u, v (metres);
    ``xyz`` (N, 3) world positions, which a varying paint needs."""
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    if u.shape != v.shape or u.ndim != 1:
        raise ValueError(f"u and v must be equal-length 1-D arrays, got {u.shape} and {v.shape}")
    if material.kind in PLAIN_KINDS:
        rgb = np.tile(np.asarray(material.base_rgb, dtype=np.float64), (len(u), 1))
        if material.variation:
            if xyz is None or np.shape(xyz) != (len(u), 3):
                raise ValueError(f"material {material.name!r}: a varying paint needs (N, 3) world positions")
            p = np.asarray(xyz, dtype=np.float64) / material.scale_m
            shade = 0.65 * value_noise3(p, material.pattern_seed) + 0.35 * value_noise3(2.0 * p, material.pattern_seed + 1)
            rgb = np.clip(rgb * (1.0 + material.variation * (2.0 * shade[:, None] - 1.0)), 0.0, 1.0)
        return rgb
    return np.clip(_PATTERNS[material.kind](material, u, v), 0.0, 1.0)


def to_uint8(rgb: np.ndarray) -> np.ndarray:
    """sRGB albedo in [0, 1] -> uint8 vertex colour, rounding to nearest."""
    return np.clip(np.rint(np.asarray(rgb) * 255.0), 0, 255).astype(np.uint8)
