"""Kabsch and preemptive RANSAC over pixel-to-mode correspondences (grove's design).

Inputs are the valid keypoints of one frame: camera-frame points (N, 3)
metres, their RGB colours (N, 3), and for each the indices of its candidate
modes (N, K) (``policy.relocaliser.leaves.pixel_modes``) into a ``Modes`` table.

1. Hypotheses: up to ``max_hypotheses`` (1024), each from three
   pixel-mode pairs drawn within ``max_generation_attempts`` (6000) tries and
   solved by Kabsch. Rejection tests as in the original: the first pixel's
   colour within ``max_colour_delta`` (30 levels, every channel) of its mode's
   mean colour; the sampled modes at least ``min_point_distance`` (0.3 m)
   apart in the world, the keypoints as far apart in the camera; every pair's
   camera and world distances within half ``inlier_threshold`` (5 cm).
2. Scoring: energy = mean over sampled pixels of the negative log Gaussian
   density of the pixel's best mode at the hypothesis' world point (density
   clamped at 1e-6). All hypotheses are scored on ``batch_size`` (512)
   pixels and the best ``first_cull`` (64) kept.
3. Then, until one is left: add ``batch_size`` new pixels, refine every
   survivor (Levenberg-Marquardt on the 6-DoF pose, minimising the
   Mahalanobis distances to each pixel's best mode among pairs closer than
   ``refine_inlier_threshold`` (0.2 m); kept only if it lowers that cost),
   rescore on all pixels so far and drop the worse half.

The ranking returned is the original's: the survivor, then the hypothesis
culled last, then the two culled before, and so on; the paper uses the top 4.

Randomness: the pixel order is a permutation drawn from the caller's
Generator; each hypothesis' sampling stream is a SplitMix64 sequence seeded by
a 63-bit integer drawn from the same Generator, which keeps the generation
kernel parallel and the result deterministic under a seed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np

from policy.relocaliser.leaves import Modes

ENERGY_CLAMP = -math.log(1e-6)  # energy of a pixel whose best density is below 1e-6


@dataclass(frozen=True)
class RansacConfig:
    """Preemptive RANSAC settings (defaults: the reference's)."""

    max_hypotheses: int = 1024
    max_generation_attempts: int = 6000
    use_all_modes: bool = True  # sample any mode of a pixel (else only its largest)
    check_colour: bool = True
    max_colour_delta: int = 30
    check_min_distance: bool = True
    min_point_distance: float = 0.3  # metres
    check_rigidity: bool = True
    inlier_threshold: float = 0.05  # metres; half of it bounds the rigidity test
    batch_size: int = 512
    first_cull: int = 64
    refine: bool = True
    refine_inlier_threshold: float = 0.2  # metres
    refine_iterations: int = 10
    n_returned: int = 4

    def __post_init__(self) -> None:
        for name in ("max_hypotheses", "max_generation_attempts", "batch_size", "first_cull", "n_returned"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"RansacConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("min_point_distance", "inlier_threshold", "refine_inlier_threshold"):
            if not getattr(self, name) > 0:
                raise ValueError(f"RansacConfig.{name} must be positive, got {getattr(self, name)}")
        if self.refine_iterations < 0 or self.max_colour_delta < 0:
            raise ValueError("RansacConfig: refine_iterations and max_colour_delta must be >= 0")


@dataclass
class Hypothesis:
    """A ranked pose hypothesis.

    world_from_cam: (4, 4) float64 camera-to-world pose. energy: mean
    negative log density over the pixels it was last scored on (lower is
    better). inliers: pixels, of the final sample set, whose best mode lies
    within ``inlier_threshold`` of the pixel's world point under this pose.
    """

    world_from_cam: np.ndarray
    energy: float
    inliers: int


# ---------------------------------------------------------------------- Kabsch


@nb.njit(cache=True)
def _max_eigvec4(N, v):
    """Unit eigenvector of the largest eigenvalue of a symmetric 4x4 N (cyclic Jacobi), written into v."""
    A = N.copy()
    V = np.eye(4)
    for _sweep in range(30):
        off = 0.0
        for p in range(4):
            for q in range(p + 1, 4):
                off += A[p, q] * A[p, q]
        scale = 0.0
        for p in range(4):
            scale += A[p, p] * A[p, p]
        if off <= 1e-30 * max(scale, 1e-300):
            break
        for p in range(4):
            for q in range(p + 1, 4):
                apq = A[p, q]
                if apq == 0.0:
                    continue
                theta = (A[q, q] - A[p, p]) / (2.0 * apq)
                t = (1.0 if theta >= 0 else -1.0) / (abs(theta) + math.sqrt(theta * theta + 1.0))
                c = 1.0 / math.sqrt(t * t + 1.0)
                sn = t * c
                for k in range(4):  # A <- A G (columns p, q)
                    akp = A[k, p]
                    akq = A[k, q]
                    A[k, p] = c * akp - sn * akq
                    A[k, q] = sn * akp + c * akq
                for k in range(4):  # A <- G^T A (rows p, q)
                    apk = A[p, k]
                    aqk = A[q, k]
                    A[p, k] = c * apk - sn * aqk
                    A[q, k] = sn * apk + c * aqk
                for k in range(4):
                    vkp = V[k, p]
                    vkq = V[k, q]
                    V[k, p] = c * vkp - sn * vkq
                    V[k, q] = sn * vkp + c * vkq
    best = 0
    for p in range(1, 4):
        if A[p, p] > A[best, best]:
            best = p
    for k in range(4):
        v[k] = V[k, best]


@nb.njit(cache=True)
def kabsch_kernel(P, Q, out):
    """Rigid (R, t) minimising sum |R p_i + t - q_i|^2 for (n, 3) P, Q; writes a (4, 4) pose into out.

    Solved in closed form with Horn's unit quaternion (the largest eigenvector
    of a symmetric 4x4 matrix), which is the Kabsch solution and always a
    proper rotation; a few Jacobi sweeps cost far less than a LAPACK SVD call
    per hypothesis.
    """
    n = P.shape[0]
    pc = np.zeros(3)
    qc = np.zeros(3)
    for i in range(n):
        for c in range(3):
            pc[c] += P[i, c]
            qc[c] += Q[i, c]
    pc /= n
    qc /= n
    S = np.zeros((3, 3))
    for i in range(n):
        for a in range(3):
            for b in range(3):
                S[a, b] += (P[i, a] - pc[a]) * (Q[i, b] - qc[b])
    N = np.empty((4, 4))
    N[0, 0] = S[0, 0] + S[1, 1] + S[2, 2]
    N[0, 1] = N[1, 0] = S[1, 2] - S[2, 1]
    N[0, 2] = N[2, 0] = S[2, 0] - S[0, 2]
    N[0, 3] = N[3, 0] = S[0, 1] - S[1, 0]
    N[1, 1] = S[0, 0] - S[1, 1] - S[2, 2]
    N[1, 2] = N[2, 1] = S[0, 1] + S[1, 0]
    N[1, 3] = N[3, 1] = S[2, 0] + S[0, 2]
    N[2, 2] = -S[0, 0] + S[1, 1] - S[2, 2]
    N[2, 3] = N[3, 2] = S[1, 2] + S[2, 1]
    N[3, 3] = -S[0, 0] - S[1, 1] + S[2, 2]
    q = np.empty(4)
    _max_eigvec4(N, q)
    w, x, y, z = q[0], q[1], q[2], q[3]
    nq = math.sqrt(w * w + x * x + y * y + z * z)
    w /= nq
    x /= nq
    y /= nq
    z /= nq
    out[0, 0] = 1.0 - 2.0 * (y * y + z * z)
    out[0, 1] = 2.0 * (x * y - z * w)
    out[0, 2] = 2.0 * (x * z + y * w)
    out[1, 0] = 2.0 * (x * y + z * w)
    out[1, 1] = 1.0 - 2.0 * (x * x + z * z)
    out[1, 2] = 2.0 * (y * z - x * w)
    out[2, 0] = 2.0 * (x * z - y * w)
    out[2, 1] = 2.0 * (y * z + x * w)
    out[2, 2] = 1.0 - 2.0 * (x * x + y * y)
    for a in range(3):
        out[a, 3] = qc[a] - (out[a, 0] * pc[0] + out[a, 1] * pc[1] + out[a, 2] * pc[2])
        out[3, a] = 0.0
    out[3, 3] = 1.0


def kabsch(cam_points: np.ndarray, world_points: np.ndarray) -> np.ndarray:
    """(4, 4) ``world_from_cam`` that best maps (n, 3) camera points onto (n, 3) world points (n >= 3)."""
    P = np.ascontiguousarray(cam_points, dtype=np.float64)
    Q = np.ascontiguousarray(world_points, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3 or P.shape != Q.shape or len(P) < 3:
        raise ValueError(f"kabsch: need two (n >= 3, 3) arrays of equal shape, got {P.shape}, {Q.shape}")
    if not (np.all(np.isfinite(P)) and np.all(np.isfinite(Q))):
        raise ValueError("kabsch: points must be finite")
    out = np.empty((4, 4))
    kabsch_kernel(P, Q, out)
    return out


# ------------------------------------------------------------------ random bits

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)


@nb.njit(cache=True, inline="always")
def _splitmix_next(state):
    """Advance state[0] (uint64) and return a uniform float64 in [0, 1)."""
    state[0] = state[0] + _GOLDEN
    z = state[0]
    z = (z ^ (z >> np.uint64(30))) * _MIX1
    z = (z ^ (z >> np.uint64(27))) * _MIX2
    z = z ^ (z >> np.uint64(31))
    return np.float64(z >> np.uint64(11)) * (1.0 / 9007199254740992.0)


@nb.njit(cache=True, inline="always")
def _rand_below(state, n):
    k = np.int64(_splitmix_next(state) * n)
    return n - 1 if k >= n else k


# ------------------------------------------------------------------ generation


@nb.njit(cache=True, parallel=True)
def _generate(cam, colour, pix_modes, pix_n, cand, m_colour, seeds, max_iter, use_all, check_colour,
              max_dcol, check_dist, min_d2, check_rigid, max_rigid_err, poses, ok):
    n_pix = cam.shape[0]
    for h in nb.prange(seeds.shape[0]):
        state = np.empty(1, dtype=np.uint64)
        state[0] = seeds[h]
        sel_pix = np.empty(3, dtype=np.int64)
        sel_mode = np.empty(3, dtype=np.int64)
        sel_k = np.empty(3, dtype=np.int64)
        count = 0
        it = 0
        while count < 3 and it < max_iter:
            it += 1
            i = _rand_below(state, n_pix)
            mi = _rand_below(state, pix_n[i]) if use_all else 0
            m = pix_modes[i, mi]
            if count == 0 and check_colour:
                good = True
                for c in range(3):
                    if abs(np.int64(colour[i, c]) - np.int64(m_colour[m, c])) > max_dcol:
                        good = False
                if not good:
                    continue
            if check_dist:
                far = True
                for o in range(count):
                    d2 = 0.0
                    for c in range(3):
                        dd = cand[sel_pix[o], c, sel_k[o]] - cand[i, c, mi]
                        d2 += dd * dd
                    if d2 < min_d2:
                        far = False
                if not far:
                    continue
            if check_rigid:
                bad = False
                for o in range(count):
                    dc2 = 0.0
                    dw2 = 0.0
                    for c in range(3):
                        a = cam[sel_pix[o], c] - cam[i, c]
                        b = cand[sel_pix[o], c, sel_k[o]] - cand[i, c, mi]
                        dc2 += a * a
                        dw2 += b * b
                    if dc2 < min_d2 or abs(math.sqrt(dc2) - math.sqrt(dw2)) > max_rigid_err:
                        bad = True
                if bad:
                    continue
            sel_pix[count] = i
            sel_mode[count] = m
            sel_k[count] = mi
            count += 1
        ok[h] = count == 3
        if count == 3:
            P = np.empty((3, 3))
            Q = np.empty((3, 3))
            for s in range(3):
                for c in range(3):
                    P[s, c] = cam[sel_pix[s], c]
                    Q[s, c] = cand[sel_pix[s], c, sel_k[s]]
            kabsch_kernel(P, Q, poses[h])


# --------------------------------------------------------------------- scoring
#
# Scoring and refinement read the candidate modes of pixels from one
# float32 block, field-major per pixel: cand[i, c, k] is field c of pixel
# i's k-th mode, fields = mean xyz, the inverse covariance's upper triangle
# (a00 a01 a02 a11 a12 a22) and the log normaliser. Rows past a pixel's
# modes are "dead" (log normaliser -1e30): loops over all K are then
# branch-free and vectorise, and a dead row never wins a maximum.

DEAD_LOG_NORM = np.float32(-1e30)


@nb.njit(cache=True, parallel=True)
def _candidates(pix_modes, pix_n, packed, out):
    for i in nb.prange(pix_modes.shape[0]):
        for k in range(pix_modes.shape[1]):
            if k < pix_n[i]:
                m = pix_modes[i, k]
                for c in range(10):
                    out[i, c, k] = packed[m, c]
            else:
                for c in range(9):
                    out[i, c, k] = 0.0
                out[i, 9, k] = DEAD_LOG_NORM


def candidate_block(pix_modes: np.ndarray, pix_n: np.ndarray, packed: np.ndarray) -> np.ndarray:
    """(N, 10, K) float32 candidate modes of every pixel (layout above); ``packed`` from ``Modes.packed``.

    Built once per query so that the ~1e6 random pixel draws of hypothesis
    generation and all scoring read one contiguous block per pixel instead of
    chasing mode indices.
    """
    out = np.empty((pix_modes.shape[0], 10, pix_modes.shape[1]), dtype=np.float32)
    _candidates(pix_modes, pix_n, packed, out)
    return out


@nb.njit(cache=True)
def _gather(samples, cam, cand, pix_n):
    s_n = samples.shape[0]
    pts = np.empty((s_n, 3))
    blk = np.empty((s_n, 10, cand.shape[2]), dtype=np.float32)
    nk = np.empty(s_n, dtype=np.int64)
    for s in range(s_n):
        i = samples[s]
        for c in range(3):
            pts[s, c] = cam[i, c]
        nk[s] = pix_n[i]
        blk[s] = cand[i]
    return pts, blk, nk


@nb.njit(cache=True, inline="always")
def _best_mode(wx, wy, wz, blk, s, nk):
    """(best candidate k of sample s, its log density) at world point w: the highest Gaussian density."""
    best = -np.inf
    arg = 0
    b = blk[s]
    for k in range(nk[s]):
        dx = wx - b[0, k]
        dy = wy - b[1, k]
        dz = wz - b[2, k]
        maha = (b[3, k] * dx * dx + b[6, k] * dy * dy + b[8, k] * dz * dz
                + 2.0 * (b[4, k] * dx * dy + b[5, k] * dx * dz + b[7, k] * dy * dz))
        ll = b[9, k] - 0.5 * maha
        if ll > best:
            best = ll
            arg = k
    return arg, best


@nb.njit(cache=True, parallel=True, fastmath=True)
def _energies(poses, pts, blk, clamp, energy):
    """Mean over samples of min(-log density of the best mode, clamp), per pose."""
    n_s = pts.shape[0]
    n_k = blk.shape[2]
    for h in nb.prange(poses.shape[0]):
        T = poses[h]
        e = 0.0
        for s in range(n_s):
            x = pts[s, 0]
            y = pts[s, 1]
            z = pts[s, 2]
            wx = np.float32(T[0, 0] * x + T[0, 1] * y + T[0, 2] * z + T[0, 3])
            wy = np.float32(T[1, 0] * x + T[1, 1] * y + T[1, 2] * z + T[1, 3])
            wz = np.float32(T[2, 0] * x + T[2, 1] * y + T[2, 2] * z + T[2, 3])
            b = blk[s]
            best = np.float32(-3.0e38)
            for k in range(n_k):  # all K rows: dead ones cannot win
                dx = wx - b[0, k]
                dy = wy - b[1, k]
                dz = wz - b[2, k]
                maha = (b[3, k] * dx * dx + b[6, k] * dy * dy + b[8, k] * dz * dz
                        + np.float32(2.0) * (b[4, k] * dx * dy + b[5, k] * dx * dz + b[7, k] * dy * dz))
                best = max(best, b[9, k] - np.float32(0.5) * maha)
            e += min(-np.float64(best), clamp)
        energy[h] = e / n_s


@nb.njit(cache=True, parallel=True)
def _inliers(poses, pts, blk, nk, inlier_t, out):
    """Samples whose best mode lies within inlier_t metres of their world point, per pose."""
    t2 = inlier_t * inlier_t
    for h in nb.prange(poses.shape[0]):
        T = poses[h]
        cnt = 0
        for s in range(pts.shape[0]):
            x = pts[s, 0]
            y = pts[s, 1]
            z = pts[s, 2]
            wx = T[0, 0] * x + T[0, 1] * y + T[0, 2] * z + T[0, 3]
            wy = T[1, 0] * x + T[1, 1] * y + T[1, 2] * z + T[1, 3]
            wz = T[2, 0] * x + T[2, 1] * y + T[2, 2] * z + T[2, 3]
            k, _ = _best_mode(wx, wy, wz, blk, s, nk)
            if (wx - blk[s, 0, k]) ** 2 + (wy - blk[s, 1, k]) ** 2 + (wz - blk[s, 2, k]) ** 2 < t2:
                cnt += 1
        out[h] = cnt


# ------------------------------------------------------------------ refinement


@nb.njit(cache=True, inline="always")
def _rodrigues(wx, wy, wz, R):
    th = math.sqrt(wx * wx + wy * wy + wz * wz)
    if th < 1e-12:
        a = 1.0
        b = 0.5
        s = 1.0
    else:
        a = math.cos(th)
        b = (1.0 - a) / (th * th)
        s = math.sin(th) / th
    R[0, 0] = a + b * wx * wx
    R[0, 1] = b * wx * wy - s * wz
    R[0, 2] = b * wx * wz + s * wy
    R[1, 0] = b * wx * wy + s * wz
    R[1, 1] = a + b * wy * wy
    R[1, 2] = b * wy * wz - s * wx
    R[2, 0] = b * wx * wz - s * wy
    R[2, 1] = b * wy * wz + s * wx
    R[2, 2] = a + b * wz * wz


@nb.njit(cache=True)
def _mahalanobis_cost(T, pts, rows):
    """Sum over pairs of (T p - mu)^T inv_cov (T p - mu); pts (k, 3), rows (k, 10) packed modes."""
    e = 0.0
    for q in range(pts.shape[0]):
        r = rows[q]
        r0 = T[0, 0] * pts[q, 0] + T[0, 1] * pts[q, 1] + T[0, 2] * pts[q, 2] + T[0, 3] - r[0]
        r1 = T[1, 0] * pts[q, 0] + T[1, 1] * pts[q, 1] + T[1, 2] * pts[q, 2] + T[1, 3] - r[1]
        r2 = T[2, 0] * pts[q, 0] + T[2, 1] * pts[q, 1] + T[2, 2] * pts[q, 2] + T[2, 3] - r[2]
        e += (r[3] * r0 * r0 + r[6] * r1 * r1 + r[8] * r2 * r2
              + 2.0 * (r[4] * r0 * r1 + r[5] * r0 * r2 + r[7] * r1 * r2))
    return e


@nb.njit(cache=True)
def _refine_one(T, pts_all, blk, nk, max_dist, iters):
    """Levenberg-Marquardt on the pose (world-frame perturbation), correspondences fixed up front.

    As in the original: each sampled pixel is paired with its best mode under
    the starting pose, pairs farther than max_dist are dropped, the summed
    Mahalanobis distance is minimised, and the result is kept only if lower.
    """
    n = pts_all.shape[0]
    pts = np.empty((n, 3))
    rows = np.empty((n, 10))
    k = 0
    md2 = max_dist * max_dist
    for s in range(n):
        x = pts_all[s, 0]
        y = pts_all[s, 1]
        z = pts_all[s, 2]
        wx = T[0, 0] * x + T[0, 1] * y + T[0, 2] * z + T[0, 3]
        wy = T[1, 0] * x + T[1, 1] * y + T[1, 2] * z + T[1, 3]
        wz = T[2, 0] * x + T[2, 1] * y + T[2, 2] * z + T[2, 3]
        b, ll = _best_mode(wx, wy, wz, blk, s, nk)
        d2 = (wx - blk[s, 0, b]) ** 2 + (wy - blk[s, 1, b]) ** 2 + (wz - blk[s, 2, b]) ** 2
        if d2 < md2:
            pts[k, 0] = x
            pts[k, 1] = y
            pts[k, 2] = z
            for c in range(10):
                rows[k, c] = blk[s, c, b]
            k += 1
    if k <= 3:
        return
    pts = pts[:k]
    rows = rows[:k]
    cur = T.copy()
    e0 = _mahalanobis_cost(cur, pts, rows)
    e = e0
    lam = 1e-3
    J = np.zeros((3, 6))
    for a in range(3):
        J[a, 3 + a] = 1.0
    A = np.empty((3, 3))
    AJ = np.empty((3, 6))
    w = np.empty(3)
    r = np.empty(3)
    Rd = np.empty((3, 3))
    for _ in range(iters):
        H = np.zeros((6, 6))
        g = np.zeros(6)
        for q in range(k):
            for a in range(3):
                w[a] = cur[a, 0] * pts[q, 0] + cur[a, 1] * pts[q, 1] + cur[a, 2] * pts[q, 2] + cur[a, 3]
                r[a] = w[a] - rows[q, a]
            # Jacobian of R_d w + v at zero w.r.t. (omega, v): [-[w]_x | I]
            J[0, 1] = w[2]
            J[0, 2] = -w[1]
            J[1, 0] = -w[2]
            J[1, 2] = w[0]
            J[2, 0] = w[1]
            J[2, 1] = -w[0]
            A[0, 0] = rows[q, 3]
            A[0, 1] = A[1, 0] = rows[q, 4]
            A[0, 2] = A[2, 0] = rows[q, 5]
            A[1, 1] = rows[q, 6]
            A[1, 2] = A[2, 1] = rows[q, 7]
            A[2, 2] = rows[q, 8]
            for a in range(3):
                for c in range(6):
                    AJ[a, c] = A[a, 0] * J[0, c] + A[a, 1] * J[1, c] + A[a, 2] * J[2, c]
            for c in range(6):
                for d in range(c, 6):
                    H[c, d] += J[0, c] * AJ[0, d] + J[1, c] * AJ[1, d] + J[2, c] * AJ[2, d]
                g[c] += AJ[0, c] * r[0] + AJ[1, c] * r[1] + AJ[2, c] * r[2]
        for c in range(6):
            for d in range(c):
                H[c, d] = H[d, c]
        improved = False
        small = False
        for _try in range(6):
            Hd = H.copy()
            for a in range(6):
                Hd[a, a] += lam * (H[a, a] + 1e-12)
            step = -np.linalg.solve(Hd, g)
            _rodrigues(step[0], step[1], step[2], Rd)
            nxt = np.eye(4)
            for a in range(3):
                for b in range(3):
                    nxt[a, b] = Rd[a, 0] * cur[0, b] + Rd[a, 1] * cur[1, b] + Rd[a, 2] * cur[2, b]
                nxt[a, 3] = Rd[a, 0] * cur[0, 3] + Rd[a, 1] * cur[1, 3] + Rd[a, 2] * cur[2, 3] + step[3 + a]
            en = _mahalanobis_cost(nxt, pts, rows)
            if en < e:
                # Converged when a step lowers the cost by less than 1e-4 of itself:
                # the pose then moves by far less than a millimetre.
                small = e - en < 1e-4 * e
                cur = nxt
                e = en
                lam = max(lam * 0.1, 1e-9)
                improved = True
                break
            lam *= 10.0
        if not improved or small:
            break
    if e < e0:
        for a in range(4):
            for b in range(4):
                T[a, b] = cur[a, b]


@nb.njit(cache=True, parallel=True)
def _refine(poses, pts, blk, nk, max_dist, iters):
    for h in nb.prange(poses.shape[0]):
        _refine_one(poses[h], pts, blk, nk, max_dist, iters)


# ------------------------------------------------------------------- the loop


def preemptive_ransac(cam: np.ndarray, colour: np.ndarray, pix_modes: np.ndarray, pix_n: np.ndarray,
                      modes: Modes, config: RansacConfig, rng: np.random.Generator) -> list[Hypothesis]:
    """Ranked hypotheses (best first, at most ``config.n_returned``); [] when there are too few pixels.

    cam: (N, 3) camera-frame points (metres) of keypoints that have at least
    one mode; colour: (N, 3) uint8; pix_modes: (N, K) int32 mode indices,
    pix_n: (N,) int32 >= 1 valid entries per row.
    """
    cam = np.ascontiguousarray(cam, dtype=np.float64)
    n = len(cam)
    if colour.shape != (n, 3) or pix_modes.ndim != 2 or len(pix_modes) != n or pix_n.shape != (n,):
        raise ValueError("preemptive_ransac: cam, colour, pix_modes and pix_n disagree in length")
    if n and (pix_n.min() < 1 or pix_n.max() > pix_modes.shape[1]):
        raise ValueError("preemptive_ransac: every pixel needs 1..K modes")
    # The original relocalises only with more usable pixels than one batch.
    if n <= config.batch_size:
        return []
    colour = np.ascontiguousarray(colour, dtype=np.uint8)
    pix_modes = np.ascontiguousarray(pix_modes, dtype=np.int32)
    pix_n = np.ascontiguousarray(pix_n, dtype=np.int32)
    cand = candidate_block(pix_modes, pix_n, modes.packed())

    seeds = rng.integers(0, 2**63 - 1, size=config.max_hypotheses, dtype=np.int64).view(np.uint64)
    poses = np.zeros((config.max_hypotheses, 4, 4))
    ok = np.zeros(config.max_hypotheses, dtype=np.bool_)
    _generate(cam, colour, pix_modes, pix_n, cand, modes.colour, seeds, config.max_generation_attempts,
              config.use_all_modes, config.check_colour, config.max_colour_delta, config.check_min_distance,
              config.min_point_distance ** 2, config.check_rigidity, 0.5 * config.inlier_threshold, poses, ok)
    poses = np.ascontiguousarray(poses[ok])
    if len(poses) == 0:
        return []
    order = rng.permutation(n)
    cursor = 0

    def score(p: np.ndarray, samples: np.ndarray) -> np.ndarray:
        e = np.empty(len(p))
        pts, blk, _ = _gather(samples, cam, cand, pix_n)
        _energies(p, pts, blk, ENERGY_CLAMP, e)
        return e

    energy = np.full(len(poses), np.nan)
    if len(poses) > config.first_cull:
        samples = order[:config.batch_size]
        cursor = config.batch_size
        energy = score(poses, samples)
        keep = np.argsort(energy, kind="stable")[:config.first_cull]
        poses, energy = np.ascontiguousarray(poses[keep]), energy[keep]
    # As in the original, the inlier set restarts after the first cull.
    inlier_set = np.zeros(0, dtype=np.int64)
    culled: list[list[tuple[np.ndarray, float]]] = []
    while len(poses) > 1:
        # Pixels are drawn without replacement; once all are used the set
        # stops growing (the original's masked sampling does the same).
        take = order[cursor:cursor + config.batch_size]
        cursor += len(take)
        inlier_set = np.concatenate([inlier_set, take])
        if config.refine:
            _refine(poses, *_gather(inlier_set, cam, cand, pix_n), config.refine_inlier_threshold,
                    config.refine_iterations)
        energy = score(poses, inlier_set)
        rank = np.argsort(energy, kind="stable")
        poses, energy = np.ascontiguousarray(poses[rank]), energy[rank]
        half = len(poses) // 2
        culled.append([(poses[j].copy(), float(energy[j])) for j in range(half, len(poses))])
        poses, energy = np.ascontiguousarray(poses[:half]), energy[:half]
    ranked = [(poses[0], float(energy[0]))]
    for group in reversed(culled):
        ranked.extend(group)
        if len(ranked) >= config.n_returned:
            break
    ranked = ranked[:config.n_returned]
    final_set = inlier_set if len(inlier_set) else order[:config.batch_size]
    p = np.ascontiguousarray(np.stack([r[0] for r in ranked]))
    e_final = score(p, final_set)
    inl = np.empty(len(p), dtype=np.int64)
    _inliers(p, *_gather(final_set, cam, cand, pix_n), config.inlier_threshold, inl)
    return [Hypothesis(p[j].copy(), float(e if np.isfinite(e) else e_final[j]), int(inl[j]))
            for j, (_, e) in enumerate(ranked)]
