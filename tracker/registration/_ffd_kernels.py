"""The compiled kernels of :mod:`tracker.registration.ffd`.

Cubic B-spline weights and the FFD's evaluation (on the whole lattice or a
compact one), the accumulation of the data, feature and photometric samples on
the control points, the membrane's Jacobi step and the texture cells' 3x3
solves, the compact lattice's numbering, and the row gathers and orderings of
the local stage. Arrays in, arrays out; :mod:`tracker.registration.ffd` checks
the arguments and documents the method.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def _bspline_weights(points, origin, spacing, shape, base, w):
    """:func:`_bspline_rows` of every point."""
    _bspline_rows(points, np.arange(points.shape[0]), origin, spacing, shape, base, w)


@numba.njit(cache=True, nogil=True)
def _evaluate(base, w, theta, out):
    """``out[i] += sum_j B_j(x_i) theta_j`` with ``theta`` (X, Y, Z, 3) on the whole lattice."""
    n = base.shape[0]
    sy, sz = theta.shape[1], theta.shape[2]
    flat = theta.reshape(-1, 3)
    for i in range(n):
        bx, by, bz = base[i, 0], base[i, 1], base[i, 2]
        sx = 0.0
        syy = 0.0
        szz = 0.0
        for a in range(4):
            wa = w[i, 0, a]
            for b in range(4):
                wab = wa * w[i, 1, b]
                row = ((bx + a) * sy + by + b) * sz + bz
                for c in range(4):
                    wabc = wab * w[i, 2, c]
                    j = row + c
                    sx += wabc * flat[j, 0]
                    syy += wabc * flat[j, 1]
                    szz += wabc * flat[j, 2]
        out[i, 0] += sx
        out[i, 1] += syy
        out[i, 2] += szz


@numba.njit(cache=True, nogil=True, fastmath=True, inline="always")
def _tensor_weights(w, i, e):
    """The 64 tensor weights ``w_x[a] w_y[b] w_z[c]`` of row ``i`` into ``e`` (64,), index ``16 a + 4 b + c``."""
    for a in range(4):
        for b in range(4):
            wab = w[i, 0, a] * w[i, 1, b]
            for c in range(4):
                e[16 * a + 4 * b + c] = wab * w[i, 2, c]


@numba.njit(cache=True, nogil=True, fastmath=True, inline="always")
def _gather_support(cmap, theta, bx, by, bz, local):
    """The 64 control points of the support whose first control point is (bx, by, bz) into ``local`` (3, 64)."""
    for a in range(4):
        for b in range(4):
            row = cmap[bx + a, by + b, bz]
            for c in range(4):
                m = 16 * a + 4 * b + c
                for k in range(3):
                    local[k, m] = theta[row + c, k]


@numba.njit(cache=True, nogil=True, fastmath=True)
def _evaluate_compact(base, w, cmap, theta, out):
    """``out[i] += sum_j B_j(x_i) theta_j`` with ``theta`` (K, 3) on the compact lattice ``cmap``.

    Rows with the same first control point as the row before (rows in lattice order) reuse its gathered
    support, so the sum is 3 dot products of 64 contiguous values."""
    n = base.shape[0]
    e = np.empty(64)
    local = np.empty((3, 64))
    cx, cy, cz = -1, -1, -1
    for i in range(n):
        bx, by, bz = base[i, 0], base[i, 1], base[i, 2]
        if bx != cx or by != cy or bz != cz:
            _gather_support(cmap, theta, bx, by, bz, local)
            cx, cy, cz = bx, by, bz
        _tensor_weights(w, i, e)
        sx = 0.0
        syy = 0.0
        szz = 0.0
        for m in range(64):
            sx += e[m] * local[0, m]
            syy += e[m] * local[1, m]
            szz += e[m] * local[2, m]
        out[i, 0] += sx
        out[i, 1] += syy
        out[i, 2] += szz


@numba.njit(cache=True, nogil=True, fastmath=True, inline="always")
def _flush_support(acc, cmap, bx, by, bz, local, n_k):
    """``acc[support, k] += local[k]`` for the first ``n_k`` quantities, then ``local[:n_k] = 0``: the 4
    consecutive control points along z of each (a, b) take one contiguous run of ``acc``."""
    for a in range(4):
        for b in range(4):
            row = cmap[bx + a, by + b, bz]
            m = 16 * a + 4 * b
            for c in range(4):
                for k in range(n_k):
                    acc[row + c, k] += local[k, m + c]
    for k in range(n_k):
        for m in range(64):
            local[k, m] = 0.0


@numba.njit(cache=True, nogil=True, fastmath=True)
def _accumulate_terms(base, w, cmap, target, omega, grad, rhs, gamma, acc):
    """Data/feature and photometric samples in one pass (a row may be both) into ``acc`` (K, 13) of the
    compact lattice ``cmap`` (the B-spline approximation of Lee, Wolberg and Shin), per control point:

    - ``[:3] += omega w^2 (w / sum w^2) target`` and ``[3] += omega w^2``, the data and feature terms'
      numerator and denominator;
    - ``[4:7] += gamma w^2 (w / sum w^2) g rhs`` and ``[7:] += gamma w^2 g g^T`` (upper triangle:
      xx xy xz yy yz zz), the photometric term's 3x3 systems.

    Rows with the same first control point as the row before (rows in lattice order) add into one
    buffer of that support's 64 control points (a row of 64 per quantity, so that each row's
    contribution is 64-wide loops), which goes into ``acc`` when the support changes (a control point's
    13 quantities contiguous, so that the scattered adds touch few cache lines).
    """
    n = base.shape[0]
    e = np.empty(64)
    p = np.empty(64)
    cube = np.empty(64)
    local = np.zeros((13, 64))
    cx, cy, cz = -1, -1, -1
    for i in range(n):
        om = omega[i]
        gm = gamma[i]
        data = om > 0.0
        photo = gm > 0.0
        if not (data or photo):
            continue
        bx, by, bz = base[i, 0], base[i, 1], base[i, 2]
        if bx != cx or by != cy or bz != cz:
            if cx >= 0:
                _flush_support(acc, cmap, cx, cy, cz, local, 13)
            cx, cy, cz = bx, by, bz
        # sum of the 64 tensor weights' squares: the product of the per-axis sums
        s2 = 1.0
        for d in range(3):
            s2 *= w[i, d, 0] * w[i, d, 0] + w[i, d, 1] * w[i, d, 1] + w[i, d, 2] * w[i, d, 2] + w[i, d, 3] * w[i, d, 3]
        _tensor_weights(w, i, e)
        for m in range(64):
            p[m] = e[m] * e[m]  # w^2
            cube[m] = p[m] * e[m]  # w^3
        if data:
            t0 = target[i, 0] * om / s2
            t1 = target[i, 1] * om / s2
            t2 = target[i, 2] * om / s2
            for m in range(64):
                local[0, m] += cube[m] * t0
                local[1, m] += cube[m] * t1
                local[2, m] += cube[m] * t2
                local[3, m] += p[m] * om
        if photo:
            g0, g1, g2 = grad[i, 0], grad[i, 1], grad[i, 2]
            gr = gm * rhs[i] / s2
            r0, r1, r2 = gr * g0, gr * g1, gr * g2
            q00, q01, q02 = gm * g0 * g0, gm * g0 * g1, gm * g0 * g2
            q11, q12, q22 = gm * g1 * g1, gm * g1 * g2, gm * g2 * g2
            for m in range(64):
                local[4, m] += cube[m] * r0
                local[5, m] += cube[m] * r1
                local[6, m] += cube[m] * r2
                local[7, m] += p[m] * q00
                local[8, m] += p[m] * q01
                local[9, m] += p[m] * q02
                local[10, m] += p[m] * q11
                local[11, m] += p[m] * q12
                local[12, m] += p[m] * q22
    if cx >= 0:
        _flush_support(acc, cmap, cx, cy, cz, local, 13)


@numba.njit(cache=True, nogil=True, inline="always")
def _cover_support(used, x, y, z):
    """Mark the 4 x 4 x 4 control points of the support whose first control point is (x, y, z)."""
    for a in range(4):
        for b in range(4):
            for c in range(4):
                used[x + a, y + b, z + c] = True


@numba.njit(cache=True, nogil=True, inline="always")
def _supports(bases, nx, ny, nz):
    """(X, Y, Z) bool: the control points that the supports of first control indices ``bases`` reach."""
    cell = np.zeros((nx, ny, nz), np.bool_)
    used = np.zeros((nx, ny, nz), np.bool_)
    for i in range(bases.shape[0]):
        x, y, z = bases[i, 0], bases[i, 1], bases[i, 2]
        if not cell[x, y, z]:  # each support once
            cell[x, y, z] = True
            _cover_support(used, x, y, z)
    return used


@numba.njit(cache=True, nogil=True, inline="always")
def _mark_neighbours(grown, x, y, z):
    """Mark the 6 neighbours of (x, y, z) that lie on the lattice."""
    nx, ny, nz = grown.shape
    if x > 0:
        grown[x - 1, y, z] = True
    if x < nx - 1:
        grown[x + 1, y, z] = True
    if y > 0:
        grown[x, y - 1, z] = True
    if y < ny - 1:
        grown[x, y + 1, z] = True
    if z > 0:
        grown[x, y, z - 1] = True
    if z < nz - 1:
        grown[x, y, z + 1] = True


@numba.njit(cache=True, nogil=True, inline="always")
def _dilate(used):
    """``used`` grown by one ring (6-neighbour dilation)."""
    nx, ny, nz = used.shape
    grown = used.copy()
    for x in range(nx):
        for y in range(ny):
            for z in range(nz):
                if used[x, y, z]:
                    _mark_neighbours(grown, x, y, z)
    return grown


@numba.njit(cache=True, nogil=True, inline="always")
def _number_points(used):
    """The compact numbers of the ``used`` control points in C order (-1 elsewhere) and their count."""
    nx, ny, nz = used.shape
    index = np.full((nx, ny, nz), -1, np.int64)
    n = 0
    for x in range(nx):
        for y in range(ny):
            for z in range(nz):
                if used[x, y, z]:
                    index[x, y, z] = n
                    n += 1
    return index, n


@numba.njit(cache=True, nogil=True, inline="always")
def _neighbour_table(index, n):
    """(n, 6) int64: the compact numbers of each point's 6 neighbours (+x, -x, +y, -y, +z, -z), the point
    itself at the lattice's faces, -1 for a left-out one."""
    nx, ny, nz = index.shape
    nb = np.empty((n, 6), np.int64)
    for x in range(nx):
        for y in range(ny):
            for z in range(nz):
                j = index[x, y, z]
                if j < 0:
                    continue
                nb[j, 0] = index[x + 1, y, z] if x < nx - 1 else j
                nb[j, 1] = index[x - 1, y, z] if x > 0 else j
                nb[j, 2] = index[x, y + 1, z] if y < ny - 1 else j
                nb[j, 3] = index[x, y - 1, z] if y > 0 else j
                nb[j, 4] = index[x, y, z + 1] if z < nz - 1 else j
                nb[j, 5] = index[x, y, z - 1] if z > 0 else j
    return nb


@numba.njit(cache=True, nogil=True)
def _compact_kernel(bases, nx, ny, nz, halo):
    """The compact lattice of the supports of first control indices ``bases`` (N, 3) on an (nx, ny, nz)
    lattice, grown by ``halo`` rings: ``(index, neighbours, n)`` as :class:`tracker.registration.ffd._CompactLattice`
    holds them."""
    used = _supports(bases, nx, ny, nz)
    for _ in range(halo):
        used = _dilate(used)
    index, n = _number_points(used)
    return index, _neighbour_table(index, n), n


@numba.njit(cache=True, nogil=True)
def _counting_order(key, n_keys):
    """The stable order of ``key`` (N,) int64 in [0, n_keys) (``np.argsort(key, kind="stable")``), by counting."""
    start = np.zeros(n_keys + 1, np.int64)
    for i in range(key.shape[0]):
        start[key[i] + 1] += 1
    for k in range(n_keys):
        start[k + 1] += start[k]
    order = np.empty(key.shape[0], np.int64)
    for i in range(key.shape[0]):
        k = key[i]
        order[start[k]] = i
        start[k] += 1
    return order


@numba.njit(cache=True, nogil=True)
def _sort_segments(order, key, values):
    """Within each run of equal ``key[order]``, sort ``order`` stably by ``values``."""
    n = order.shape[0]
    i = 0
    while i < n:
        j = i + 1
        while j < n and key[order[j]] == key[order[i]]:
            j += 1
        if j - i > 1:
            seg = order[i:j].copy()
            by = np.argsort(values[seg], kind="mergesort")
            for m in range(j - i):
                order[i + m] = seg[by[m]]
        i = j


@numba.njit(cache=True, nogil=True)
def _membrane_step(theta, num, den, neighbours, reg, rhs, new_theta):
    """The Jacobi step of the data and membrane terms per control point of a compact lattice:
    ``rhs = den (theta + num / (den + reg)) + reg * mean of the 6 neighbours`` (edge-replicated at the
    lattice's faces, zero for a left-out one) and ``new_theta = rhs / (den + reg)``."""
    for j in range(theta.shape[0]):
        d = den[j]
        dr = d + reg
        for c in range(3):
            acc = 0.0
            for m in range(6):
                k = neighbours[j, m]
                if k >= 0:
                    acc += theta[k, c]
            mean = acc / 6.0
            v = d * (theta[j, c] + num[j, c] / dr) + reg * mean
            rhs[j, c] = v
            new_theta[j, c] = v / dr


@numba.njit(cache=True, nogil=True)
def _bspline_rows(points, rows, origin, spacing, shape, base, w):
    """Cubic B-spline base cell ``base[m]`` (3,) and weights ``w[m]`` (3, 4) of ``points[rows[m]]``
    on the lattice (no gathered copy); points outside are clamped to its border cells."""
    for m in range(rows.shape[0]):
        i = rows[m]
        for k in range(3):
            u = (points[i, k] - origin[k]) / spacing
            cell = np.floor(u)
            t = u - cell
            b = int(cell) - 1
            hi = shape[k] - 4
            if b < 0 or b > hi:
                b = min(max(b, 0), hi)
                t = 0.0 if b == 0 else 1.0
            t2 = t * t
            t3 = t2 * t
            base[m, k] = b
            w[m, k, 0] = (1 - t) ** 3 / 6.0
            w[m, k, 1] = (3 * t3 - 6 * t2 + 4) / 6.0
            w[m, k, 2] = (-3 * t3 + 3 * t2 + 3 * t + 1) / 6.0
            w[m, k, 3] = t3 / 6.0


@numba.njit(cache=True, nogil=True)
def _take_weights(base, w, order):
    """``base[order]`` (N, 3) and ``w[order]`` (N, 3, 4): B-spline weights in another row order."""
    n = order.shape[0]
    base_out = np.empty((n, 3), np.int64)
    w_out = np.empty((n, 3, 4))
    for m in range(n):
        i = order[m]
        for k in range(3):
            base_out[m, k] = base[i, k]
            for c in range(4):
                w_out[m, k, c] = w[i, k, c]
    return base_out, w_out


@numba.njit(cache=True, nogil=True)
def _rows_sum(a, b, rows):
    """``a[rows] + b[rows]`` of two (N, 3) arrays."""
    out = np.empty((rows.shape[0], 3))
    for m in range(rows.shape[0]):
        i = rows[m]
        for k in range(3):
            out[m, k] = a[i, k] + b[i, k]
    return out


@numba.njit(cache=True, nogil=True)
def _set_rows_difference(out, rows, a, b):
    """``out[rows] = a - b[rows]``."""
    for m in range(rows.shape[0]):
        i = rows[m]
        for k in range(3):
            out[i, k] = a[m, k] - b[i, k]


@numba.njit(cache=True, nogil=True)
def _add_rows(out, rows, a):
    """``out[rows] += a`` (``rows`` without repeats)."""
    for m in range(rows.shape[0]):
        i = rows[m]
        for k in range(3):
            out[i, k] += a[m, k]


@numba.njit(cache=True, nogil=True)
def _set_pulls(target, omega, pos, ok, phi, normals):
    """``target[pos] = -phi n`` and ``omega[pos] = 1`` where ``ok``, zero elsewhere."""
    for m in range(pos.shape[0]):
        j = pos[m]
        if ok[m]:
            for k in range(3):
                target[j, k] = -phi[m] * normals[m, k]
            omega[j] = 1.0
        else:
            for k in range(3):
                target[j, k] = 0.0
            omega[j] = 0.0


@numba.njit(cache=True, nogil=True)
def _largest_move(xa, pos, x):
    """``max_m |xa[pos[m]] - x[m]|`` (0 for none)."""
    best = 0.0
    for m in range(pos.shape[0]):
        j = pos[m]
        d = 0.0
        for k in range(3):
            e = xa[j, k] - x[m, k]
            d += e * e
        best = max(best, d)
    return np.sqrt(best)


@numba.njit(cache=True, nogil=True)
def _solve_texture_cells(mat, diag, rhs, num_t, theta, new_theta):
    """Per control point with texture samples: solve ``(M + diag I) x = rhs + num_t + M theta`` (3x3, M from
    the upper triangle ``mat``) into ``new_theta``."""
    for j in range(mat.shape[0]):
        m00, m01, m02, m11, m12, m22 = mat[j, 0], mat[j, 1], mat[j, 2], mat[j, 3], mat[j, 4], mat[j, 5]
        if not (m00 + m11 + m22 > 0.0):
            continue
        t0, t1, t2 = theta[j, 0], theta[j, 1], theta[j, 2]
        r0 = rhs[j, 0] + num_t[j, 0] + m00 * t0 + m01 * t1 + m02 * t2
        r1 = rhs[j, 1] + num_t[j, 1] + m01 * t0 + m11 * t1 + m12 * t2
        r2 = rhs[j, 2] + num_t[j, 2] + m02 * t0 + m12 * t1 + m22 * t2
        d = diag[j]
        a00, a11, a22 = m00 + d, m11 + d, m22 + d
        c00 = a11 * a22 - m12 * m12
        c01 = m02 * m12 - m01 * a22
        c02 = m01 * m12 - m02 * a11
        c11 = a00 * a22 - m02 * m02
        c12 = m01 * m02 - a00 * m12
        c22 = a00 * a11 - m01 * m01
        det = a00 * c00 + m01 * c01 + m02 * c02
        if det == 0.0:
            continue
        new_theta[j, 0] = (c00 * r0 + c01 * r1 + c02 * r2) / det
        new_theta[j, 1] = (c01 * r0 + c11 * r1 + c12 * r2) / det
        new_theta[j, 2] = (c02 * r0 + c12 * r1 + c22 * r2) / det
