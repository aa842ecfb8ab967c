"""Leaf reservoirs and their modes: the on-the-fly adapted part of the forest.

Every leaf keeps a reservoir of up to ``capacity`` world points (metres, world
frame) with their RGB colour. Examples arrive from a scene's posed frames;
once a reservoir is full, the classic reservoir sampling (Vitter's algorithm
R) keeps each of the ``seen`` examples offered so far with equal probability
``capacity / seen``.

A leaf is summarised by its modes, found by "really quick shift" (Fulkerson
and Soatto 2010) as in the original: Parzen density with bandwidth ``sigma``,
each point linked to its nearest neighbour of higher density within ``tau``,
the trees of links are the clusters; clusters of at least
``min_cluster_size`` points, largest first, at most ``max_modes`` of them.
Each mode stores its mean (3,), covariance-derived inverse (3, 3), the log of
its Gaussian normaliser, mean colour (3,) and point count. Two numerical
shortcuts keep this within a CPU budget: the Gaussian kernel is truncated at
4 sigma (a dropped term is < 3.4e-4) and read from a 4096-bin table.

Storage: reservoirs are dense (n_leaves, capacity, 3) arrays allocated with
zeros, which the OS maps lazily, so memory grows with the slots really
written. Modes are kept in CSR form: leaf l owns
``mode_*[mode_start[l]:mode_start[l + 1]]`` (sorted by count, descending).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba as nb
import numpy as np

COV_REGULARISER = 1e-6  # m^2 added to covariance diagonals: keeps collinear clusters invertible
# exp(-u) on [0, 8] in 4096 bins (+1 guard entry so u just below 8 can interpolate).
_KERNEL_LUT = np.exp(-np.linspace(0.0, 8.0, 4097)).astype(np.float32)
_KERNEL_LUT = np.append(_KERNEL_LUT, _KERNEL_LUT[-1])


@dataclass(frozen=True)
class ModeConfig:
    """Really-quick-shift parameters (the reference's defaults): metres, metres, points, modes."""

    sigma: float = 0.1
    tau: float = 0.05
    min_cluster_size: int = 20
    max_modes: int = 50

    def __post_init__(self) -> None:
        if not (self.sigma > 0 and self.tau > 0):
            raise ValueError(f"ModeConfig: sigma and tau must be positive, got {self.sigma}, {self.tau}")
        if self.min_cluster_size < 1 or self.max_modes < 1:
            raise ValueError("ModeConfig: min_cluster_size and max_modes must be >= 1")


@dataclass
class Modes:
    """Modes of all leaves in CSR form (see the module docstring). M = total modes."""

    start: np.ndarray  # (n_leaves + 1,) int64
    mean: np.ndarray  # (M, 3) float32, world metres
    inv_cov: np.ndarray  # (M, 3, 3) float32, 1 / m^2
    log_norm: np.ndarray  # (M,) float32: log of 1 / sqrt((2 pi)^3 det cov)
    colour: np.ndarray  # (M, 3) uint8 mean RGB
    count: np.ndarray  # (M,) int32 points in the cluster
    _packed: np.ndarray | None = field(default=None, init=False, repr=False, compare=False)

    def packed(self) -> np.ndarray:
        """(M, 10) float32 rows for the RANSAC kernels: mean xyz, inverse-covariance upper
        triangle (a00, a01, a02, a11, a12, a22), log normaliser. Built once per mode table."""
        if self._packed is None:
            ic = self.inv_cov
            self._packed = np.ascontiguousarray(np.concatenate([
                self.mean, ic[:, 0, 0:3], ic[:, 1, 1:3], ic[:, 2, 2:3], self.log_norm[:, None]], axis=1),
                dtype=np.float32)
        return self._packed

    @classmethod
    def empty(cls, n_leaves: int) -> "Modes":
        return cls(np.zeros(n_leaves + 1, dtype=np.int64), np.zeros((0, 3), np.float32),
                   np.zeros((0, 3, 3), np.float32), np.zeros(0, np.float32), np.zeros((0, 3), np.uint8),
                   np.zeros(0, np.int32))

    @property
    def n_leaves(self) -> int:
        return len(self.start) - 1

    def per_leaf(self) -> np.ndarray:
        return np.diff(self.start)


# ----------------------------------------------------------------- reservoirs


@nb.njit(cache=True)
def _reservoir_insert(leaf_ids, pos, colour, u, res_pos, res_col, seen, dirty):
    capacity = res_pos.shape[1]
    for i in range(leaf_ids.shape[0]):
        leaf = leaf_ids[i]
        s = seen[leaf]
        if s < capacity:
            slot = s
        else:
            # Algorithm R: the (s+1)-th example replaces a uniform slot of
            # 0..s, i.e. it is kept with probability capacity / (s + 1).
            slot = np.int64(u[i] * (s + 1))
            if slot > s:  # u < 1 always; guards rounding at the top end
                slot = s
        if slot < capacity:
            for c in range(3):
                res_pos[leaf, slot, c] = pos[i, c]
                res_col[leaf, slot, c] = colour[i, c]
            dirty[leaf] = True
        seen[leaf] = s + 1


class Reservoirs:
    """Per-leaf example reservoirs with reservoir sampling.

    positions: (n_leaves, capacity, 3) float32 world metres; colours:
    (n_leaves, capacity, 3) uint8; seen: (n_leaves,) int64 examples offered;
    dirty: (n_leaves,) bool, leaves changed since their modes were computed.
    """

    def __init__(self, n_leaves: int, capacity: int = 1024):
        if n_leaves < 1 or capacity < 1:
            raise ValueError(f"Reservoirs: need n_leaves >= 1 and capacity >= 1, got {n_leaves}, {capacity}")
        self.capacity = int(capacity)
        self.positions = np.zeros((n_leaves, capacity, 3), dtype=np.float32)
        self.colours = np.zeros((n_leaves, capacity, 3), dtype=np.uint8)
        self.seen = np.zeros(n_leaves, dtype=np.int64)
        self.dirty = np.zeros(n_leaves, dtype=bool)

    @property
    def n_leaves(self) -> int:
        return len(self.seen)

    @property
    def fill(self) -> np.ndarray:
        """(n_leaves,) int64 filled slots."""
        return np.minimum(self.seen, self.capacity)

    def add(self, leaf_ids: np.ndarray, positions: np.ndarray, colours: np.ndarray, rng: np.random.Generator) -> None:
        """Offer examples in order: leaf_ids (N,) int, positions (N, 3) world metres, colours (N, 3) uint8."""
        leaf_ids = np.ascontiguousarray(leaf_ids, dtype=np.int64).ravel()
        positions = np.ascontiguousarray(positions, dtype=np.float32)
        colours = np.ascontiguousarray(colours, dtype=np.uint8)
        n = len(leaf_ids)
        if positions.shape != (n, 3) or colours.shape != (n, 3):
            raise ValueError(f"Reservoirs.add: expected ({n}, 3) positions and colours, got "
                             f"{positions.shape}, {colours.shape}")
        if n and (leaf_ids.min() < 0 or leaf_ids.max() >= self.n_leaves):
            raise ValueError(f"Reservoirs.add: leaf index outside 0..{self.n_leaves - 1}")
        if not np.all(np.isfinite(positions)):
            raise ValueError("Reservoirs.add: positions must be finite")
        u = rng.random(n)
        _reservoir_insert(leaf_ids, positions, colours, u, self.positions, self.colours, self.seen, self.dirty)

    def nbytes_used(self) -> int:
        """Bytes of reservoir slots actually written (what the lazily mapped arrays occupy)."""
        return int(self.fill.sum()) * (3 * 4 + 3) + self.seen.nbytes + self.dirty.nbytes


# ------------------------------------------------------ really quick shift


@nb.njit(cache=True, fastmath=True)
def _rqs_leaf(pts, cols, n, sigma, tau, min_size, max_modes, kernel_lut, x, y, z, dens, rank, parent,
              root, size, label, acc_mean, acc_col, acc_cov, cnt, o_mean, o_icov, o_lognorm, o_col, o_cnt):
    """Modes of one reservoir (its first n points); writes up to max_modes rows, returns their number.

    Density: sum of Gaussian kernels exp(-d^2 / (2 sigma^2)) over the leaf's
    points, truncated at 4 sigma (a dropped term is < 3.4e-4, against the
    point's own 1). Links: each point to its nearest point of higher density
    (ties: earlier in the density order) closer than tau. Points are sorted
    by x first, so both sums only scan the x-window that can hold a partner
    (|dx| < 4 sigma, |dx| < tau): the same pairs as the full O(n^2) loops.
    The arrays from ``x`` to ``cnt`` are caller-provided, capacity-sized
    scratch, so a leaf costs its pair work and not allocation.
    """
    if n < min_size:
        return 0
    ox = np.argsort(pts[:n, 0], kind="mergesort")
    for i in range(n):
        x[i] = pts[ox[i], 0]
        y[i] = pts[ox[i], 1]
        z[i] = pts[ox[i], 2]
        dens[i] = 1.0
    # Kernel exp(-u), u = d^2 / (2 sigma^2) in [0, 8], read from a table with
    # linear interpolation: ~2x faster than libm's exp here, error < 1e-6.
    n_bins = kernel_lut.shape[0] - 2
    scale = np.float32(n_bins / 8.0 / (2.0 * sigma * sigma))
    cut = np.float32(4.0 * sigma)
    cut2 = cut * cut
    for i in range(n):
        xi = x[i]
        yi = y[i]
        zi = z[i]
        acc = 0.0
        for j in range(i + 1, n):
            dx = x[j] - xi
            if dx >= cut:
                break
            d2 = dx * dx + (y[j] - yi) * (y[j] - yi) + (z[j] - zi) * (z[j] - zi)
            if d2 < cut2:
                u = d2 * scale
                b = int(u)
                k = kernel_lut[b] + (kernel_lut[b + 1] - kernel_lut[b]) * (u - b)
                acc += k
                dens[j] += k
        dens[i] += acc
    # Density order (descending; ties by x order): a point may only link to
    # points earlier in it, so the links can never cycle.
    order = np.argsort(-dens[:n], kind="mergesort")
    for r in range(n):
        rank[order[r]] = r
    tau_f = np.float32(tau)
    tau2 = tau_f * tau_f
    for i in range(n):
        xi = x[i]
        yi = y[i]
        zi = z[i]
        ri = rank[i]
        best = tau2
        par = i
        j = i - 1
        while j >= 0 and xi - x[j] < tau_f:
            if rank[j] < ri:
                d2 = (x[j] - xi) * (x[j] - xi) + (y[j] - yi) * (y[j] - yi) + (z[j] - zi) * (z[j] - zi)
                if d2 < best or (d2 == best and par != i and rank[j] < rank[par]):
                    best = d2
                    par = j
            j -= 1
        j = i + 1
        while j < n and x[j] - xi < tau_f:
            if rank[j] < ri:
                d2 = (x[j] - xi) * (x[j] - xi) + (y[j] - yi) * (y[j] - yi) + (z[j] - zi) * (z[j] - zi)
                if d2 < best or (d2 == best and par != i and rank[j] < rank[par]):
                    best = d2
                    par = j
            j += 1
        parent[i] = par
    for r in range(n):  # parents come first in density order: their roots are final
        i = order[r]
        root[i] = i if parent[i] == i else root[parent[i]]
    for i in range(n):
        size[i] = 0
        label[i] = -1
    for i in range(n):
        size[root[i]] += 1
    n_roots = 0
    for i in range(n):
        if size[i] >= min_size:
            n_roots += 1
    if n_roots == 0:
        return 0
    roots = np.empty(n_roots, dtype=np.int64)
    k = 0
    for i in range(n):
        if size[i] >= min_size:
            roots[k] = i
            k += 1
    # Largest first; equal sizes keep root order, so the result is deterministic.
    ranked = roots[np.argsort(-size[roots], kind="mergesort")]
    m = min(n_roots, max_modes)
    for k in range(m):
        label[ranked[k]] = k
        cnt[k] = 0
        for a in range(3):
            acc_mean[k, a] = 0.0
            acc_col[k, a] = 0.0
            for b in range(3):
                acc_cov[k, a, b] = 0.0
    for i in range(n):
        k = label[root[i]]
        if k >= 0:
            cnt[k] += 1
            for a in range(3):
                acc_mean[k, a] += pts[ox[i], a]
                acc_col[k, a] += cols[ox[i], a]
    for k in range(m):
        for a in range(3):
            acc_mean[k, a] /= cnt[k]
    for i in range(n):
        k = label[root[i]]
        if k >= 0:
            for a in range(3):
                da = pts[ox[i], a] - acc_mean[k, a]
                for b in range(a, 3):
                    acc_cov[k, a, b] += da * (pts[ox[i], b] - acc_mean[k, b])
    for k in range(m):
        # Covariance (biased, as the original), regularised, inverted in closed form.
        c00 = acc_cov[k, 0, 0] / cnt[k] + COV_REGULARISER
        c01 = acc_cov[k, 0, 1] / cnt[k]
        c02 = acc_cov[k, 0, 2] / cnt[k]
        c11 = acc_cov[k, 1, 1] / cnt[k] + COV_REGULARISER
        c12 = acc_cov[k, 1, 2] / cnt[k]
        c22 = acc_cov[k, 2, 2] / cnt[k] + COV_REGULARISER
        a00 = c11 * c22 - c12 * c12
        a01 = c02 * c12 - c01 * c22
        a02 = c01 * c12 - c02 * c11
        a11 = c00 * c22 - c02 * c02
        a12 = c01 * c02 - c00 * c12
        a22 = c00 * c11 - c01 * c01
        det = c00 * a00 + c01 * a01 + c02 * a02
        if not det > 0.0:  # cannot happen for a regularised covariance; keep the mode out if it does
            det = COV_REGULARISER ** 3
            a00 = a11 = a22 = COV_REGULARISER ** 2
            a01 = a02 = a12 = 0.0
        o_icov[k, 0, 0] = a00 / det
        o_icov[k, 0, 1] = a01 / det
        o_icov[k, 0, 2] = a02 / det
        o_icov[k, 1, 0] = a01 / det
        o_icov[k, 1, 1] = a11 / det
        o_icov[k, 1, 2] = a12 / det
        o_icov[k, 2, 0] = a02 / det
        o_icov[k, 2, 1] = a12 / det
        o_icov[k, 2, 2] = a22 / det
        o_lognorm[k] = -0.5 * (3.0 * math.log(2.0 * math.pi) + math.log(det))
        o_cnt[k] = cnt[k]
        for a in range(3):
            o_mean[k, a] = acc_mean[k, a]
            o_col[k, a] = min(255, max(0, int(acc_col[k, a] / cnt[k] + 0.5)))
    return m


@nb.njit(cache=True, parallel=True)
def _rqs_leaves(leaves, res_pos, res_col, fill, sigma, tau, min_size, max_modes, kernel_lut,
                o_mean, o_icov, o_lognorm, o_col, o_cnt, o_n):
    n_leaves = leaves.shape[0]
    cap = res_pos.shape[1]
    n_blocks = min(n_leaves, 64)
    for blk in nb.prange(n_blocks):
        x = np.empty(cap, dtype=np.float32)
        y = np.empty(cap, dtype=np.float32)
        z = np.empty(cap, dtype=np.float32)
        dens = np.empty(cap)
        rank = np.empty(cap, dtype=np.int64)
        parent = np.empty(cap, dtype=np.int64)
        root = np.empty(cap, dtype=np.int64)
        size = np.empty(cap, dtype=np.int64)
        label = np.empty(cap, dtype=np.int64)
        acc_mean = np.empty((max_modes, 3))
        acc_col = np.empty((max_modes, 3))
        acc_cov = np.empty((max_modes, 3, 3))
        cnt = np.empty(max_modes, dtype=np.int64)
        # Interleaved assignment spreads the (few, costly) full leaves over the blocks.
        for q in range(blk, n_leaves, n_blocks):
            leaf = leaves[q]
            o_n[q] = _rqs_leaf(res_pos[leaf], res_col[leaf], fill[leaf], sigma, tau, min_size, max_modes, kernel_lut,
                               x, y, z, dens, rank, parent, root, size, label, acc_mean, acc_col, acc_cov,
                               cnt, o_mean[q], o_icov[q], o_lognorm[q], o_col[q], o_cnt[q])


def compute_modes(reservoirs: Reservoirs, leaves: np.ndarray, config: ModeConfig,
                  chunk: int = 4096) -> tuple[np.ndarray, list[np.ndarray]]:
    """Modes of the given leaves, in parallel over leaves.

    Returns (counts (len(leaves),) int64, [mean (M, 3), inv_cov (M, 3, 3),
    log_norm (M,), colour (M, 3) uint8, count (M,)]) with the M modes of all
    given leaves concatenated in leaf order, each leaf's largest first.
    ``chunk`` bounds the temporary per-leaf output buffers.
    """
    leaves = np.ascontiguousarray(leaves, dtype=np.int64)
    fill = reservoirs.fill
    counts = np.zeros(len(leaves), dtype=np.int64)
    parts: list[list[np.ndarray]] = [[], [], [], [], []]
    mm = config.max_modes
    for s in range(0, len(leaves), chunk):
        lv = leaves[s:s + chunk]
        q = len(lv)
        o = [np.zeros((q, mm, 3), np.float32), np.zeros((q, mm, 3, 3), np.float32), np.zeros((q, mm), np.float32),
             np.zeros((q, mm, 3), np.uint8), np.zeros((q, mm), np.int32)]
        o_n = np.zeros(q, dtype=np.int64)
        _rqs_leaves(lv, reservoirs.positions, reservoirs.colours, fill, config.sigma, config.tau,
                    config.min_cluster_size, mm, _KERNEL_LUT, *o, o_n)
        counts[s:s + q] = o_n
        sel = np.arange(mm)[None, :] < o_n[:, None]
        for p, arr in zip(parts, o):
            p.append(arr[sel])
    cat = [np.concatenate(p) if p else np.zeros((0,) + shp, dt) for p, shp, dt in
           zip(parts, [(3,), (3, 3), (), (3,), ()], [np.float32, np.float32, np.float32, np.uint8, np.int32])]
    return counts, cat


def update_modes(modes: Modes, reservoirs: Reservoirs, config: ModeConfig) -> Modes:
    """Recluster the dirty leaves and return the merged CSR modes; clears the dirty flags."""
    dirty = np.nonzero(reservoirs.dirty)[0]
    if len(dirty) == 0:
        return modes
    new_counts, new = compute_modes(reservoirs, dirty, config)
    counts = modes.per_leaf().copy()
    counts[dirty] = new_counts
    start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    total = int(start[-1])
    out = [np.zeros((total, 3), np.float32), np.zeros((total, 3, 3), np.float32), np.zeros(total, np.float32),
           np.zeros((total, 3), np.uint8), np.zeros(total, np.int32)]
    old = [modes.mean, modes.inv_cov, modes.log_norm, modes.colour, modes.count]
    keep = np.ones(reservoirs.n_leaves, dtype=bool)
    keep[dirty] = False
    # Scatter rows with index arrays: old rows of clean leaves, new rows of dirty ones.
    old_leaf = np.repeat(np.arange(modes.n_leaves), modes.per_leaf())
    old_rank = np.arange(len(old_leaf)) - modes.start[old_leaf] if len(old_leaf) else np.zeros(0, np.int64)
    take = keep[old_leaf] if len(old_leaf) else np.zeros(0, bool)
    dst_old = start[old_leaf[take]] + old_rank[take]
    new_leaf = np.repeat(dirty, new_counts)
    new_rank = np.arange(len(new_leaf)) - np.repeat(np.concatenate([[0], np.cumsum(new_counts)[:-1]]), new_counts)
    dst_new = start[new_leaf] + new_rank
    for o, a, b in zip(out, old, new):
        o[dst_old] = a[take]
        o[dst_new] = b
    reservoirs.dirty[:] = False
    return Modes(start, *out)


# ------------------------------------------------------------ pixel predictions


@nb.njit(cache=True, parallel=True)
def _pixel_modes(leaf_ids, start, count, max_k, out, out_n):
    n, t = leaf_ids.shape
    for i in nb.prange(n):
        head = np.empty(t, dtype=np.int64)
        for j in range(t):
            head[j] = start[leaf_ids[i, j]]
        k = 0
        while k < max_k:
            # Greedy merge of the trees' lists (each sorted by size): take the
            # largest remaining mode of any tree, as the original does.
            best = -1
            bj = -1
            for j in range(t):
                if head[j] < start[leaf_ids[i, j] + 1]:
                    c = count[head[j]]
                    if c > best:
                        best = c
                        bj = j
            if bj < 0:
                break
            out[i, k] = head[bj]
            head[bj] += 1
            k += 1
        out_n[i] = k


def pixel_modes(leaf_ids: np.ndarray, modes: Modes, max_per_pixel: int = 50) -> tuple[np.ndarray, np.ndarray]:
    """Candidate modes of each keypoint from its leaves in all trees.

    leaf_ids: (N, T) global leaf indices. Returns (N, max_per_pixel) int32
    mode indices (-1 padded) and (N,) int32 counts, largest modes first.
    """
    if max_per_pixel < 1:
        raise ValueError(f"max_per_pixel must be >= 1, got {max_per_pixel}")
    leaf_ids = np.ascontiguousarray(leaf_ids, dtype=np.int64)
    out = np.full((len(leaf_ids), max_per_pixel), -1, dtype=np.int32)
    out_n = np.zeros(len(leaf_ids), dtype=np.int32)
    if len(leaf_ids):
        _pixel_modes(leaf_ids, modes.start, modes.count, max_per_pixel, out, out_n)
    return out, out_n
