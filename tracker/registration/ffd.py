"""Local registration: a cubic B-spline free-form deformation (Huang et al. 2004, Sec. 4).

A control lattice ``Theta`` of spacing ``h`` deforms space,
``L(Theta; x) = x + sum_j B_j(x) Theta_j`` with ``B_j`` the tensor product of
uniform cubic B-splines. The energy of the paper,

    E(Theta) = sum_i omega_i (Phi_D(L(x_i)))^2
             + alpha * smoothness(Theta)
             + beta  * sum_l |L(x_sl) - x_dl|^2,

has its data term on the scan's distance function ``Phi_D`` sampled in a
narrow band (``|Phi_D| < band``; farther samples and those that fall on the
scan's border or holes drop out), the smoothness term a membrane on the
lattice (``sum |Theta_j - mean of its 6 neighbours|^2``) and the feature term
the landmark correspondences (first frame). ``Phi_D`` near the surface is
evaluated from the k-d tree: the point-to-plane distance to the closest scan
point, ``n . (x - c)``, whose gradient is the scan normal ``n``.

It is minimised by preconditioned gradient descent, coarse to fine: on each
lattice level the descent direction for ``Theta_j`` is the B-spline
approximation of the samples' steepest-descent displacements
``-Phi_D(x_i) n_i`` (and ``x_dl - L(x_sl)`` for the features) with the
normalisation of Lee, Wolberg and Shin's multilevel B-splines, i.e. the
gradient ``dE/dTheta_j`` divided by the diagonal of the Gauss-Newton matrix;
the smoothness term enters that Jacobi step as the neighbour mean. The levels
add up (a multilevel B-spline FFD), each level refining what the coarser ones
left.

References
----------
S. Lee, G. Wolberg, S. Y. Shin, *Scattered data interpolation with multilevel
B-splines*, IEEE TVCG 3(3), 1997. D. Rueckert et al., *Nonrigid registration
using free-form deformations*, IEEE TMI 18(8), 1999.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from tracker.registration.surface import ScanSurface, closest_points
from tracker.registration.texture import TextureTerm, bilinear_at

__all__ = ["ControlLattice", "LatticeWeights", "LocalResult", "control_lattice", "lattice_weights",
           "evaluate_ffd", "local_registration"]


@dataclass(frozen=True)
class ControlLattice:
    """A uniform control lattice.

    Attributes
    ----------
    origin : (3,) float64, mm, position of control point (0, 0, 0)
    spacing : float, mm
    shape : (3,) int, control points along x, y, z
    """

    origin: np.ndarray
    spacing: float
    shape: tuple[int, int, int]


@dataclass(frozen=True)
class LatticeWeights:
    """B-spline weights of points on a lattice: ``base`` (N, 3) int64 first control index, ``weights`` (N, 3, 4)."""

    base: np.ndarray
    weights: np.ndarray


@dataclass(frozen=True)
class LocalResult:
    """Result of :func:`local_registration`.

    Attributes
    ----------
    vertices : (N, 3) float64, mm, the deformed vertices ``L(Theta; x)``
    rms : float, mm, RMS of ``Phi_D`` over the in-band samples
    inlier_fraction : float, samples in the band and off the border
    n_iter : int, gradient steps taken (all levels)
    converged : bool, the last step moved no sample more than the tolerance
    """

    vertices: np.ndarray
    rms: float
    inlier_fraction: float
    n_iter: int
    converged: bool


def control_lattice(lo: np.ndarray, hi: np.ndarray, spacing: float) -> ControlLattice:
    """The lattice of spacing ``spacing`` whose cubic B-splines cover the box [lo, hi] (mm)."""
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    if spacing <= 0:
        raise ValueError(f"spacing: expected a positive lattice spacing in mm, got {spacing}")
    origin = lo - spacing
    shape = tuple(int(k) for k in np.floor((hi - origin) / spacing).astype(int) + 3)
    return ControlLattice(origin=origin, spacing=float(spacing), shape=shape)


@numba.njit(cache=True, nogil=True)
def _bspline_weights(points, origin, spacing, shape, base, w):
    for i in range(points.shape[0]):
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
            base[i, k] = b
            w[i, k, 0] = (1 - t) ** 3 / 6.0
            w[i, k, 1] = (3 * t3 - 6 * t2 + 4) / 6.0
            w[i, k, 2] = (-3 * t3 + 3 * t2 + 3 * t + 1) / 6.0
            w[i, k, 3] = t3 / 6.0


def lattice_weights(points: np.ndarray, lattice: ControlLattice) -> LatticeWeights:
    """Cubic B-spline weights of ``points`` (N, 3) on ``lattice`` (points outside are clamped to it)."""
    pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    base = np.empty((len(pts), 3), dtype=np.int64)
    w = np.empty((len(pts), 3, 4))
    _bspline_weights(pts, np.asarray(lattice.origin, dtype=np.float64), float(lattice.spacing),
                     np.asarray(lattice.shape, dtype=np.int64), base, w)
    return LatticeWeights(base=base, weights=w)


@numba.njit(cache=True, nogil=True)
def _evaluate(base, w, theta, out):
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


@numba.njit(cache=True, nogil=True)
def _tensor_weights(w, i, ww):
    """The 64 tensor-product B-spline weights of sample ``i`` into ``ww`` (a, b, c order); returns their sum of squares."""
    s2 = 0.0
    k = 0
    for a in range(4):
        for b in range(4):
            wab = w[i, 0, a] * w[i, 1, b]
            for c in range(4):
                wabc = wab * w[i, 2, c]
                ww[k] = wabc
                s2 += wabc * wabc
                k += 1
    return s2


@numba.njit(cache=True, nogil=True)
def _accumulate(base, w, target, omega, acc):
    """Data samples into ``acc`` (X, Y, Z, 4): ``[..., :3] += omega w^2 (w / sum w^2) target``,
    ``[..., 3] += omega w^2`` (the B-spline approximation's numerator and denominator)."""
    n = base.shape[0]
    sy, sz = acc.shape[1], acc.shape[2]
    flat = acc.reshape(-1, 4)
    ww = np.empty(64)
    for i in range(n):
        om = omega[i]
        if om <= 0.0:
            continue
        bx, by, bz = base[i, 0], base[i, 1], base[i, 2]
        s2 = _tensor_weights(w, i, ww)
        t0 = target[i, 0] * om / s2
        t1 = target[i, 1] * om / s2
        t2 = target[i, 2] * om / s2
        k = 0
        for a in range(4):
            for b in range(4):
                row = ((bx + a) * sy + by + b) * sz + bz
                for c in range(4):
                    wabc = ww[k]
                    k += 1
                    w2 = wabc * wabc
                    f = w2 * wabc
                    j = row + c
                    flat[j, 0] += f * t0
                    flat[j, 1] += f * t1
                    flat[j, 2] += f * t2
                    flat[j, 3] += om * w2


@numba.njit(cache=True, nogil=True)
def _accumulate_texture(base, w, grad, rhs, gamma, acc):
    """Photometric samples into ``acc`` (X, Y, Z, 9): ``[..., :3] += gamma w^2 (w / sum w^2) g rhs`` and
    ``[..., 3:] += gamma w^2 g g^T`` (upper triangle: xx xy xz yy yz zz)."""
    n = base.shape[0]
    sy, sz = acc.shape[1], acc.shape[2]
    flat = acc.reshape(-1, 9)
    ww = np.empty(64)
    for i in range(n):
        gm = gamma[i]
        if gm <= 0.0:
            continue
        bx, by, bz = base[i, 0], base[i, 1], base[i, 2]
        s2 = _tensor_weights(w, i, ww)
        g0, g1, g2 = grad[i, 0], grad[i, 1], grad[i, 2]
        q00, q01, q02, q11, q12, q22 = g0 * g0, g0 * g1, g0 * g2, g1 * g1, g1 * g2, g2 * g2
        gr = gm * rhs[i] / s2
        r0, r1, r2 = gr * g0, gr * g1, gr * g2
        k = 0
        for a in range(4):
            for b in range(4):
                row = ((bx + a) * sy + by + b) * sz + bz
                for c in range(4):
                    wabc = ww[k]
                    k += 1
                    w2 = wabc * wabc
                    f = w2 * wabc
                    w2 *= gm
                    j = row + c
                    flat[j, 0] += f * r0
                    flat[j, 1] += f * r1
                    flat[j, 2] += f * r2
                    flat[j, 3] += w2 * q00
                    flat[j, 4] += w2 * q01
                    flat[j, 5] += w2 * q02
                    flat[j, 6] += w2 * q11
                    flat[j, 7] += w2 * q12
                    flat[j, 8] += w2 * q22


def _gather(base, w, target, omega, shape):
    """Data/feature samples' B-spline normal equations: ``num`` (shape + (3,)), ``den`` (shape)."""
    acc = np.zeros(tuple(shape) + (4,))
    _accumulate(base, w, target, omega, acc)
    return acc[..., :3], acc[..., 3]


def _gather_texture(base, w, grad, rhs, gamma, shape):
    """Texture samples' 3x3 systems per control point: ``num`` (shape + (3,)), ``mat`` (shape + (6,))."""
    acc = np.zeros(tuple(shape) + (9,))
    _accumulate_texture(base, w, grad, rhs, gamma, acc)
    return acc[..., :3], acc[..., 3:]


@numba.njit(cache=True, nogil=True)
def _texture_kernel(x, points, grid, pixels, normals, border, fx, fy, cx, cy, stride, window, max_distance,
                    img, gx, gy, col0, row0, carried, g, r, ok):
    """Per point: its pixel (pinhole + the offset at the nearest scan point, as :func:`vertex_pixels`), the
    texture there (bilinear, as :func:`sample_texture`), the residual against ``carried`` and the texture
    gradient in 3D (per mm) projected on the scan's tangent plane."""
    hs, ws = grid.shape
    md2 = max_distance * max_distance
    for i in range(x.shape[0]):
        ok[i] = False
        r[i] = 0.0
        g[i, 0] = 0.0
        g[i, 1] = 0.0
        g[i, 2] = 0.0
        px, py, pz = x[i, 0], x[i, 1], x[i, 2]
        if not pz > 0 or not np.isfinite(carried[i]):
            continue
        gc = int(np.floor((fx * px / pz + cx) / stride + 0.5))
        gr = int(np.floor((fy * py / pz + cy) / stride + 0.5))
        best = md2
        bi = -1
        for rr in range(max(gr - window, 0), min(gr + window + 1, hs)):
            for cc in range(max(gc - window, 0), min(gc + window + 1, ws)):
                j = grid[rr, cc]
                if j < 0:
                    continue
                dx = points[j, 0] - px
                dy = points[j, 1] - py
                dz = points[j, 2] - pz
                d2 = dx * dx + dy * dy + dz * dz
                if d2 < best:
                    best = d2
                    bi = j
        if bi < 0 or border[bi]:
            continue
        nx_, ny_, nz_ = points[bi, 0], points[bi, 1], points[bi, 2]
        col = fx * px / pz + cx + (pixels[bi, 1] - (fx * nx_ / nz_ + cx)) - col0
        row = fy * py / pz + cy + (pixels[bi, 0] - (fy * ny_ / nz_ + cy)) - row0
        sampled, v, dcol, drow = bilinear_at(img, gx, gy, col, row)
        if not sampled:
            continue
        # d pixel / d x of the pinhole, times the image gradient
        g0 = dcol * fx / pz
        g1 = drow * fy / pz
        g2 = -(dcol * fx * px + drow * fy * py) / (pz * pz)
        n0, n1, n2 = normals[bi, 0], normals[bi, 1], normals[bi, 2]
        dn = g0 * n0 + g1 * n1 + g2 * n2
        g0 -= dn * n0
        g1 -= dn * n1
        g2 -= dn * n2
        if not (g0 * g0 + g1 * g1 + g2 * g2 > 0.0):
            continue
        g[i, 0] = g0
        g[i, 1] = g1
        g[i, 2] = g2
        r[i] = v - carried[i]
        ok[i] = True


def _texture_forces(term: TextureTerm, surface: ScanSurface, x: np.ndarray, level: int, carried: np.ndarray,
                    max_distance: float = 2.0):
    """Per texture sample at ``x``: tangential 3D texture gradient (per mm), ``-residual`` and weight
    (``carried``: the samples' first-frame texture on this level)."""
    if surface.grid is None or surface.pixels is None:
        raise ValueError("surface: expected an organized scan (a texture needs the pixel grid), got a point cloud")
    lev = min(level, term.pyramid.n_levels - 1)
    pts = np.ascontiguousarray(x, dtype=np.float64)
    n = len(pts)
    g = np.empty((n, 3))
    r = np.empty(n)
    ok = np.empty(n, dtype=np.bool_)
    fx, fy, cx, cy = surface.projection
    col0, row0 = term.pyramid.origin
    _texture_kernel(pts, surface.points, surface.grid, surface.pixels, surface.normals, surface.border,
                    float(fx), float(fy), float(cx), float(cy), surface.stride, 1, float(max_distance),
                    term.pyramid.images[lev], term.pyramid.grad_x[lev], term.pyramid.grad_y[lev],
                    float(col0), float(row0), np.ascontiguousarray(carried, dtype=np.float64), g, r, ok)
    g2 = np.einsum("ij,ij->i", g, g)
    mean_g2 = float(g2[ok].mean()) if ok.any() else 1.0
    gamma = np.where(ok, 1.0 / (1.0 + (r / term.robust) ** 2), 0.0) / mean_g2
    return g, -r, gamma, ok


def _cell_key(base: np.ndarray, shape) -> np.ndarray:
    """(N,) int64 linear index of each point's first control point (C order)."""
    return (base[:, 0] * shape[1] + base[:, 1]) * shape[2] + base[:, 2]


def evaluate_ffd(weights: LatticeWeights, theta: np.ndarray) -> np.ndarray:
    """(N, 3) displacements ``sum_j B_j(x) Theta_j`` of the points behind ``weights``."""
    out = np.zeros((weights.base.shape[0], 3))
    _evaluate(weights.base, weights.weights, np.ascontiguousarray(theta, dtype=np.float64), out)
    return out


@numba.njit(cache=True, nogil=True)
def _membrane_step(theta, num, den, reg, rhs, new_theta):
    """The Jacobi step of the data and membrane terms per control point:
    ``rhs = den (theta + num / (den + reg)) + reg * mean of the 6 neighbours`` (edge-replicated at the
    lattice's faces) and ``new_theta = rhs / (den + reg)``."""
    nx, ny, nz = theta.shape[0], theta.shape[1], theta.shape[2]
    for i in range(nx):
        ip, im = min(i + 1, nx - 1), max(i - 1, 0)
        for j in range(ny):
            jp, jm = min(j + 1, ny - 1), max(j - 1, 0)
            for k in range(nz):
                kp, km = min(k + 1, nz - 1), max(k - 1, 0)
                d = den[i, j, k]
                dr = d + reg
                for c in range(3):
                    mean = (theta[ip, j, k, c] + theta[im, j, k, c] + theta[i, jp, k, c] + theta[i, jm, k, c]
                            + theta[i, j, kp, c] + theta[i, j, km, c]) / 6.0
                    v = d * (theta[i, j, k, c] + num[i, j, k, c] / dr) + reg * mean
                    rhs[i, j, k, c] = v
                    new_theta[i, j, k, c] = v / dr


def local_registration(surface: ScanSurface, vertices: np.ndarray, sample_index: np.ndarray | None = None,
                       spacings=(16.0, 8.0, 4.0), iterations=(2, 2, 2), alpha: float = 0.05,
                       band=(6.0, 3.0, 2.0), feature_index: np.ndarray | None = None,
                       feature_targets: np.ndarray | None = None, beta: float = 20.0,
                       vertex_normals: np.ndarray | None = None, max_angle_deg: float = 60.0,
                       tol: float = 0.02, exact: bool = False, texture: TextureTerm | None = None) -> LocalResult:
    """Register vertices to a scan by a multilevel cubic B-spline FFD.

    Parameters
    ----------
    surface : ScanSurface
    vertices : (N, 3) float, mm, camera frame: the fine mesh from the global stage
    sample_index : (K,) int, optional
        The vertices where the data term is sampled (all by default; the
        tracker samples the ~4K vertices of the first subdivision level, which
        is ample for lattices of 4 mm and more). The FFD moves all vertices.
    spacings : sequence of float, mm, lattice spacing per level, coarse to fine
    iterations : sequence of int, gradient steps per level
    alpha : float, weight of the smoothness (membrane) term relative to the
        data weight a control point collects
    band : sequence of float, mm, narrow-band half width per level
    feature_index, feature_targets : (L,) int and (L, 3) float, optional
        Feature correspondences (landmark vertices and their scan positions).
    beta : float, weight of a feature relative to a data sample
    vertex_normals : (N, 3) float, optional, for the normal-compatibility test
    max_angle_deg : float
    tol : float, mm
    exact : bool, closest points by the k-d tree (see :func:`closest_points`)
    texture : TextureTerm, optional
        The photometric term: the vertices ``texture.index`` carry their
        first-frame texture; on level ``k`` each pulls along its (tangential)
        texture gradient by the linearised brightness-constancy residual of
        pyramid level ``k`` (normal flow). The control points gather those
        pulls in a 3x3 system (Lucas-Kanade), so that many gradient
        directions fix the tangential motion the distance function can't see.

    Returns
    -------
    LocalResult

    Notes
    -----
    Cost: on each level only the vertices that level samples (data,
    features, its prefix of texture vertices) follow the iterations; the
    others get the level's deformation once, at its end (the same result).
    The samples are visited in lattice order, so that the kernels walk the
    control points' memory in order.
    """
    x0 = np.asarray(vertices, dtype=np.float64)
    if x0.ndim != 2 or x0.shape[1] != 3:
        raise ValueError(f"vertices: expected (N, 3), got shape {x0.shape}")
    spacings = tuple(float(s) for s in spacings)
    iterations = tuple(int(k) for k in iterations)
    band = tuple(float(b) for b in band)
    if not (len(spacings) == len(iterations) == len(band)):
        raise ValueError(f"spacings, iterations, band: expected equal lengths, got {len(spacings)}, "
                         f"{len(iterations)}, {len(band)}")
    n_x = len(x0)
    sample = np.arange(n_x) if sample_index is None else np.asarray(sample_index, dtype=np.int64)
    if sample.ndim != 1 or (len(sample) and (sample.min() < 0 or sample.max() >= n_x)):
        raise ValueError(f"sample_index: expected indices into the {n_x} vertices, got {sample_index!r}")
    has_features = feature_index is not None and len(feature_index) > 0
    # rows of ``pts``: the vertices, then the features (their own copies, so that a feature vertex is
    # also a data sample); the data and texture samples are vertex rows
    if has_features:
        fidx = np.asarray(feature_index, dtype=np.int64)
        ftarget = np.asarray(feature_targets, dtype=np.float64)
        if ftarget.shape != (len(fidx), 3):
            raise ValueError(f"feature_targets: expected shape ({len(fidx)}, 3), got {ftarget.shape}")
        pts = np.concatenate([x0, x0[fidx]])
    else:
        fidx = np.zeros(0, dtype=np.int64)
        ftarget = np.zeros((0, 3))
        pts = x0
    n_s = len(sample)
    n_f = len(fidx)
    feature_rows = n_x + np.arange(n_f)
    texture_counts = None
    tidx = np.zeros(0, dtype=np.int64)
    if texture is not None:
        tidx = np.asarray(texture.index, dtype=np.int64)
        if texture.carried.ndim != 2 or texture.carried.shape[1] != len(tidx):
            raise ValueError(f"texture: expected carried values of shape (levels, {len(tidx)}), got "
                             f"{texture.carried.shape}")
        if len(tidx) and (tidx.min() < 0 or tidx.max() >= n_x):
            raise ValueError(f"texture: expected vertex indices in [0, {n_x}), got [{tidx.min()}, {tidx.max()}]")
        texture_counts = texture.counts
    n_t = len(tidx)
    lo = x0.min(axis=0) - 1.0
    hi = x0.max(axis=0) + 1.0
    disp = np.zeros((len(pts), 3))
    n_iter = 0
    rms, inlier_fraction, moved = np.inf, 0.0, np.inf
    sample_normals = None if vertex_normals is None else np.asarray(vertex_normals)[sample]
    for level, (spacing, n_it, half_band) in enumerate(zip(spacings, iterations, band)):
        lattice = control_lattice(lo, hi, spacing)
        n_use = n_t if texture_counts is None else min(n_t, texture_counts[level])
        # only the rows this level samples move during its iterations; the others get the level's
        # deformation once, at its end
        live_rows = np.zeros(len(pts), dtype=bool)
        live_rows[sample] = True
        live_rows[feature_rows] = True
        live_rows[tidx[:n_use]] = True
        active = np.flatnonzero(live_rows)
        wts = lattice_weights(pts[active], lattice)
        # rows in lattice order, so that the kernels walk the control points' memory in order
        order = np.argsort(_cell_key(wts.base, lattice.shape), kind="stable")
        active = active[order]
        wts = LatticeWeights(base=wts.base[order], weights=wts.weights[order])
        where = np.full(len(pts), -1, dtype=np.int64)
        where[active] = np.arange(len(active))
        rows_sf = where[np.concatenate([sample, feature_rows])]
        order_sf = np.argsort(rows_sf, kind="stable")
        base_sf, w_sf = wts.base[rows_sf[order_sf]], wts.weights[rows_sf[order_sf]]
        t_rows = tidx[:n_use][np.argsort(where[tidx[:n_use]], kind="stable")]
        base_t, w_t = wts.base[where[t_rows]], wts.weights[where[t_rows]]
        carried_t = None
        if texture is not None and n_use:
            lev_c = min(level, texture.pyramid.n_levels - 1, texture.carried.shape[0] - 1)
            carried_t = texture.carried[lev_c, :n_use][np.argsort(where[tidx[:n_use]], kind="stable")]
        theta = np.zeros(lattice.shape + (3,))
        for _ in range(n_it):
            n_iter += 1
            x = pts[sample] + disp[sample]
            c = closest_points(surface, x, sample_normals, max_distance=half_band + 2.0,
                               max_angle_deg=max_angle_deg, exact=exact)
            phi = c.signed_distance
            ok = c.valid & (np.abs(phi) < half_band)
            target = np.empty((n_s + n_f, 3))
            target[:n_s] = np.where(ok[:, None], -phi[:, None] * c.normals, 0.0)
            omega = np.empty(n_s + n_f)
            omega[:n_s] = ok
            if has_features:
                target[n_s:] = ftarget - (pts[feature_rows] + disp[feature_rows])
                omega[n_s:] = beta
            num, den = _gather(base_sf, w_sf, target[order_sf], omega[order_sf], lattice.shape)
            reg = alpha * max(float(den.max()), 1e-9)
            rhs = np.empty_like(theta)
            new_theta = np.empty_like(theta)
            _membrane_step(theta, np.ascontiguousarray(num), np.ascontiguousarray(den), reg, rhs, new_theta)
            if texture is not None and n_use:
                # texture samples: a prefix of the texture vertices, denser on finer levels
                xt = pts[t_rows] + disp[t_rows]
                g, rt, gamma, _ = _texture_forces(texture, surface, xt, level, carried_t)
                gamma = gamma * (texture.weight * max(int(ok.sum()), 1) / max(int((gamma > 0).sum()), 1))
                num_t, mat = _gather_texture(base_t, w_t, g, rt, gamma, lattice.shape)
                _solve_texture_cells(mat.reshape(-1, 6), den.ravel() + reg, rhs.reshape(-1, 3),
                                     num_t.reshape(-1, 3), theta.reshape(-1, 3), new_theta.reshape(-1, 3))
            delta = new_theta - theta
            theta = new_theta
            d_pts = evaluate_ffd(wts, delta)
            disp[active] += d_pts
            if ok.any():
                rms = float(np.sqrt(np.mean(phi[ok] ** 2)))
            inlier_fraction = float(ok.mean())
            moved = float(np.sqrt((d_pts[rows_sf[:n_s]] ** 2).sum(1).max())) if n_s else 0.0
        rest = np.flatnonzero(~live_rows[:n_x])
        if len(rest) and n_it:
            disp[rest] += evaluate_ffd(lattice_weights(pts[rest], lattice), theta)
    out = x0 + disp[:n_x]
    return LocalResult(vertices=out, rms=rms, inlier_fraction=inlier_fraction, n_iter=n_iter,
                       converged=bool(moved < tol))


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
