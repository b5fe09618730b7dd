"""Rigid alignment: similarity from landmarks (Umeyama) and robust point-to-plane ICP.

References
----------
S. Umeyama, *Least-squares estimation of transformation parameters between
two point patterns*, IEEE PAMI 13(4), 1991.
Y. Chen, G. Medioni, *Object modelling by registration of multiple range
images*, 1992 (point-to-plane); K.-L. Low, *Linear least-squares optimization
for point-to-plane ICP*, 2004 (the small-angle linearisation).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from tracker.registration.surface import ScanSurface, closest_points, projective_correspondences

__all__ = ["SimilarityTransform", "IcpResult", "umeyama", "rigid_icp", "rotation_from_vector", "huber_weights"]


@dataclass(frozen=True)
class SimilarityTransform:
    """``y = scale * rotation @ x + translation`` (mm)."""

    rotation: np.ndarray
    translation: np.ndarray
    scale: float

    def apply(self, points: np.ndarray) -> np.ndarray:
        return self.scale * np.asarray(points) @ self.rotation.T + self.translation


@dataclass(frozen=True)
class IcpResult:
    """Result of :func:`rigid_icp`.

    Attributes
    ----------
    rotation : (3, 3), translation : (3,) mm — maps the input points onto the
        scan: ``x' = rotation @ x + translation``
    rms : float, mm, point-to-plane RMS of the inliers
    inlier_fraction : float in [0, 1]
    n_iter : int
    converged : bool
    """

    rotation: np.ndarray
    translation: np.ndarray
    rms: float
    inlier_fraction: float
    n_iter: int
    converged: bool


def umeyama(source: np.ndarray, target: np.ndarray, with_scale: bool = True) -> SimilarityTransform:
    """Least-squares similarity (or rigid) transform from ``source`` to ``target``.

    Parameters
    ----------
    source, target : (N, 3) float, N >= 3 corresponding points, not collinear
    with_scale : bool

    Returns
    -------
    SimilarityTransform
    """
    src = np.asarray(source, dtype=np.float64)
    dst = np.asarray(target, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or src.shape[0] < 3:
        raise ValueError(f"source, target: expected two (N, 3) arrays with N >= 3, got {src.shape} and {dst.shape}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    cov = b.T @ a / len(src)
    u, sv, vt = np.linalg.svd(cov)
    if sv[1] < 1e-9 * max(sv[0], 1e-300):
        raise ValueError("source: expected at least 3 non-collinear points, got (nearly) collinear ones")
    d = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        d[2] = -1.0
    r = u @ np.diag(d) @ vt
    var_s = (a ** 2).sum() / len(src)
    scale = float((sv * d).sum() / var_s) if with_scale else 1.0
    t = mu_d - scale * r @ mu_s
    return SimilarityTransform(rotation=r, translation=t, scale=scale)


@numba.njit(cache=True, nogil=True)
def _rodrigues(w):
    """(3, 3) ``exp([w]x)`` of a (3,) float64 rotation vector (radians)."""
    theta = np.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
    k = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if theta < 1e-12:
        return np.eye(3) + k
    k /= theta
    return np.eye(3) + np.sin(theta) * k + (1.0 - np.cos(theta)) * (k @ k)


def rotation_from_vector(omega: np.ndarray) -> np.ndarray:
    """(3, 3) rotation ``exp([omega]x)`` (Rodrigues), ``omega`` (3,) in radians."""
    w = np.asarray(omega, dtype=np.float64)
    if w.shape != (3,):
        raise ValueError(f"omega: expected a (3,) rotation vector, got shape {w.shape}")
    return _rodrigues(w)


def huber_weights(residual: np.ndarray, delta: float) -> np.ndarray:
    """IRLS weights of the Huber loss: 1 inside ``delta``, ``delta/|r|`` outside."""
    a = np.abs(residual)
    return np.where(a <= delta, 1.0, delta / np.maximum(a, 1e-12))


@numba.njit(cache=True, nogil=True)
def _trim_cut(res, valid, n_valid, trim):
    """The ``trim`` quantile of ``|res|`` over the ``n_valid`` valid pairs (linear interpolation, as
    ``np.quantile``)."""
    vals = np.empty(n_valid)
    k = 0
    for i in range(res.shape[0]):
        if valid[i]:
            vals[k] = abs(res[i])
            k += 1
    vals.sort()
    pos = trim * (n_valid - 1)
    lo = int(np.floor(pos))
    if lo + 1 >= n_valid:
        return vals[n_valid - 1]
    return vals[lo] + (pos - lo) * (vals[lo + 1] - vals[lo])


@numba.njit(cache=True, nogil=True)
def _point_to_plane_system(x, normals, res, valid, prior, trim, huber_mm):
    """One ICP step's linearised point-to-plane system, the robust weights as :func:`rigid_icp` states them.

    The valid pairs are trimmed to the ``trim`` quantile of ``|res|`` (linear interpolation, as
    ``np.quantile``), weighted by ``prior`` and the Huber loss; ``a_i = ((x_i - centroid) x n_i, n_i)``
    about the weighted centroid. Returns ``(n_valid, h, g, centroid, rms, n_inliers)``: the valid pairs
    before trimming, ``h = sum w a a^T + 1e-9 I`` (6, 6), ``g = sum w a res`` (6,), the centroid (3,),
    the weighted RMS of ``res`` (inf when no kept pair has weight) and the pairs kept.
    """
    n = x.shape[0]
    n_valid = 0
    for i in range(n):
        if valid[i]:
            n_valid += 1
    h = np.zeros((6, 6))
    g = np.zeros(6)
    centroid = np.zeros(3)
    if n_valid < 6:
        return n_valid, h, g, centroid, np.inf, 0
    cut = _trim_cut(res, valid, n_valid, trim) if trim < 1.0 else np.inf
    w = np.zeros(n)
    sw = 0.0
    n_inliers = 0
    for i in range(n):
        a = abs(res[i])
        if valid[i] and a <= cut:
            w[i] = prior[i] * (1.0 if a <= huber_mm else huber_mm / max(a, 1e-12))
            sw += w[i]
            n_inliers += 1
            centroid[0] += w[i] * x[i, 0]
            centroid[1] += w[i] * x[i, 1]
            centroid[2] += w[i] * x[i, 2]
    if not sw > 0.0:  # every kept pair has zero prior weight: nothing pulls
        for u in range(6):
            h[u, u] = 1e-9
        return n_valid, h, g, centroid, np.inf, n_inliers
    centroid /= sw
    row = np.empty(6)
    sr2 = 0.0
    for i in range(n):
        wi = w[i]
        if wi == 0.0:
            continue
        dx, dy, dz = x[i, 0] - centroid[0], x[i, 1] - centroid[1], x[i, 2] - centroid[2]
        n0, n1, n2 = normals[i, 0], normals[i, 1], normals[i, 2]
        row[0] = dy * n2 - dz * n1
        row[1] = dz * n0 - dx * n2
        row[2] = dx * n1 - dy * n0
        row[3] = n0
        row[4] = n1
        row[5] = n2
        ri = res[i]
        sr2 += wi * ri * ri
        for u in range(6):
            wu = wi * row[u]
            g[u] += wu * ri
            for v in range(u, 6):
                h[u, v] += wu * row[v]
    for u in range(6):
        h[u, u] += 1e-9
        for v in range(u):
            h[u, v] = h[v, u]
    return n_valid, h, g, centroid, np.sqrt(sr2 / sw), n_inliers


@numba.njit(cache=True, nogil=True)
def _pose_update(h, g, centroid, r, t, tol):
    """Solve the point-to-plane system ``h delta = g`` for a small rotation about ``centroid`` and a
    translation, and apply it to the pose (r, t). Returns (rotation, translation, converged): converged
    when the update is below ``tol`` (mm and radians, the rotation weighted by 100 mm)."""
    delta = np.linalg.solve(h, g)
    dr = _rodrigues(delta[:3])
    r = dr @ r
    t = dr @ (t - centroid) + centroid + delta[3:]
    size = np.sqrt(delta[0] ** 2 + delta[1] ** 2 + delta[2] ** 2) * 100.0 + np.sqrt(
        delta[3] ** 2 + delta[4] ** 2 + delta[5] ** 2)
    return r, t, size < tol * 10


@numba.njit(cache=True, nogil=True)
def _projective_icp(p, p_normals, r, t, prior, max_iter, max_distance, cos_min, trim, huber_mm, tol, points,
                    normals, border, grid_points, grid, fx, fy, cx, cy, stride, window, error_px):
    """:func:`rigid_icp`'s iterations on an organized scan (projective closest points), in one call.
    Returns ``(rotation, translation, rms, n_inliers, n_iter, converged)``."""
    n = p.shape[0]
    has_normals = p_normals.shape[0] > 0
    x = np.empty((n, 3))
    xn = np.empty((n if has_normals else 0, 3))
    idx = np.empty(n, np.int64)
    pts = np.empty((n, 3))
    nrm = np.empty((n, 3))
    dist = np.empty(n)
    signed = np.empty(n)
    valid = np.empty(n, np.bool_)
    res = np.empty(n)
    rms = np.inf
    n_kept = 0
    n_iter = 0
    converged = False
    for it in range(1, max_iter + 1):
        n_iter = it
        for i in range(n):
            for a in range(3):
                x[i, a] = r[a, 0] * p[i, 0] + r[a, 1] * p[i, 1] + r[a, 2] * p[i, 2] + t[a]
                if has_normals:
                    xn[i, a] = r[a, 0] * p_normals[i, 0] + r[a, 1] * p_normals[i, 1] + r[a, 2] * p_normals[i, 2]
        projective_correspondences(x, xn, cos_min, points, normals, border, grid_points, grid, fx, fy, cx, cy,
                                   stride, window, error_px, max_distance, idx, pts, nrm, dist, signed, valid)
        for i in range(n):
            res[i] = -signed[i]  # n . (c - x)
        n_valid, h, g, centroid, step_rms, n_inliers = _point_to_plane_system(x, nrm, res, valid, prior, trim,
                                                                               huber_mm)
        if n_valid < 6:
            break
        r, t, converged = _pose_update(h, g, centroid, r, t, tol)
        rms = step_rms
        n_kept = n_inliers
        if converged:
            break
    return r, t, rms, n_kept, n_iter, converged


def rigid_icp(surface: ScanSurface, points: np.ndarray, normals: np.ndarray | None = None,
              rotation: np.ndarray | None = None, translation: np.ndarray | None = None,
              weights: np.ndarray | None = None, max_iter: int = 30, max_distance: float = 10.0,
              trim: float = 0.9, huber_mm: float = 1.0, tol: float = 1e-4, exact: bool = False) -> IcpResult:
    """Robust point-to-plane ICP of model points onto a scan.

    Each iteration pairs every (transformed) model point with its closest scan
    point, rejects pairs on the scan's border, farther than ``max_distance``
    or with incompatible normals (hair, neck, holes and the scan border then
    pull nothing), keeps the ``trim`` fraction with the smallest residuals,
    weights them by the Huber loss and solves the linearised point-to-plane
    problem for a small rotation about the centroid and a translation.

    Parameters
    ----------
    surface : ScanSurface
    points : (N, 3) float, mm, model points in the frame of the initial pose
    normals : (N, 3) float, optional, model normals (rotated with the points)
    rotation, translation : initial pose (identity, zero by default)
    weights : (N,) float, optional, prior weight of each model point (e.g.
        low on the mouth, high on the forehead and nose bridge)
    max_iter, max_distance (mm), trim (fraction kept), huber_mm, tol (update
        size in mm and radians for convergence)

    exact : bool, closest points by the k-d tree (see :func:`closest_points`)

    Returns
    -------
    IcpResult
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 6:
        raise ValueError(f"points: expected (N, 3) with N >= 6, got shape {p.shape}")
    r = np.eye(3) if rotation is None else np.asarray(rotation, dtype=np.float64).copy()
    t = np.zeros(3) if translation is None else np.asarray(translation, dtype=np.float64).copy()
    prior = np.ones(len(p)) if weights is None else np.asarray(weights, dtype=np.float64)
    if prior.shape != (len(p),):
        raise ValueError(f"weights: expected shape ({len(p)},), one per point, got {prior.shape}")
    nrm = None if normals is None else np.asarray(normals, dtype=np.float64)
    if nrm is not None and nrm.shape != p.shape:
        raise ValueError(f"normals: expected shape {p.shape} to match points, got {nrm.shape}")
    if r.shape != (3, 3) or t.shape != (3,):
        raise ValueError(f"rotation, translation: expected (3, 3) and (3,), got {r.shape} and {t.shape}")
    if surface.grid is not None and not exact:
        fx, fy, cx, cy = surface.projection
        r, t, rms, n_kept, n_iter, converged = _projective_icp(
            np.ascontiguousarray(p), np.zeros((0, 3)) if nrm is None else np.ascontiguousarray(nrm), r, t,
            np.ascontiguousarray(prior), int(max_iter), float(max_distance), float(np.cos(np.deg2rad(60.0))),
            float(trim), float(huber_mm), float(tol), surface.points, surface.normals, surface.border,
            surface.grid_points, surface.grid, fx, fy, cx, cy, surface.stride, surface.window,
            float(surface.pinhole_error_px))
        return IcpResult(rotation=r, translation=t, rms=float(rms), inlier_fraction=float(n_kept / len(p)),
                         n_iter=int(n_iter), converged=bool(converged))
    converged = False
    rms, inlier_fraction = np.inf, 0.0
    n_iter = 0
    for n_iter in range(1, max_iter + 1):
        x = p @ r.T + t
        xn = None if nrm is None else nrm @ r.T
        c = closest_points(surface, x, xn, max_distance=max_distance, exact=exact)
        res = -c.signed_distance  # n . (c - x)
        n_valid, h, g, centroid, step_rms, n_inliers = _point_to_plane_system(x, c.normals, res, c.valid, prior,
                                                                               float(trim), float(huber_mm))
        if n_valid < 6:
            break
        r, t, converged = _pose_update(h, g, centroid, r, t, float(tol))
        converged = bool(converged)
        rms = float(step_rms)
        inlier_fraction = float(n_inliers / len(p))
        if converged:
            break
    return IcpResult(rotation=r, translation=t, rms=rms, inlier_fraction=inlier_fraction, n_iter=n_iter,
                     converged=converged)
