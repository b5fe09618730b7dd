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
from tracker.registration.texture import TextureTerm, sample_texture, vertex_pixels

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


def lattice_weights(points: np.ndarray, lattice: ControlLattice) -> LatticeWeights:
    """Cubic B-spline weights of ``points`` (N, 3) on ``lattice`` (points outside are clamped to it)."""
    u = (np.asarray(points, dtype=np.float64) - lattice.origin) / lattice.spacing
    cell = np.floor(u)
    t = u - cell
    base = cell.astype(np.int64) - 1
    hi = np.asarray(lattice.shape) - 4
    clamp = (base < 0) | (base > hi)
    base = np.clip(base, 0, hi)
    t = np.where(clamp, np.where(base == 0, 0.0, 1.0), t)
    t2, t3 = t * t, t * t * t
    w = np.stack([(1 - t) ** 3 / 6.0, (3 * t3 - 6 * t2 + 4) / 6.0, (-3 * t3 + 3 * t2 + 3 * t + 1) / 6.0, t3 / 6.0],
                 axis=-1)
    return LatticeWeights(base=base, weights=w)


@numba.njit(cache=True, nogil=True)
def _evaluate(base, w, theta, out):
    n = base.shape[0]
    for i in range(n):
        bx, by, bz = base[i, 0], base[i, 1], base[i, 2]
        sx = 0.0
        sy = 0.0
        sz = 0.0
        for a in range(4):
            wa = w[i, 0, a]
            for b in range(4):
                wab = wa * w[i, 1, b]
                for c in range(4):
                    wabc = wab * w[i, 2, c]
                    sx += wabc * theta[bx + a, by + b, bz + c, 0]
                    sy += wabc * theta[bx + a, by + b, bz + c, 1]
                    sz += wabc * theta[bx + a, by + b, bz + c, 2]
        out[i, 0] += sx
        out[i, 1] += sy
        out[i, 2] += sz


@numba.njit(cache=True, nogil=True)
def _accumulate(base, w, target, omega, num, den):
    n = base.shape[0]
    for i in range(n):
        if omega[i] <= 0.0:
            continue
        bx, by, bz = base[i, 0], base[i, 1], base[i, 2]
        s2 = 0.0
        for a in range(4):
            for b in range(4):
                for c in range(4):
                    wabc = w[i, 0, a] * w[i, 1, b] * w[i, 2, c]
                    s2 += wabc * wabc
        for a in range(4):
            for b in range(4):
                for c in range(4):
                    wabc = w[i, 0, a] * w[i, 1, b] * w[i, 2, c]
                    w2 = omega[i] * wabc * wabc
                    f = wabc / s2
                    num[bx + a, by + b, bz + c, 0] += w2 * f * target[i, 0]
                    num[bx + a, by + b, bz + c, 1] += w2 * f * target[i, 1]
                    num[bx + a, by + b, bz + c, 2] += w2 * f * target[i, 2]
                    den[bx + a, by + b, bz + c] += w2


@numba.njit(cache=True, nogil=True)
def _accumulate_texture(base, w, grad, rhs, gamma, num, mat):
    """Photometric samples: ``mat += gamma w^2 g g^T`` (upper triangle, 6 entries xx xy xz yy yz zz) and
    ``num += gamma w^2 (w / sum w^2) g rhs``."""
    n = base.shape[0]
    ww = np.empty(64)
    for i in range(n):
        if gamma[i] <= 0.0:
            continue
        bx, by, bz = base[i, 0], base[i, 1], base[i, 2]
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
        g0, g1, g2 = grad[i, 0], grad[i, 1], grad[i, 2]
        q00, q01, q02, q11, q12, q22 = g0 * g0, g0 * g1, g0 * g2, g1 * g1, g1 * g2, g2 * g2
        gr = gamma[i] * rhs[i] / s2
        k = 0
        for a in range(4):
            for b in range(4):
                for c in range(4):
                    wabc = ww[k]
                    k += 1
                    w2 = gamma[i] * wabc * wabc
                    f = wabc * wabc * wabc * gr
                    ia, ib, ic = bx + a, by + b, bz + c
                    num[ia, ib, ic, 0] += f * g0
                    num[ia, ib, ic, 1] += f * g1
                    num[ia, ib, ic, 2] += f * g2
                    mat[ia, ib, ic, 0] += w2 * q00
                    mat[ia, ib, ic, 1] += w2 * q01
                    mat[ia, ib, ic, 2] += w2 * q02
                    mat[ia, ib, ic, 3] += w2 * q11
                    mat[ia, ib, ic, 4] += w2 * q12
                    mat[ia, ib, ic, 5] += w2 * q22


def _texture_forces(term: TextureTerm, surface: ScanSurface, x: np.ndarray, level: int, n_use: int):
    """Per texture vertex: tangential 3D texture gradient (per mm), ``-residual`` and weight."""
    lev = min(level, term.pyramid.n_levels - 1)
    vp = vertex_pixels(surface, x, window=1)
    smp = sample_texture(term.pyramid, lev, vp.pixels)
    carried = term.carried[min(lev, term.carried.shape[0] - 1), :n_use]
    ok = vp.visible & smp.valid & np.isfinite(carried)
    r = np.where(ok, smp.value - np.where(ok, carried, 0.0), 0.0)
    g = np.einsum("nk,nkj->nj", smp.grad, vp.jacobian)
    n = vp.normals
    g -= np.einsum("ij,ij->i", g, n)[:, None] * n
    g2 = np.einsum("ij,ij->i", g, g)
    ok &= g2 > 0
    mean_g2 = float(g2[ok].mean()) if ok.any() else 1.0
    gamma = np.where(ok, 1.0 / (1.0 + (r / term.robust) ** 2), 0.0) / mean_g2
    return g, -r, gamma, ok


def evaluate_ffd(weights: LatticeWeights, theta: np.ndarray) -> np.ndarray:
    """(N, 3) displacements ``sum_j B_j(x) Theta_j`` of the points behind ``weights``."""
    out = np.zeros((weights.base.shape[0], 3))
    _evaluate(weights.base, weights.weights, theta, out)
    return out


def _neighbour_mean(theta: np.ndarray) -> np.ndarray:
    pad = np.pad(theta, ((1, 1), (1, 1), (1, 1), (0, 0)), mode="edge")
    return (pad[2:, 1:-1, 1:-1] + pad[:-2, 1:-1, 1:-1] + pad[1:-1, 2:, 1:-1] + pad[1:-1, :-2, 1:-1]
            + pad[1:-1, 1:-1, 2:] + pad[1:-1, 1:-1, :-2]) / 6.0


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
    sample = np.arange(len(x0)) if sample_index is None else np.asarray(sample_index, dtype=np.int64)
    has_features = feature_index is not None and len(feature_index) > 0
    if has_features:
        fidx = np.asarray(feature_index, dtype=np.int64)
        ftarget = np.asarray(feature_targets, dtype=np.float64)
        if ftarget.shape != (len(fidx), 3):
            raise ValueError(f"feature_targets: expected shape ({len(fidx)}, 3), got {ftarget.shape}")
        pts = np.concatenate([x0[sample], x0[fidx]])
    else:
        pts = x0[sample]
    n_s = len(sample)
    n_f = len(pts) - n_s
    texture_counts = None
    if texture is not None:
        tidx = np.asarray(texture.index, dtype=np.int64)
        if texture.carried.ndim != 2 or texture.carried.shape[1] != len(tidx):
            raise ValueError(f"texture: expected carried values of shape (levels, {len(tidx)}), got "
                             f"{texture.carried.shape}")
        pts = np.concatenate([pts, x0[tidx]])
        texture_counts = texture.counts
    lo = x0.min(axis=0) - 1.0
    hi = x0.max(axis=0) + 1.0
    disp_pts = np.zeros((len(pts), 3))
    levels = []
    n_iter = 0
    rms, inlier_fraction, moved = np.inf, 0.0, np.inf
    sample_normals = None if vertex_normals is None else np.asarray(vertex_normals)[sample]
    for level, (spacing, n_it, half_band) in enumerate(zip(spacings, iterations, band)):
        lattice = control_lattice(lo, hi, spacing)
        wts = lattice_weights(pts, lattice)
        theta = np.zeros(lattice.shape + (3,))
        for _ in range(n_it):
            n_iter += 1
            x = pts[:n_s] + disp_pts[:n_s]
            c = closest_points(surface, x, sample_normals, max_distance=half_band + 2.0,
                               max_angle_deg=max_angle_deg, exact=exact)
            phi = c.signed_distance
            ok = c.valid & (np.abs(phi) < half_band)
            target = -phi[:, None] * c.normals
            omega = ok.astype(np.float64)
            if has_features:
                ftar = ftarget - (pts[n_s:n_s + n_f] + disp_pts[n_s:n_s + n_f])
                target = np.concatenate([target, ftar])
                omega = np.concatenate([omega, np.full(len(fidx), beta)])
            n_t = len(pts) - len(omega)
            if n_t:
                target = np.concatenate([target, np.zeros((n_t, 3))])
                omega = np.concatenate([omega, np.zeros(n_t)])
            target = np.where(omega[:, None] > 0, target, 0.0)
            num = np.zeros_like(theta)
            den = np.zeros(lattice.shape)
            _accumulate(wts.base, wts.weights, target, omega, num, den)
            reg = alpha * max(float(den.max()), 1e-9)
            step = num / (den[..., None] + reg)
            rhs = den[..., None] * (theta + step) + reg * _neighbour_mean(theta)
            new_theta = rhs / (den[..., None] + reg)
            if texture is not None:
                # texture samples: a prefix of the texture vertices, denser on finer levels
                n_use = n_t if texture_counts is None else min(n_t, texture_counts[level])
                lo_t = len(pts) - n_t
                xt = pts[lo_t:lo_t + n_use] + disp_pts[lo_t:lo_t + n_use]
                g, rt, gamma, _ = _texture_forces(texture, surface, xt, level, n_use)
                gamma = gamma * (texture.weight * max(int(ok.sum()), 1) / max(int((gamma > 0).sum()), 1))
                num_t = np.zeros_like(theta)
                mat = np.zeros(lattice.shape + (6,))
                _accumulate_texture(wts.base[lo_t:lo_t + n_use], wts.weights[lo_t:lo_t + n_use], g, rt, gamma,
                                    num_t, mat)
                live = np.flatnonzero((mat[..., 0] + mat[..., 3] + mat[..., 5]).ravel() > 0)
                mv = mat.reshape(-1, 6)[live]
                m = mv[:, [0, 1, 2, 1, 3, 4, 2, 4, 5]].reshape(-1, 3, 3)
                th = theta.reshape(-1, 3)[live]
                r_live = rhs.reshape(-1, 3)[live] + num_t.reshape(-1, 3)[live] + np.einsum("nij,nj->ni", m, th)
                m = m + (den.ravel()[live] + reg)[:, None, None] * np.eye(3)
                nt = new_theta.reshape(-1, 3)
                nt[live] = np.linalg.solve(m, r_live[..., None])[..., 0]
            delta = new_theta - theta
            theta = new_theta
            d_pts = evaluate_ffd(wts, delta)
            disp_pts += d_pts
            if ok.any():
                rms = float(np.sqrt(np.mean(phi[ok] ** 2)))
            inlier_fraction = float(ok.mean())
            moved = float(np.sqrt((d_pts[:n_s] ** 2).sum(1).max())) if n_s else 0.0
        levels.append((lattice, theta))
    out = x0.copy()
    for lattice, theta in levels:
        _evaluate(*_weights_tuple(lattice_weights(x0, lattice)), theta, out)
    return LocalResult(vertices=out, rms=rms, inlier_fraction=inlier_fraction, n_iter=n_iter,
                       converged=bool(moved < tol))


def _weights_tuple(w: LatticeWeights):
    return w.base, w.weights
