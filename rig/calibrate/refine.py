"""Corner refinement in a fronto-parallel view of the board.

After a first calibration, each pose's texture image is resampled on a grid
of the board plane through the camera model and the board's estimated pose
(Datta, Kim & Kanade, "Accurate camera calibration using iterative refinement
of control points", 2009). In that view every corner is an undistorted,
axis-aligned checker corner, whatever the tilt and the lens, so it can be
located by fitting its exact shape rather than by :func:`cv2.cornerSubPix`'s
gradient test (which perspective, lens distortion and shading all bias):

    I(x, y) = (1 + g_x dx + g_y dy) * (a + b * erf(dx / (sqrt(2) s_x)) * erf(dy / (sqrt(2) s_y)))

with ``dx = x - x0``, ``dy = y - y0``: a blurred saddle (``a`` the mean level,
``b`` the half contrast, ``s_x, s_y`` the blur) under a linear shading
gradient ``g``. Gauss-Newton fits the 8 parameters of all corners at once over
a square window that stays inside the white gap between the corner and the
ArUco markers. The fitted board point is projected back to the camera image.

References
----------
A. Datta, J.-S. Kim, T. Kanade, *Accurate camera calibration using iterative
refinement of control points*, ICCV Workshops 2009.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from scipy.special import erf

from rig.calibrate.target import ChArUcoTarget
from rig.calibration import project

__all__ = ["fronto_parallel_corners", "fit_saddles"]

_SQRT2 = math.sqrt(2.0)
_GRADIENT_SCALE = 100.0  # shading gradients are fitted per 100 px, for a well-scaled normal matrix


def fit_saddles(patches: np.ndarray, half_window: int, *, iterations: int = 12) -> np.ndarray:
    """Fit the blurred-saddle model to square patches centred on the predicted corners.

    Parameters
    ----------
    patches : (K, 2 h + 1, 2 h + 1) float, the view round each corner; the predicted corner is
        at the centre pixel, offsets ``dx, dy`` in ``-h .. h`` pixels
    half_window : int, ``h``
    iterations : Gauss-Newton iterations (lightly Levenberg-damped)

    Returns
    -------
    (K, 2) float64, the fitted corner's offset (dx, dy) from the centre, pixels; NaN where the fit
    failed (did not converge, moved more than a quarter of the window, or lost the saddle's contrast)
    """
    h = int(half_window)
    patches = np.asarray(patches, np.float64)
    if patches.ndim != 3 or patches.shape[1:] != (2 * h + 1, 2 * h + 1):
        raise ValueError(f"patches: expected (K, {2 * h + 1}, {2 * h + 1}), got shape {patches.shape}")
    k = len(patches)
    if k == 0:
        return np.zeros((0, 2))
    patch = patches.reshape(k, -1)
    dy, dx = np.mgrid[-h:h + 1, -h:h + 1]
    xs, ys = dx.ravel()[None, :].astype(np.float64), dy.ravel()[None, :].astype(np.float64)
    p = np.zeros((k, 8))  # x0 y0 a b sx sy gx gy
    p[:, 2] = patch.mean(axis=1)
    p[:, 3] = ((patch - p[:, 2:3]) * np.sign(xs) * np.sign(ys)).mean(axis=1)
    p[:, 4:6] = 1.5
    converged = np.zeros(k, bool)
    jac = np.empty(patch.shape + (8,))
    for _ in range(iterations):
        ux, uy = xs - p[:, 0:1], ys - p[:, 1:2]
        sx, sy = p[:, 4:5], p[:, 5:6]
        ex, ey = erf(ux / (_SQRT2 * sx)), erf(uy / (_SQRT2 * sy))
        gx_ = math.sqrt(2 / math.pi) / sx * np.exp(-ux ** 2 / (2 * sx ** 2))
        gy_ = math.sqrt(2 / math.pi) / sy * np.exp(-uy ** 2 / (2 * sy ** 2))
        shade = 1 + (p[:, 6:7] * ux + p[:, 7:8] * uy) / _GRADIENT_SCALE
        saddle = p[:, 2:3] + p[:, 3:4] * ex * ey
        resid = patch - shade * saddle
        b = p[:, 3:4]
        jac[..., 0] = -shade * b * gx_ * ey - saddle * p[:, 6:7] / _GRADIENT_SCALE
        jac[..., 1] = -shade * b * ex * gy_ - saddle * p[:, 7:8] / _GRADIENT_SCALE
        jac[..., 2] = shade
        jac[..., 3] = shade * ex * ey
        jac[..., 4] = -shade * b * ey * gx_ * ux / sx
        jac[..., 5] = -shade * b * ex * gy_ * uy / sy
        jac[..., 6] = saddle * ux / _GRADIENT_SCALE
        jac[..., 7] = saddle * uy / _GRADIENT_SCALE
        jt = jac.transpose(0, 2, 1)
        normal = jt @ jac
        normal += 1e-6 * np.diagonal(normal, axis1=1, axis2=2)[:, :, None] * np.eye(8)
        rhs = jt @ resid[..., None]
        try:
            step = np.linalg.solve(normal, rhs)[..., 0]
        except np.linalg.LinAlgError:
            return np.full((k, 2), np.nan)
        step[:, :2] = np.clip(step[:, :2], -1.0, 1.0)
        p += step
        p[:, 4:6] = np.clip(p[:, 4:6], 0.3, h)
        converged = np.abs(step[:, :2]).max(axis=1) < 1e-4
        if converged.all():
            break
    moved = np.hypot(p[:, 0], p[:, 1])
    ok = converged & np.isfinite(p).all(axis=1) & (moved <= 0.25 * h) & (np.abs(p[:, 3]) > 0.05 * np.abs(p[:, 2]))
    out = p[:, :2].copy()
    out[~ok] = np.nan
    return out


def fronto_parallel_corners(texture, target: ChArUcoTarget, ids, board_to_camera, camera_matrix, camera_distortion,
                            *, upsample: float = 1.5, window_fraction: float = 0.9) -> np.ndarray:
    """Re-find corners in a fronto-parallel view of the board (see the module's notes).

    Parameters
    ----------
    texture : (H, W) float, DN, the pose's fringe-free image
    target : ChArUcoTarget
    ids : (K,) int, the corners to refine
    board_to_camera : (4, 4) float64, the board's pose (mm), from a first calibration
    camera_matrix, camera_distortion : that calibration's camera model
    upsample : view pixels per camera pixel (at the board's mean distance)
    window_fraction : half window as a fraction of the white gap between a corner and the markers

    Returns
    -------
    (K, 2) float64, camera pixels (distorted image); NaN for a corner whose window leaves the
    image or whose fit failed
    """
    texture = np.ascontiguousarray(texture, np.float32)
    if texture.ndim != 2:
        raise ValueError(f"texture: expected a 2-D image, got shape {texture.shape}")
    ids = np.asarray(ids, np.int64).ravel()
    if len(ids) == 0:
        return np.zeros((0, 2))
    pose = np.asarray(board_to_camera, np.float64)
    if pose.shape != (4, 4):
        raise ValueError(f"board_to_camera: expected a (4, 4) transform, got shape {pose.shape}")
    if not (0 < window_fraction <= 1 and upsample > 0):
        raise ValueError(f"window_fraction, upsample: expected (0, 1] and > 0, got {window_fraction}, {upsample}")
    obj = target.object_points()[ids]
    rot, trans = pose[:3, :3], pose[:3, 3]
    depth = float(np.mean((obj @ rot.T + trans)[:, 2]))
    focal = float(np.sqrt(camera_matrix[0, 0] * camera_matrix[1, 1]))
    scale = upsample * focal / depth  # view pixels per mm
    gap = (target.square_mm - target.marker_mm) / 2 * scale
    half = int(max(2, math.floor(window_fraction * gap)))
    offsets = np.arange(-half, half + 1) / scale
    # board points of each corner's window: (K, n, n, 3)
    grid = np.zeros((len(ids), 2 * half + 1, 2 * half + 1, 3))
    grid[..., 0] = obj[:, 0, None, None] + offsets[None, None, :]
    grid[..., 1] = obj[:, 1, None, None] + offsets[None, :, None]
    pix = project(grid.reshape(-1, 3) @ rot.T + trans, camera_matrix, camera_distortion)
    pix = pix.reshape(len(ids), -1, 2)
    h, w = texture.shape
    with np.errstate(invalid="ignore"):
        inside = (np.isfinite(pix).all(axis=2) & (pix[..., 0] >= 1) & (pix[..., 0] <= w - 2) & (pix[..., 1] >= 1)
                  & (pix[..., 1] <= h - 2)).all(axis=1)
    out = np.full((len(ids), 2), np.nan)
    if not inside.any():
        return out
    maps = pix[inside].astype(np.float32)
    patches = cv2.remap(texture, maps[..., 0], maps[..., 1], cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
    found = fit_saddles(patches.reshape(-1, 2 * half + 1, 2 * half + 1), half)
    good = np.isfinite(found).all(axis=1)
    idx = np.nonzero(inside)[0][good]
    board = np.concatenate([obj[idx, :2] + found[good] / scale, np.zeros((len(idx), 1))], axis=1)
    out[idx] = project(board @ rot.T + trans, camera_matrix, camera_distortion)
    return out
