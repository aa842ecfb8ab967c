"""Calibration of the lighting against the scene's Cycles basis frames: the ``Exposure`` fit and its scores.

Pixels of the frames are matched to the lit mesh by ray casting at the
frames' true poses (kept where the depths agree, away from depth edges,
unsaturated); the three ``Exposure`` constants are fitted by robust least
squares in display space. ``calibrate`` fits on the even frames and scores on
the odd ones, then fits on all (the report goes to ``mesh/scene_lit.json``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from aclkit.conventions import Intrinsics
from aclkit.recipe import ShadeParams
from pipeline.light_transport import PHYSICAL, Exposure, LitVertices
from pipeline.srgb import linear_to_srgb


@dataclass
class Samples:
    """Pixels of the basis frames matched to the mesh, with what the model needs at each hit."""

    rho: np.ndarray  # (P, 3) linear albedo at the hit
    e_direct: np.ndarray  # (P,) irradiance from the lights
    e_indirect: np.ndarray  # (P, 3) irradiance from interreflection (coloured by the surroundings)
    albedo: np.ndarray  # (P, 3) sRGB albedo in [0, 1] (the unlit renderer's colour)
    observed: np.ndarray  # (P, 3) the Cycles pixel, sRGB in [0, 1]
    frame: np.ndarray  # (P,) index of the frame

    def subset(self, keep: np.ndarray) -> "Samples":
        return Samples(*(getattr(self, f.name)[keep] for f in dataclasses.fields(self)))

    def predict(self, exposure: Exposure) -> np.ndarray:
        return linear_to_srgb(exposure.radiance(self.rho, self.e_direct, self.e_indirect))


def match_pixels(lit: "LitVertices", intr: Intrinsics, frames: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]],
                 stride: int) -> Samples:
    """Cast the pixels (every ``stride``-th) of each (colour, depth, true pose) and keep the trustworthy ones.

    Kept: the ray hits a non-emitter surface whose depth agrees with the
    frame's (2 cm or 2 %), there is no depth edge in the 5x5 neighbourhood
    (antialiasing and the denoiser mix colours there), and no channel is
    saturated (a clipped pixel says nothing about exposure).
    """
    from scipy.ndimage import maximum_filter, minimum_filter

    v, u = np.mgrid[0:intr.height:stride, 0:intr.width:stride]
    u, v = u.ravel(), v.ravel()
    dirs = np.stack([(u + 0.5 - intr.cx) / intr.fx, (v + 0.5 - intr.cy) / intr.fy, np.ones(len(u))], 1)
    per_vertex = {"rho": lit.rho, "e_direct": lit.e_direct[:, None], "e_indirect": lit.e_indirect,
                  "albedo": lit.albedo}
    out: dict[str, list] = {k: [] for k in ("rho", "e_direct", "e_indirect", "albedo", "observed", "frame")}
    for fi, (color, depth, pose) in enumerate(frames):
        d = dirs @ pose[:3, :3].T
        o = np.broadcast_to(pose[:3, 3], d.shape)
        t, prim, bary = lit.caster.cast(o, d)  # the camera rays have z = 1: t is the planar depth
        z = depth[v, u].astype(np.float64)
        hi = maximum_filter(depth, size=5)[v, u]
        lo = minimum_filter(depth, size=5)[v, u]
        obs = color[v, u].astype(np.float64) / 255.0
        tol = np.maximum(0.02, 0.02 * z)
        ok = (prim >= 0) & (z > 0) & (lo > 0) & (np.abs(t - z) < tol) & ((hi - lo) < tol)
        ok &= obs.max(axis=1) < 254.5 / 255.0
        vid = lit.triangles[np.where(ok, prim, 0)]
        ok &= (lit.emitter[vid] < 0).all(axis=1)
        vid, w = vid[ok], bary[ok].astype(np.float64)[:, :, None]
        for k, arr in per_vertex.items():
            out[k].append((arr[vid] * w).sum(axis=1))
        out["observed"].append(obs[ok])
        out["frame"].append(np.full(int(ok.sum()), fi))
    cat = {k: np.concatenate(x) for k, x in out.items()}
    cat["e_direct"] = cat["e_direct"][:, 0]
    return Samples(**cat)


def fit_exposure(samples: Samples) -> Exposure:
    """The ``Exposure`` that best maps the model onto the observed colours (display space, robust loss).

    Display space, because that is what the relocaliser's colour features
    compare; the soft-L1 loss keeps specular highlights and silhouette pixels
    from pulling the fit.
    """
    from scipy.optimize import least_squares

    if len(samples.observed) < 10:
        raise ValueError(f"too few matched pixels ({len(samples.observed)}) to fit the exposure")

    def residual(x: np.ndarray) -> np.ndarray:
        return (samples.predict(Exposure(*x)) - samples.observed).ravel()

    sol = least_squares(residual, x0=np.array([1.0, 1.0, 0.02]), bounds=([0.0, 0.0, 0.0], [20.0, 20.0, 1.0]),
                        loss="soft_l1", f_scale=0.03, method="trf")
    return Exposure(*(float(x) for x in sol.x))


def _errors(pred: np.ndarray, observed: np.ndarray) -> dict[str, float]:
    """Mean and median absolute error in 8-bit levels, and the mean signed error (brightness bias)."""
    diff = 255.0 * (pred - observed)
    return {"mean_abs_levels": round(float(np.abs(diff).mean()), 2),
            "median_abs_levels": round(float(np.median(np.abs(diff))), 2),
            "mean_signed_levels": round(float(diff.mean()), 2)}


def calibrate(lit: LitVertices, intr: Intrinsics, frames: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]],
              settings: ShadeParams, rng: np.random.Generator) -> tuple[Exposure, dict]:
    """Fit the ``Exposure`` to Cycles ``frames``, and score a fit on the even frames on the odd ones.

    ``frames`` are (colour uint8, depth m, true world_from_cam) at ``intr``.
    Returns the exposure fitted on all frames and a report.
    """
    samples = match_pixels(lit, intr, frames, settings.calibration_stride_px)
    if len(samples.observed) > settings.calibration_max_pixels:
        samples = samples.subset(np.sort(rng.choice(len(samples.observed), settings.calibration_max_pixels,
                                                    replace=False)))
    report: dict[str, Any] = {}
    even, odd = samples.frame % 2 == 0, samples.frame % 2 == 1
    if even.sum() >= 10 and odd.sum() >= 10:
        half = fit_exposure(samples.subset(even))
        test = samples.subset(odd)
        report["held_out"] = {
            "fit_on": "even frames", "scored_on": "odd frames", "pixels": int(odd.sum()),
            "exposure": half.to_dict(),
            "unlit_albedo": _errors(test.albedo, test.observed),
            "lit_uncalibrated": _errors(test.predict(PHYSICAL), test.observed),
            "lit_calibrated": _errors(test.predict(half), test.observed)}
    exposure = fit_exposure(samples)
    report["calibration"] = {"frames": len(frames), "pixels": int(len(samples.observed)),
                             "exposure": exposure.to_dict(),
                             "fit_error": _errors(samples.predict(exposure), samples.observed)}
    return exposure, report
