"""Global deformable tracking on the coarse mesh (Huang et al. 2004, Sec. 3).

The model point is ``p_i = R s_i(q) + t`` with ``s = T(q; e)`` the
parametrized coarse face (:class:`tracker.model.FaceModel`), evaluated at the
fine-mesh images of the coarse nodes (so the data term sees the same surface
the fine mesh will have). Each model point feels the 3D force of its closest
scan point, ``f_i = n_i n_i^T (c_i - p_i)`` (the closest-point displacement
projected on the scan normal, point-to-plane; robust Huber weights, border and
far pairs rejected). The generalized force is ``f_g = sum_i J_i^T f_i`` with
``J_i = dp_i/d(omega, tau, q)`` (the rigid pose is part of the generalized
coordinates, as in Metaxas' deformable models), the internal elastic force is
``-kappa q``, and

    q_dot = M^-1 (f_g + F_internal),    q <- q + lambda q_dot

runs until ``|q_dot|`` is about zero. ``M`` is the damping (mass) matrix;
we take the Gauss-Newton matrix ``sum J^T W J + kappa`` (plus a small
Levenberg term), which makes ``lambda = 1`` stable and the iteration converge
in a handful of steps instead of hundreds of plain gradient steps.

References
----------
X. Huang, S. Zhang, Y. Wang, D. Metaxas, D. Samaras, *A hierarchical framework
for high resolution facial expression tracking*, IEEE CVPR Workshop on
Articulated and Nonrigid Motion, 2004 (Sec. 3).
D. Metaxas, D. Terzopoulos, *Shape and nonrigid motion estimation through
physics-based synthesis*, IEEE PAMI 15(6), 1993 (the deformable-model framework).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numba
import numpy as np
import scipy.sparse as sp

from tracker.model.deformation import FaceModel
from tracker.registration.rigid import huber_weights, rotation_from_vector
from tracker.registration.surface import ScanSurface, closest_points
from tracker.registration.texture import TextureTerm, texture_forces

__all__ = ["GlobalResult", "fit_global"]


@dataclass(frozen=True)
class GlobalResult:
    """Result of :func:`fit_global`.

    Attributes
    ----------
    parameters : (P,) float64, the model parameters q
    rotation : (3, 3), translation : (3,) mm, rigid pose (model -> camera)
    coarse_vertices : (Nc, 3) float64, mm, model frame, ``T(q; e)``
    rms : float, mm, point-to-plane RMS of the inliers
    inlier_fraction : float
    n_iter : int
    converged : bool, ``|q_dot|`` fell below the tolerance
    """

    parameters: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    coarse_vertices: np.ndarray
    rms: float
    inlier_fraction: float
    n_iter: int
    converged: bool


def fit_global(model: FaceModel, surface: ScanSurface, parameters: np.ndarray, rotation: np.ndarray,
               translation: np.ndarray, site_matrix: sp.csr_matrix, site_detail: np.ndarray,
               site_weights: np.ndarray | None = None, site_normals: np.ndarray | None = None,
               max_iter: int = 15, step: float = 1.0, max_distance: float = 8.0, huber_mm: float = 1.0,
               tol: float = 1e-3, rigid: bool = True, levenberg: float = 1e-3, exact: bool = False,
               site_correction: bool = False, texture: TextureTerm | None = None, texture_level: int = 0,
               texture_max_view_deg: float = 90.0, texture_every: int = 1) -> GlobalResult:
    """Track the global parameters (and rigid pose) of the face model onto a scan.

    Parameters
    ----------
    model : FaceModel
    surface : ScanSurface
    parameters : (P,) float, initial q (the previous frame's)
    rotation, translation : initial rigid pose (from the rigid ICP stage)
    site_matrix : (K, Nc) sparse, the rows of the subdivision matrix of the
        sites where model points are taken
    site_detail : (K, 3) float, the fine detail offsets at those sites
    site_weights : (K,) float, optional prior weight per site
    site_normals : (K, 3) float, optional model normals (model frame) for
        the normal-compatibility rejection
    max_iter : int, Euler steps at most
    step : float, lambda
    max_distance : float, mm, farther pairs are rejected
    huber_mm : float
    tol : float, convergence when ``|q_dot|`` (mm or rad, rigid part in
        mm at 100 mm lever) is below it; ``q_dot`` as the bounds on q let it
        through (a parameter held at its bound doesn't move)
    rigid : bool, also update the rigid pose
    levenberg : float, relative diagonal damping
    exact : bool, closest points by the k-d tree (see :func:`closest_points`)
    site_correction : bool, the sites are the first K fine vertices: add the model's fine-level
        correction there (:meth:`FaceModel.site_correction`)
    texture : TextureTerm, optional
        The photometric term on the sites (``texture.index`` must be ``0..K-1``, ``carried`` (L, K)): each
        site's linearised brightness-constancy residual against its first-frame texture, on pyramid level
        ``texture_level``, adds a row ``g_i^T R J_i`` (``g_i`` the tangential texture gradient, per mm)
        to the generalized force, the texture samples together weighing ``texture.weight`` times the
        geometric ones (as in :func:`tracker.registration.local_registration`). It sees what the
        distance to the scan can't: the skin's motion along the surface (the mouth corners' in a smile),
        and it holds the parameters to the first frame's texture, so they can't drift.
    texture_level : int, pyramid level of the texture term (0: the most blurred)
    texture_max_view_deg : float, degrees, texture samples seen more obliquely are left out
    texture_every : int, the texture term is sampled and linearised (residuals, rows, their normal
        matrix) on the first Euler step and every ``texture_every`` steps after; in between, each site's
        residual is carried by its linearisation, ``r + g . (x - x_sampled)``, and the rows are kept
        (Gauss-Newton on a fixed linearisation, as Lucas-Kanade's)

    Returns
    -------
    GlobalResult
    """
    q = np.asarray(parameters, dtype=np.float64).copy()
    r = np.asarray(rotation, dtype=np.float64).copy()
    t = np.asarray(translation, dtype=np.float64).copy()
    n_p = model.n_parameters
    k_sites = site_matrix.shape[0]
    prior = np.ones(k_sites) if site_weights is None else np.asarray(site_weights, dtype=np.float64)
    n_rigid = 6 if rigid else 0
    photometric = None if texture is None else _photometric(texture, k_sites, texture_level, texture_max_view_deg)
    converged = False
    rms, inlier_fraction = np.inf, 0.0
    n_iter = 0
    for n_iter in range(1, max_iter + 1):
        s, js = _sites(model, q, site_matrix, site_detail, site_correction)
        x = s @ r.T + t
        xn = None if site_normals is None else site_normals @ r.T
        c = closest_points(surface, x, xn, max_distance=max_distance, exact=exact)
        ok = c.valid
        if ok.sum() < n_p + 6:
            break
        res = -c.signed_distance
        w = prior * huber_weights(res, huber_mm) * ok
        centroid = (w[:, None] * x).sum(0) / w.sum() if rigid else None
        a = _jacobian_rows(c.normals, r, js, x, centroid)
        aw = a * w[:, None]
        h = aw.T @ a
        # Generalized force (sum J^T f); the internal elastic force is added by the Euler step.
        force = aw.T @ res
        if photometric is not None:
            if (n_iter - 1) % texture_every == 0:
                linear = _linearise_texture(texture, surface, photometric, x, js, r, centroid)
            h, force = _add_texture(h, force, linear, x, texture.weight * float(w.sum()))
        q_dot = _velocity(h, force, q, model.stiffness, n_rigid, levenberg)
        q_new = np.clip(q + step * q_dot[n_rigid:], model.lower, model.upper)
        # the parameter velocity that the bounds let through: at a bound that pushes on, q (and so the
        # whole iteration) stays where it is, which is converged
        speed = np.abs(q_new - q).max() / step if n_p else 0.0
        q = q_new
        if rigid:
            dr = rotation_from_vector(step * q_dot[:3])
            r = dr @ r
            t = dr @ (t - centroid) + centroid + step * q_dot[3:6]
        rms = float(np.sqrt((w * res ** 2).sum() / max(w.sum(), 1e-12)))
        inlier_fraction = float(ok.sum() / k_sites)
        if rigid:
            speed = max(speed, np.linalg.norm(q_dot[:3]) * 100.0, np.linalg.norm(q_dot[3:6]))
        if speed < tol:
            converged = True
            break
    coarse = model.coarse(q)
    return GlobalResult(parameters=q, rotation=r, translation=t, coarse_vertices=coarse, rms=rms,
                        inlier_fraction=inlier_fraction, n_iter=n_iter, converged=converged)


class _Photometric(NamedTuple):
    """The texture term's fixed part: pyramid level, carried texture (K,) and the view test's cosine."""

    level: int
    carried: np.ndarray
    min_cos: float


class _TextureLinearisation(NamedTuple):
    """The texture term linearised at the sites' positions of one Euler step.

    Attributes
    ----------
    rows : (T,) int64, the sites with a texture sample
    gradient : (T, 3) float64, per mm, their tangential texture gradients ``g_i``
    positions : (T, 3) float64, mm, where they were sampled
    minus_residual : (T,) float64, minus their brightness-constancy residuals there
    weighted_rows : (T, 6 + P) or (T, P) float64, their rows ``g_i^T dx_i/d(pose, q)`` times their weights
    normal_matrix : square float64, ``sum gamma_i a_i a_i^T`` of those rows
    """

    rows: np.ndarray
    gradient: np.ndarray
    positions: np.ndarray
    minus_residual: np.ndarray
    weighted_rows: np.ndarray
    normal_matrix: np.ndarray


def _photometric(texture: TextureTerm, k_sites: int, texture_level: int, texture_max_view_deg: float) -> _Photometric:
    """The texture term on the sites, checked: its index must be the sites 0..K-1."""
    tidx = np.asarray(texture.index)
    if tidx.shape != (k_sites,) or not np.array_equal(tidx, np.arange(k_sites)):
        raise ValueError(f"texture: expected the sites 0..{k_sites - 1} as its index, got {tidx.shape} indices")
    lev = min(int(texture_level), texture.pyramid.n_levels - 1, texture.carried.shape[0] - 1)
    return _Photometric(level=lev, carried=np.ascontiguousarray(texture.carried[lev], dtype=np.float64),
                        min_cos=float(np.cos(np.deg2rad(texture_max_view_deg))))


def _sites(model: FaceModel, q: np.ndarray, site_matrix: sp.csr_matrix, site_detail: np.ndarray,
           site_correction: bool) -> tuple[np.ndarray, np.ndarray]:
    """The model points at the sites, (K, 3) mm model frame, and their Jacobians ``ds/dq`` (K, 3, P)."""
    ev = model.evaluate(q)
    k_sites = site_matrix.shape[0]
    s = np.asarray(site_matrix @ ev.vertices) + site_detail
    js = np.asarray(site_matrix @ ev.jacobian.reshape(ev.jacobian.shape[0], -1)).reshape(k_sites, 3, model.n_parameters)
    if site_correction:
        # the fine-level weights (the lips' separation) at the sites, the first K fine vertices
        sc = model.site_correction(q, k_sites)
        s[sc.index] += sc.correction
        js[sc.index] += sc.jacobian
    return s, js


def _jacobian_rows(directions: np.ndarray, r: np.ndarray, js: np.ndarray, x: np.ndarray,
                   centroid: np.ndarray | None) -> np.ndarray:
    """Per site, the row ``d_i^T dx_i/d(omega, tau, q)`` of a direction ``d_i`` (K, 3), camera frame: the
    rotation about ``centroid`` and the translation first, when the pose is fitted (``centroid`` given)."""
    # d . (R dp/dq) = (R^T d) . dp/dq: the directions rotated into the model frame
    cols = [_directional_derivatives(np.ascontiguousarray(directions @ r), np.ascontiguousarray(js))]
    if centroid is not None:
        cols = [np.cross(x - centroid, directions), directions] + cols
    return np.concatenate(cols, axis=1)


@numba.njit(cache=True, nogil=True)
def _directional_derivatives(d, js):
    """(K, P): ``sum_i d[k, i] js[k, i, p]``, each site's derivative along its direction (einsum "ki,kip->kp")."""
    k_sites, n_p = js.shape[0], js.shape[2]
    out = np.empty((k_sites, n_p))
    for k in range(k_sites):
        d0, d1, d2 = d[k, 0], d[k, 1], d[k, 2]
        for p in range(n_p):
            out[k, p] = d0 * js[k, 0, p] + d1 * js[k, 1, p] + d2 * js[k, 2, p]
    return out


def _linearise_texture(texture: TextureTerm, surface: ScanSurface, photometric: _Photometric, x: np.ndarray,
                       js: np.ndarray, r: np.ndarray, centroid: np.ndarray | None) -> _TextureLinearisation:
    """Sample the texture term at the sites ``x`` and linearise it: the residuals, their rows
    ``g_i^T dx_i/d(pose, q)`` and the normal matrix."""
    g_all, minus_r_all, gamma_all, _ = texture_forces(texture, surface, x, photometric.level, photometric.carried,
                                                       min_cos=photometric.min_cos, reliability=texture.reliability)
    t_rows = np.flatnonzero(gamma_all > 0)
    g_t = g_all[t_rows]
    a_t = _jacobian_rows(g_t, r, js[t_rows], x[t_rows], centroid)
    at_w = a_t * gamma_all[t_rows][:, None]
    return _TextureLinearisation(rows=t_rows, gradient=g_t, positions=x[t_rows], minus_residual=minus_r_all[t_rows],
                                 weighted_rows=at_w, normal_matrix=at_w.T @ a_t)


def _add_texture(h: np.ndarray, force: np.ndarray, linear: _TextureLinearisation, x: np.ndarray,
                 weight: float) -> tuple[np.ndarray, np.ndarray]:
    """The normal matrix and generalized force with the texture term added, its residuals carried by their
    linearisation to where the sites ``x`` are now; the texture samples together weigh ``weight``."""
    if not len(linear.rows):
        return h, force
    minus_r = linear.minus_residual - np.einsum("ki,ki->k", linear.gradient, x[linear.rows] - linear.positions)
    scale = weight / len(linear.rows)
    return h + scale * linear.normal_matrix, force + scale * (linear.weighted_rows.T @ minus_r)


def _velocity(h: np.ndarray, force: np.ndarray, q: np.ndarray, kappa: np.ndarray, n_rigid: int,
              levenberg: float) -> np.ndarray:
    """``q_dot = M^-1 (f_g + F_internal)``: the generalized force ``force`` plus the internal elastic force
    ``-kappa q``, under the damping matrix ``M`` (the normal matrix ``h`` plus the stiffness and a small
    Levenberg term)."""
    force = force.copy()
    force[n_rigid:] -= kappa * q
    damping = np.zeros(n_rigid + len(kappa))
    damping[n_rigid:] = kappa
    m = h + np.diag(damping + levenberg * np.diag(h).mean() * 1e-2 + 1e-9)
    return np.linalg.solve(m, force)
