"""Coloured-ICP kernels (numba): hashed neighbour grids, voxel averages, normals and intensity gradients,
the linearised joint geometric/photometric residual, and one Gauss-Newton scale as Open3D runs it."""

from __future__ import annotations

import math

import numba as nb
import numpy as np



# Cell indices (ix, iy, iz) are packed into one int64 key, 21 bits each after
# an offset; keys live in an open-addressing table (linear probing). Points
# are bounded by clouds.MAX_RANGE_M and cells are >= 1 mm, so indices fit.

_KEY_OFFSET = 1 << 20
_EMPTY = -1


@nb.njit(cache=True, inline="always")
def _pack(ix, iy, iz):
    return ((ix + _KEY_OFFSET) << 42) | ((iy + _KEY_OFFSET) << 21) | (iz + _KEY_OFFSET)


@nb.njit(cache=True, inline="always")
def _slot(key, mask):
    # MurmurHash3's 64-bit finaliser (wrapping int64 arithmetic): every key bit reaches the low
    # bits the mask keeps, so cells differing only in x or y do not collide.
    h = key ^ (key >> 33)
    h *= np.int64(-49064778989728563)  # 0xff51afd7ed558ccd
    h ^= h >> 33
    h *= np.int64(-4265267296055464877)  # 0xc4ceb9fe1a85ec53
    h ^= h >> 33
    return h & mask


@nb.njit(cache=True)
def _new_table(n):
    cap = 16
    while cap < 2 * n:
        cap *= 2
    return np.full(cap, _EMPTY, np.int64), np.empty(cap, np.int64)


@nb.njit(cache=True, inline="always")
def _insert(keys, values, key, value):
    """The value stored under ``key``, inserting ``value`` when absent; and whether it was inserted."""
    mask = len(keys) - 1
    s = _slot(key, mask)
    while True:
        k = keys[s]
        if k == key:
            return values[s], False
        if k == _EMPTY:
            keys[s] = key
            values[s] = value
            return value, True
        s = (s + 1) & mask


@nb.njit(cache=True, inline="always")
def _lookup(keys, values, key):
    mask = len(keys) - 1
    s = _slot(key, mask)
    while True:
        k = keys[s]
        if k == key:
            return values[s]
        if k == _EMPTY:
            return -1
        s = (s + 1) & mask


@nb.njit(cache=True)
def _voxel_down(points, colors, voxel):
    """Open3D's ``voxel_down_sample``: mean point and colour per voxel of a grid whose corner is
    half a voxel below the cloud's minimum. Voxels come out in first-seen order."""
    n = len(points)
    lo = np.empty(3)
    for a in range(3):
        lo[a] = points[0, a] if n else 0.0
    for i in range(n):
        for a in range(3):
            lo[a] = min(lo[a], points[i, a])
    for a in range(3):
        lo[a] -= 0.5 * voxel
    keys, values = _new_table(n)
    vid = np.empty(n, np.int64)
    m = 0
    for i in range(n):
        key = _pack(np.int64(math.floor((points[i, 0] - lo[0]) / voxel)),
                    np.int64(math.floor((points[i, 1] - lo[1]) / voxel)),
                    np.int64(math.floor((points[i, 2] - lo[2]) / voxel)))
        v, new = _insert(keys, values, key, m)
        if new:
            m += 1
        vid[i] = v
    psum = np.zeros((m, 3))
    csum = np.zeros((m, 3))
    count = np.zeros(m)
    for i in range(n):
        v = vid[i]
        count[v] += 1.0
        for a in range(3):
            psum[v, a] += points[i, a]
            csum[v, a] += colors[i, a]
    for v in range(m):
        for a in range(3):
            psum[v, a] /= count[v]
            csum[v, a] /= count[v]
    return psum, csum


@nb.njit(cache=True)
def _grid(points, cell):
    """Points bucketed by cell (CSR): hash table key -> cell id, ``start`` (cells + 1,), ``order`` (N,)."""
    n = len(points)
    keys, values = _new_table(n)
    cid = np.empty(n, np.int64)
    m = 0
    for i in range(n):
        key = _pack(np.int64(math.floor(points[i, 0] / cell)), np.int64(math.floor(points[i, 1] / cell)),
                    np.int64(math.floor(points[i, 2] / cell)))
        c, new = _insert(keys, values, key, m)
        if new:
            m += 1
        cid[i] = c
    start = np.zeros(m + 1, np.int64)
    for i in range(n):
        start[cid[i] + 1] += 1
    for c in range(m):
        start[c + 1] += start[c]
    fill = start[:m].copy()
    order = np.empty(n, np.int64)
    for i in range(n):
        order[fill[cid[i]]] = i
        fill[cid[i]] += 1
    return keys, values, start, order


@nb.njit(cache=True)
def _neighbours(q0, q1, q2, points, keys, values, start, order, cell, radius, out_idx, out_d2):
    """Points within ``radius`` of q (cell >= 2 radius, so at most 2 cells per axis); returns the count."""
    r2 = radius * radius
    k = 0
    for ix in range(np.int64(math.floor((q0 - radius) / cell)), np.int64(math.floor((q0 + radius) / cell)) + 1):
        for iy in range(np.int64(math.floor((q1 - radius) / cell)), np.int64(math.floor((q1 + radius) / cell)) + 1):
            for iz in range(np.int64(math.floor((q2 - radius) / cell)),
                            np.int64(math.floor((q2 + radius) / cell)) + 1):
                c = _lookup(keys, values, _pack(ix, iy, iz))
                if c < 0:
                    continue
                for j in range(start[c], start[c + 1]):
                    p = order[j]
                    d0 = points[p, 0] - q0
                    d1 = points[p, 1] - q1
                    d2 = points[p, 2] - q2
                    d = d0 * d0 + d1 * d1 + d2 * d2
                    if d < r2:
                        out_idx[k] = p
                        out_d2[k] = d
                        k += 1
    return k


@nb.njit(cache=True, inline="always")
def _nearest(q0, q1, q2, points, keys, values, start, order, cell, radius):
    """Index of the nearest point strictly within ``radius`` of q, or -1; and its squared distance."""
    best = -1
    best_d = radius * radius
    for ix in range(np.int64(math.floor((q0 - radius) / cell)), np.int64(math.floor((q0 + radius) / cell)) + 1):
        for iy in range(np.int64(math.floor((q1 - radius) / cell)), np.int64(math.floor((q1 + radius) / cell)) + 1):
            for iz in range(np.int64(math.floor((q2 - radius) / cell)),
                            np.int64(math.floor((q2 + radius) / cell)) + 1):
                c = _lookup(keys, values, _pack(ix, iy, iz))
                if c < 0:
                    continue
                for j in range(start[c], start[c + 1]):
                    p = order[j]
                    d0 = points[p, 0] - q0
                    d1 = points[p, 1] - q1
                    d2 = points[p, 2] - q2
                    d = d0 * d0 + d1 * d1 + d2 * d2
                    if d < best_d:
                        best_d = d
                        best = p
    return best, best_d


@nb.njit(cache=True)
def _keep_nearest(idx, d2, k, max_nn):
    """Reorder so the ``max_nn`` nearest of the first ``k`` candidates come first; returns the kept count."""
    if k <= max_nn:
        return k
    o = np.argsort(d2[:k])[:max_nn]
    sel = idx[:k][o].copy()
    idx[:max_nn] = sel
    return max_nn


@nb.njit(cache=True, inline="always")
def _cross_norm2(a0, a1, a2, b0, b1, b2):
    x0, x1, x2 = a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0
    return x0, x1, x2, x0 * x0 + x1 * x1 + x2 * x2


@nb.njit(cache=True)
def _smallest_eigenvector(c00, c01, c02, c11, c12, c22):
    """Unit eigenvector of the smallest eigenvalue of a symmetric 3x3 matrix; (0, 0, 0) if undefined.

    Eigenvalue in closed form (trigonometric solution of the characteristic
    cubic), eigenvector as the longest cross product of two rows of A - lambda I.
    """
    scale = max(abs(c00), abs(c01), abs(c02), abs(c11), abs(c12), abs(c22))
    if scale <= 0.0:
        return 0.0, 0.0, 0.0
    a00, a01, a02, a11, a12, a22 = c00 / scale, c01 / scale, c02 / scale, c11 / scale, c12 / scale, c22 / scale
    q = (a00 + a11 + a22) / 3.0
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p2 = (b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * (a01 * a01 + a02 * a02 + a12 * a12)) / 6.0
    if p2 <= 1e-30:
        return 0.0, 0.0, 0.0  # a multiple of the identity: no preferred direction
    p = math.sqrt(p2)
    det = b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02) + a02 * (a01 * a12 - b11 * a02)
    half = min(1.0, max(-1.0, det / (2.0 * p * p2)))
    lam = q + 2.0 * p * math.cos(math.acos(half) / 3.0 + 2.0 * math.pi / 3.0)  # the smallest root
    r00, r11, r22 = a00 - lam, a11 - lam, a22 - lam
    x0, x1, x2, best = _cross_norm2(r00, a01, a02, a01, r11, a12)
    y0, y1, y2, n2 = _cross_norm2(r00, a01, a02, a02, a12, r22)
    if n2 > best:
        x0, x1, x2, best = y0, y1, y2, n2
    y0, y1, y2, n2 = _cross_norm2(a01, r11, a12, a02, a12, r22)
    if n2 > best:
        x0, x1, x2, best = y0, y1, y2, n2
    if best <= 0.0:
        return 0.0, 0.0, 0.0
    inv = 1.0 / math.sqrt(best)
    return x0 * inv, x1 * inv, x2 * inv


@nb.njit(cache=True)
def _point_features(i, points, intensity, fgrid, normal_radius, normal_nn, ggrid, grad_radius, grad_nn, idx, d2,
                    normals, grads):
    """Normal and intensity gradient of target point i, written into ``normals[i]`` and ``grads[i]``.

    Normal: PCA of the ``normal_nn`` nearest points within ``normal_radius``
    ((0, 0, 1) when fewer than 3), as Open3D's ``EstimateNormals``. Gradient:
    least squares over the ``grad_nn`` nearest within ``grad_radius`` of the
    intensity differences against the neighbours' offsets projected on the
    tangent plane, plus the orthogonality constraint row (k - 1) * normal
    (0 when fewer than 4 neighbours), as Open3D's ``InitializePointCloudForColoredICP``.
    ``fgrid`` / ``ggrid`` are ``_grid`` tables with cells of twice each radius; idx and d2 are scratch.
    """
    fk, fv, fs, fo = fgrid
    q0, q1, q2 = points[i, 0], points[i, 1], points[i, 2]
    k = _neighbours(q0, q1, q2, points, fk, fv, fs, fo, 2.0 * normal_radius, normal_radius, idx, d2)
    k = _keep_nearest(idx, d2, k, normal_nn)
    n0, n1, n2 = 0.0, 0.0, 0.0
    if k >= 3:
        s0 = s1 = s2 = s00 = s01 = s02 = s11 = s12 = s22 = 0.0
        for j in range(k):
            p = idx[j]
            x, y, z = points[p, 0], points[p, 1], points[p, 2]
            s0 += x
            s1 += y
            s2 += z
            s00 += x * x
            s01 += x * y
            s02 += x * z
            s11 += y * y
            s12 += y * z
            s22 += z * z
        m0, m1, m2 = s0 / k, s1 / k, s2 / k
        n0, n1, n2 = _smallest_eigenvector(s00 / k - m0 * m0, s01 / k - m0 * m1, s02 / k - m0 * m2,
                                           s11 / k - m1 * m1, s12 / k - m1 * m2, s22 / k - m2 * m2)
    if n0 == 0.0 and n1 == 0.0 and n2 == 0.0:
        n2 = 1.0
    normals[i, 0], normals[i, 1], normals[i, 2] = n0, n1, n2
    grads[i, 0], grads[i, 1], grads[i, 2] = 0.0, 0.0, 0.0
    if not (normal_radius == grad_radius and normal_nn == grad_nn):
        gk, gv, gs, go = ggrid
        k = _neighbours(q0, q1, q2, points, gk, gv, gs, go, 2.0 * grad_radius, grad_radius, idx, d2)
        k = _keep_nearest(idx, d2, k, grad_nn)
    if k < 4:
        return
    # normal equations A^T A x = A^T b, symmetric: six distinct entries
    m00 = m01 = m02 = m11 = m12 = m22 = 0.0
    v0 = v1 = v2 = 0.0
    for j in range(k):
        p = idx[j]
        if p == i:
            continue
        e0, e1, e2 = points[p, 0] - q0, points[p, 1] - q1, points[p, 2] - q2
        dn = e0 * n0 + e1 * n1 + e2 * n2
        a0, a1, a2 = e0 - dn * n0, e1 - dn * n1, e2 - dn * n2  # neighbour offset in the tangent plane
        b = intensity[p] - intensity[i]
        m00 += a0 * a0
        m01 += a0 * a1
        m02 += a0 * a2
        m11 += a1 * a1
        m12 += a1 * a2
        m22 += a2 * a2
        v0 += a0 * b
        v1 += a1 * b
        v2 += a2 * b
    w2 = float(k - 1) ** 2
    m00 += w2 * n0 * n0
    m01 += w2 * n0 * n1
    m02 += w2 * n0 * n2
    m11 += w2 * n1 * n1
    m12 += w2 * n1 * n2
    m22 += w2 * n2 * n2
    c00 = m11 * m22 - m12 * m12
    c01 = m02 * m12 - m01 * m22
    c02 = m01 * m12 - m02 * m11
    det = m00 * c00 + m01 * c01 + m02 * c02
    if not abs(det) > 1e-300:
        return  # degenerate neighbourhood: no gradient
    c11 = m00 * m22 - m02 * m02
    c12 = m01 * m02 - m00 * m12
    c22 = m00 * m11 - m01 * m01
    g0 = (c00 * v0 + c01 * v1 + c02 * v2) / det
    g1 = (c01 * v0 + c11 * v1 + c12 * v2) / det
    g2 = (c02 * v0 + c12 * v1 + c22 * v2) / det
    if math.isfinite(g0) and math.isfinite(g1) and math.isfinite(g2):
        grads[i, 0], grads[i, 1], grads[i, 2] = g0, g1, g2


@nb.njit(cache=True)
def _linearise(src, src_int, T, tgt, tgt_int, cgrid, max_dist, features, lambda_geometric):
    """Correspondences of the source moved by T (nearest target point within ``max_dist``) and the
    Gauss-Newton system of the coloured-ICP residuals over them (Park et al. 2017, Open3D's form).

    ``cgrid``: ``_grid`` of the target with cells of 2 x max_dist. ``features`` holds the target's
    normals and gradients, computed on a point's first correspondence (``_point_features``: the
    same values as computing all up front, for the points that are ever matched).
    Returns JTJ (6, 6), JTr (6,), the correspondence count and the sum of their squared distances.
    The unknowns are (rx, ry, rz, tx, ty, tz) of a small motion applied after T.
    """
    keys, values, start, order = cgrid
    cell = 2.0 * max_dist
    (done, tgt_n, tgt_g, fgrid, normal_radius, normal_nn, ggrid, grad_radius, grad_nn, idx, d2) = features
    sg = math.sqrt(lambda_geometric)
    sp = math.sqrt(1.0 - lambda_geometric)
    jtj = np.zeros((6, 6))
    jtr = np.zeros(6)
    j = np.empty(6)
    n_corr = 0
    err2 = 0.0
    for i in range(len(src)):
        x, y, z = src[i, 0], src[i, 1], src[i, 2]
        v0 = T[0, 0] * x + T[0, 1] * y + T[0, 2] * z + T[0, 3]
        v1 = T[1, 0] * x + T[1, 1] * y + T[1, 2] * z + T[1, 3]
        v2 = T[2, 0] * x + T[2, 1] * y + T[2, 2] * z + T[2, 3]
        t, d = _nearest(v0, v1, v2, tgt, keys, values, start, order, cell, max_dist)
        if t < 0:
            continue
        n_corr += 1
        err2 += d
        if not done[t]:
            _point_features(t, tgt, tgt_int, fgrid, normal_radius, normal_nn, ggrid, grad_radius, grad_nn, idx, d2,
                            tgt_n, tgt_g)
            done[t] = True
        n0, n1, n2 = tgt_n[t, 0], tgt_n[t, 1], tgt_n[t, 2]
        e0, e1, e2 = v0 - tgt[t, 0], v1 - tgt[t, 1], v2 - tgt[t, 2]
        dn = e0 * n0 + e1 * n1 + e2 * n2
        # geometric: point-to-plane
        j[0] = sg * (v1 * n2 - v2 * n1)
        j[1] = sg * (v2 * n0 - v0 * n2)
        j[2] = sg * (v0 * n1 - v1 * n0)
        j[3] = sg * n0
        j[4] = sg * n1
        j[5] = sg * n2
        r = sg * dn
        for a in range(6):
            jtr[a] += j[a] * r
            for b in range(a, 6):
                jtj[a, b] += j[a] * j[b]
        # photometric: source intensity against the target's tangent-plane intensity model
        g0, g1, g2 = tgt_g[t, 0], tgt_g[t, 1], tgt_g[t, 2]
        p0, p1, p2 = e0 - dn * n0, e1 - dn * n1, e2 - dn * n2  # (vs projected) - vt
        predicted = g0 * p0 + g1 * p1 + g2 * p2 + tgt_int[t]
        gn = g0 * n0 + g1 * n1 + g2 * n2
        m0, m1, m2 = -(g0 - gn * n0), -(g1 - gn * n1), -(g2 - gn * n2)  # -(I - n n^T) g
        j[0] = sp * (v1 * m2 - v2 * m1)
        j[1] = sp * (v2 * m0 - v0 * m2)
        j[2] = sp * (v0 * m1 - v1 * m0)
        j[3] = sp * m0
        j[4] = sp * m1
        j[5] = sp * m2
        r = sp * (src_int[i] - predicted)
        for a in range(6):
            jtr[a] += j[a] * r
            for b in range(a, 6):
                jtj[a, b] += j[a] * j[b]
    for a in range(6):
        for b in range(a):
            jtj[a, b] = jtj[b, a]
    return jtj, jtr, n_corr, err2


@nb.njit(cache=True)
def _matched_share(query, T, base, radius):
    """Share of the ``query`` points that, moved by T, have a ``base`` point strictly within ``radius``."""
    if len(query) == 0:
        return 0.0
    keys, values, start, order = _grid(base, 2.0 * radius)
    hit = 0
    for i in range(len(query)):
        x, y, z = query[i, 0], query[i, 1], query[i, 2]
        v0 = T[0, 0] * x + T[0, 1] * y + T[0, 2] * z + T[0, 3]
        v1 = T[1, 0] * x + T[1, 1] * y + T[1, 2] * z + T[1, 3]
        v2 = T[2, 0] * x + T[2, 1] * y + T[2, 2] * z + T[2, 3]
        j, _ = _nearest(v0, v1, v2, base, keys, values, start, order, 2.0 * radius, radius)
        if j >= 0:
            hit += 1
    return hit / len(query)


@nb.njit(cache=True)
def _solve6(a, b):
    """Solve the symmetric 6x6 system a x = b by Gaussian elimination with partial pivoting.

    A pivot below 1e-12 of the largest diagonal entry (a degenerate system, such as a single
    plane) leaves that unknown at 0 instead of blowing the step up.
    """
    m = a.copy()
    x = b.copy()
    n = 6
    tol = 1e-12 * max(1e-300, np.max(np.abs(np.diag(a))))
    perm_ok = np.ones(n, np.bool_)
    for c in range(n):
        p = c
        for r in range(c + 1, n):
            if abs(m[r, c]) > abs(m[p, c]):
                p = r
        if p != c:
            for k in range(n):
                m[c, k], m[p, k] = m[p, k], m[c, k]
            x[c], x[p] = x[p], x[c]
        if abs(m[c, c]) <= tol:
            perm_ok[c] = False
            continue
        for r in range(c + 1, n):
            f = m[r, c] / m[c, c]
            if f != 0.0:
                for k in range(c, n):
                    m[r, k] -= f * m[c, k]
                x[r] -= f * x[c]
    out = np.zeros(n)
    for c in range(n - 1, -1, -1):
        if not perm_ok[c]:
            continue
        acc = x[c]
        for k in range(c + 1, n):
            acc -= m[c, k] * out[k]
        out[c] = acc / m[c, c]
    return out


@nb.njit(cache=True)
def _motion(x):
    """(rx, ry, rz, tx, ty, tz) -> 4x4 with R = Rz(rz) Ry(ry) Rx(rx) (Open3D's TransformVector6dToMatrix4d)."""
    cx, sx = math.cos(x[0]), math.sin(x[0])
    cy, sy = math.cos(x[1]), math.sin(x[1])
    cz, sz = math.cos(x[2]), math.sin(x[2])
    out = np.eye(4)
    out[0, 0] = cz * cy
    out[0, 1] = cz * sy * sx - sz * cx
    out[0, 2] = cz * sy * cx + sz * sx
    out[1, 0] = sz * cy
    out[1, 1] = sz * sy * sx + cz * cx
    out[1, 2] = sz * sy * cx - cz * sx
    out[2, 0] = -sy
    out[2, 1] = cy * sx
    out[2, 2] = cy * cx
    out[0, 3], out[1, 3], out[2, 3] = x[3], x[4], x[5]
    return out


@nb.njit(cache=True)
def _register_scale(T, s_pts, s_col, t_pts, t_col, voxel, iterations, normal_radius, normal_nn, lambda_geometric,
                    relative_fitness, relative_rmse):
    """One scale of coloured ICP from T, as Open3D's ``RegistrationColoredICP`` runs it.

    Returns (T, status): status 0 = done, 1 = an empty cloud or no correspondences to
    estimate a step from (Open3D raises there), 2 = a non-finite step.
    """
    if len(s_pts) == 0 or len(t_pts) == 0:
        return T, 1
    s_int = (s_col[:, 0] + s_col[:, 1] + s_col[:, 2]) / 3.0
    t_int = (t_col[:, 0] + t_col[:, 1] + t_col[:, 2]) / 3.0
    n = len(t_pts)
    # Open3D takes the intensity gradients from the 30 nearest within 2 x max correspondence distance.
    grad_radius, grad_nn = 2.0 * voxel, 30
    fgrid = _grid(t_pts, 2.0 * normal_radius)
    ggrid = fgrid if grad_radius == normal_radius else _grid(t_pts, 2.0 * grad_radius)
    features = (np.zeros(n, np.bool_), np.zeros((n, 3)), np.zeros((n, 3)), fgrid, normal_radius, normal_nn, ggrid,
                grad_radius, grad_nn, np.empty(n, np.int64), np.empty(n))
    cgrid = _grid(t_pts, 2.0 * voxel)
    jtj, jtr, n_corr, err2 = _linearise(s_pts, s_int, T, t_pts, t_int, cgrid, voxel, features, lambda_geometric)
    fitness = n_corr / len(s_pts)
    rmse = math.sqrt(err2 / n_corr) if n_corr else 0.0
    for _ in range(iterations):
        if n_corr == 0:
            return T, 1
        step = _solve6(jtj, -jtr)
        for a in range(6):
            if not math.isfinite(step[a]):
                return T, 2
        T = _motion(step) @ T
        jtj, jtr, n_corr, err2 = _linearise(s_pts, s_int, T, t_pts, t_int, cgrid, voxel, features, lambda_geometric)
        new_fitness = n_corr / len(s_pts)
        new_rmse = math.sqrt(err2 / n_corr) if n_corr else 0.0
        done = abs(new_fitness - fitness) < relative_fitness and abs(new_rmse - rmse) < relative_rmse
        fitness, rmse = new_fitness, new_rmse
        if done:
            break
    return T, 0
