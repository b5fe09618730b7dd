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

import numpy as np

from tracker.registration.surface import ScanSurface, closest_points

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


def rotation_from_vector(omega: np.ndarray) -> np.ndarray:
    """(3, 3) rotation ``exp([omega]x)`` (Rodrigues), ``omega`` in radians."""
    w = np.asarray(omega, dtype=np.float64)
    theta = float(np.linalg.norm(w))
    k = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if theta < 1e-12:
        return np.eye(3) + k
    k /= theta
    return np.eye(3) + np.sin(theta) * k + (1.0 - np.cos(theta)) * (k @ k)


def huber_weights(residual: np.ndarray, delta: float) -> np.ndarray:
    """IRLS weights of the Huber loss: 1 inside ``delta``, ``delta/|r|`` outside."""
    a = np.abs(residual)
    return np.where(a <= delta, 1.0, delta / np.maximum(a, 1e-12))


def _quantile(values: np.ndarray, q: float) -> float:
    """``np.quantile(values, q)`` (linear interpolation) by one partial sort."""
    n = len(values)
    pos = q * (n - 1)
    k = int(np.floor(pos))
    if k + 1 >= n:
        return float(np.max(values))
    part = np.partition(values, (k, k + 1))
    return float(part[k] + (pos - k) * (part[k + 1] - part[k]))


def _cross(u: np.ndarray, v: np.ndarray, out: np.ndarray) -> None:
    """Row-wise ``u x v`` of two (N, 3) arrays into ``out[:, :3]``."""
    out[:, 0] = u[:, 1] * v[:, 2] - u[:, 2] * v[:, 1]
    out[:, 1] = u[:, 2] * v[:, 0] - u[:, 0] * v[:, 2]
    out[:, 2] = u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]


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
    nrm = None if normals is None else np.asarray(normals, dtype=np.float64)
    converged = False
    rms, inlier_fraction = np.inf, 0.0
    n_iter = 0
    for n_iter in range(1, max_iter + 1):
        x = p @ r.T + t
        xn = None if nrm is None else nrm @ r.T
        c = closest_points(surface, x, xn, max_distance=max_distance, exact=exact)
        res = -c.signed_distance  # n . (c - x)
        ok = c.valid
        if ok.sum() < 6:
            break
        if trim < 1.0:
            cut = _quantile(np.abs(res[ok]), trim)
            ok &= np.abs(res) <= cut
        w = prior * huber_weights(res, huber_mm) * ok
        centroid = (w[:, None] * x).sum(0) / w.sum()
        n = c.normals
        a = np.empty((len(x), 6))
        _cross(x - centroid, n, a)
        a[:, 3:] = n
        h = (a * w[:, None]).T @ a + 1e-9 * np.eye(6)
        g = (a * w[:, None]).T @ res
        delta = np.linalg.solve(h, g)
        dr = rotation_from_vector(delta[:3])
        r = dr @ r
        t = dr @ (t - centroid) + centroid + delta[3:]
        rms = float(np.sqrt((w * res ** 2).sum() / w.sum()))
        inlier_fraction = float(ok.sum() / len(p))
        if np.linalg.norm(delta[:3]) * 100.0 + np.linalg.norm(delta[3:]) < tol * 10:
            converged = True
            break
    return IcpResult(rotation=r, translation=t, rms=rms, inlier_fraction=inlier_fraction, n_iter=n_iter,
                     converged=converged)
