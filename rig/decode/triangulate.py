"""Triangulation of camera pixels against the projector's surfaces of equal phase.

Each camera pixel sees along a ray ``X(z) = z * (x, y, 1)`` (camera frame, mm;
``(x, y)`` the undistorted normalized coordinates of the pixel centre). Along
that ray the projector coordinate across the fringes (column ``u`` for
vertical fringes, row ``v`` for horizontal ones) is a smooth, monotonic
function of depth that includes the projector's lens distortion: a column of
the distorted projector image is not a plane, so the classic ray-plane
intersection would be off by up to a few tenths of a millimetre at the edges
of the field with the simulated projector's ``k1 = -0.02``.

For every pixel, :func:`phase_to_depth_table` samples that function exactly
(the full OpenCV lens model, k1 k2 p1 p2 k3) over the working range of
depths and fits depth as a rational function of the normalized projector
coordinate ``t = (c - c_mid) * c_scale`` (``t`` in [-1, 1] over the depth
range)::

    z = (1 + q t) / (p0 + p1 t + p2 t^2 + p3 t^3)

which is exact for a pinhole projector (the plane of a column is a Moebius
map of depth along a ray, with p2 = p3 = 0) and absorbs the distortion in the
higher terms. The fit is checked against the exact model half-way between
the samples, in float32 as it is used; its worst depth error is reported in
:attr:`PhaseToDepth.fit_error_mm`. Decoding a pixel is then a Horner
polynomial and one division: ``c = Phi * pitch / (2 pi)``, ``z(t)``,
``xyz = z * (x, y, 1)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rig.calibration import Calibration
from rig.decode.errors import DecodeError
from rig.patterns import Orientation, PatternSpec

__all__ = [
    "distort_normalized",
    "undistort_normalized",
    "pixel_to_normalized",
    "camera_ray_grid",
    "PhaseToDepth",
    "phase_to_depth_table",
    "triangulate",
    "TABLE_FIELDS",
    "ordering_sign",
]

#: Layout of the last axis of :attr:`PhaseToDepth.table`.
TABLE_FIELDS = ("p0", "p1", "p2", "p3", "q", "c_mid", "c_scale", "ray_x", "ray_y")

_DEGREE = 3
_N_SAMPLES = 16
_MAX_MM_PER_PX = 10.0  # pixels whose depth changes more per projector pixel than this (no parallax) are not triangulated


def distort_normalized(x, y, distortion) -> tuple[np.ndarray, np.ndarray]:
    """Apply the OpenCV lens model (k1 k2 p1 p2 k3) to undistorted normalized coordinates.

    Parameters
    ----------
    x, y : array_like, float64, normalized image coordinates (X/Z, Y/Z)
    distortion : (5,) k1 k2 p1 p2 k3

    Returns
    -------
    (xd, yd) : float64 arrays of the broadcast shape, distorted normalized coordinates.
    """
    k1, k2, p1, p2, k3 = (float(v) for v in np.asarray(distortion, np.float64).ravel()[:5])
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return xd, yd


def undistort_normalized(xd, yd, distortion, *, max_iter: int = 30,
                         tol: float = 1e-13) -> tuple[np.ndarray, np.ndarray]:
    """Invert :func:`distort_normalized` by Newton's method (analytic Jacobian).

    Points where the lens model does not converge (far outside the field it was
    calibrated on) come back as NaN.
    """
    k1, k2, p1, p2, k3 = (float(v) for v in np.asarray(distortion, np.float64).ravel()[:5])
    xd = np.asarray(xd, np.float64)
    yd = np.asarray(yd, np.float64)
    x, y = xd.copy(), yd.copy()
    for _ in range(max_iter):
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        d_radial = k1 + r2 * (2 * k2 + 3 * k3 * r2)
        fx = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) - xd
        fy = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y - yd
        a = radial + 2 * x * x * d_radial + 2 * p1 * y + 6 * p2 * x
        b = 2 * x * y * d_radial + 2 * p1 * x + 2 * p2 * y
        d = radial + 2 * y * y * d_radial + 6 * p1 * y + 2 * p2 * x
        det = a * d - b * b
        with np.errstate(divide="ignore", invalid="ignore"):
            dx = (d * fx - b * fy) / det
            dy = (a * fy - b * fx) / det
        x = x - dx
        y = y - dy
        if np.nanmax(np.abs(np.concatenate([np.ravel(dx), np.ravel(dy)])), initial=0.0) < tol:
            break
    xr, yr = distort_normalized(x, y, distortion)
    bad = ~((np.abs(xr - xd) < 1e-9) & (np.abs(yr - yd) < 1e-9))
    return np.where(bad, np.nan, x), np.where(bad, np.nan, y)


def pixel_to_normalized(pixels, camera_matrix) -> tuple[np.ndarray, np.ndarray]:
    """(..., 2) pixel coordinates -> distorted normalized coordinates (skew handled)."""
    k = np.asarray(camera_matrix, np.float64)
    pixels = np.asarray(pixels, np.float64)
    yd = (pixels[..., 1] - k[1, 2]) / k[1, 1]
    xd = (pixels[..., 0] - k[0, 2] - k[0, 1] * yd) / k[0, 0]
    return xd, yd


def _normalized_to_pixel(xd, yd, camera_matrix) -> tuple[np.ndarray, np.ndarray]:
    k = camera_matrix
    return k[0, 0] * xd + k[0, 1] * yd + k[0, 2], k[1, 1] * yd + k[1, 2]


def camera_ray_grid(calibration: Calibration) -> np.ndarray:
    """(H, W, 2) float64: undistorted normalized coordinates (x, y) of every camera pixel centre.

    The ray of pixel ``(row, col)`` is ``z * (x, y, 1)`` in the camera frame.
    """
    w, h = calibration.camera_size
    cols, rows = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    xd, yd = pixel_to_normalized(np.stack([cols, rows], axis=-1), calibration.camera_matrix)
    x, y = undistort_normalized(xd, yd, calibration.camera_distortion)
    return np.stack([x, y], axis=-1)


def _projector_coordinate(calibration: Calibration, orientation: Orientation, rays: np.ndarray,
                          depth: np.ndarray) -> np.ndarray:
    """Projector coordinate across the fringes of the points ``depth * rays`` (any broadcast shape)."""
    r, t = calibration.R, calibration.T
    x = rays[..., 0] * depth
    y = rays[..., 1] * depth
    z = depth
    xp = r[0, 0] * x + r[0, 1] * y + r[0, 2] * z + t[0]
    yp = r[1, 0] * x + r[1, 1] * y + r[1, 2] * z + t[1]
    zp = r[2, 0] * x + r[2, 1] * y + r[2, 2] * z + t[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        xd, yd = distort_normalized(xp / zp, yp / zp, calibration.projector_distortion)
    u, v = _normalized_to_pixel(xd, yd, calibration.projector_matrix)
    coord = u if orientation is Orientation.vertical else v
    return np.where(zp > 0, coord, np.nan)


@dataclass(frozen=True)
class PhaseToDepth:
    """Per-pixel depth-versus-phase curves of one calibration and pattern specification.

    Attributes
    ----------
    table : (H, W, 9) float32
        Per camera pixel, fields :data:`TABLE_FIELDS`: the depth curve
        ``z = (1 + q t) / (p0 + p1 t + p2 t^2 + p3 t^3)`` (mm) with
        ``t = (c - c_mid) * c_scale`` (``c`` the projector coordinate in pixels),
        and the undistorted ray ``(x, y)``. ``c_scale = 0`` marks a pixel that
        can't be triangulated (the projector coordinate moves by less than one pixel per 10 mm
        of depth: no usable parallax).
    depth_range : (z_min, z_max), mm, camera z
    pitch : float, fringe pitch (projector pixels)
    fit_error_mm : float, worst depth error of the fit against the exact lens model
    orientation : Orientation of the fringes
    """

    table: np.ndarray
    depth_range: tuple[float, float]
    pitch: float
    fit_error_mm: float
    orientation: Orientation

    @property
    def usable(self) -> np.ndarray:
        """(H, W) bool: pixels that can be triangulated."""
        return self.table[..., 6] != 0


def phase_to_depth_table(calibration: Calibration, spec: PatternSpec,
                         depth_range: tuple[float, float] = (400.0, 1600.0)) -> PhaseToDepth:
    """Precompute, for every camera pixel, inverse depth as a cubic of the projector coordinate.

    Parameters
    ----------
    calibration : the rig's calibration
    spec : the pattern specification (orientation and pitch)
    depth_range : (z_min, z_max) in mm, camera z; points outside get no depth

    Raises
    ------
    DecodeError
        If the depth range is invalid or no camera pixel has parallax along the
        fringe direction (fringes parallel to the baseline).
    """
    z_min, z_max = (float(v) for v in depth_range)
    if not (0 < z_min < z_max and np.isfinite(z_max)):
        raise DecodeError(f"depth_range: expected 0 < z_min < z_max (mm), got {tuple(depth_range)}")
    rays = camera_ray_grid(calibration)
    h, w = rays.shape[:2]
    w_lo, w_hi = 1.0 / z_max, 1.0 / z_min
    # Chebyshev nodes in inverse depth, including the ends; checks half-way between them.
    nodes = 0.5 * (w_lo + w_hi) - 0.5 * (w_hi - w_lo) * np.cos(np.linspace(0, np.pi, _N_SAMPLES))
    checks = 0.5 * (nodes[1:] + nodes[:-1])
    table = np.zeros((h, w, len(TABLE_FIELDS)), np.float32)
    fit_error = 0.0
    rows_per_chunk = max(1, 65536 // w)
    for r0 in range(0, h, rows_per_chunk):
        chunk_rays = rays[r0:r0 + rows_per_chunk]
        part, err = _fit_rows(calibration, spec.orientation, chunk_rays, nodes, checks)
        table[r0:r0 + rows_per_chunk] = part
        fit_error = max(fit_error, err)
    if not (table[..., 6] != 0).any():
        raise DecodeError(
            f"calibration, spec: no camera pixel has parallax across the {spec.orientation.value} fringes over "
            f"{z_min:g}-{z_max:g} mm (fringes parallel to the baseline?)")
    table.setflags(write=False)
    return PhaseToDepth(table=table, depth_range=(z_min, z_max), pitch=float(spec.pitch),
                        fit_error_mm=fit_error, orientation=spec.orientation)


def _fit_rows(calibration: Calibration, orientation: Orientation, rays: np.ndarray, nodes: np.ndarray,
              checks: np.ndarray) -> tuple[np.ndarray, float]:
    """Fit the table of a block of pixels; returns (table block, worst depth error of the float32 fit)."""
    coord = _projector_coordinate(calibration, orientation, rays[..., None, :], 1.0 / nodes)
    c_near, c_far = coord[..., -1], coord[..., 0]
    c_mid = 0.5 * (c_near + c_far)
    half = 0.5 * (c_near - c_far)
    monotonic = np.all(np.diff(coord, axis=-1) * np.sign(half)[..., None] > 0, axis=-1)
    min_span = (1.0 / nodes[0] - 1.0 / nodes[-1]) / _MAX_MM_PER_PX
    usable = np.isfinite(rays).all(axis=-1) & np.isfinite(coord).all(axis=-1) & monotonic \
        & (np.abs(half) * 2 >= min_span)
    safe_half = np.where(usable, half, 1.0)
    t = np.where(usable[..., None], (coord - c_mid[..., None]) / safe_half[..., None],
                 np.linspace(-1.0, 1.0, nodes.size))
    # Linearized least squares of the rational  w = (p0 + p1 t + p2 t^2 + p3 t^3) / (1 + q t),
    # in units of w_ref so that the columns are comparable: rows [1, t, t^2, t^3, -t w] . x = w.
    w_ref = float(np.mean(nodes))
    wn = nodes / w_ref
    # Normal equations from power sums: s_k = sum t^k, g_k = sum t^k wn, h_k = sum t^k wn^2.
    s_k, g_k, h_k = [], [], []
    tk = np.ones_like(t)
    for _ in range(2 * _DEGREE + 1):
        s_k.append(tk.sum(axis=-1))
        g_k.append(tk @ wn)
        h_k.append(tk @ (wn * wn))
        tk = tk * t
    n = _DEGREE + 1
    normal = np.empty(t.shape[:-1] + (n + 1, n + 1))
    rhs = np.empty(t.shape[:-1] + (n + 1,))
    for i in range(n):
        for j in range(n):
            normal[..., i, j] = s_k[i + j]
        normal[..., i, n] = normal[..., n, i] = -g_k[i + 1]
        rhs[..., i] = g_k[i]
    normal[..., n, n] = h_k[2]
    rhs[..., n] = -h_k[1]
    sol = np.linalg.solve(normal, rhs[..., None])[..., 0]
    block = np.zeros(rays.shape[:-1] + (len(TABLE_FIELDS),), np.float32)
    block[..., 0:4] = np.where(usable[..., None], sol[..., :4] * w_ref, 0.0)
    block[..., 4] = np.where(usable, sol[..., 4], 0.0)
    block[..., 5] = np.where(usable, c_mid, 0.0)
    block[..., 6] = np.where(usable, 1.0 / safe_half, 0.0)
    block[..., 7:9] = np.where(np.isfinite(rays), rays, 0.0)
    # Check the float32 table against the exact model half-way between the nodes.
    coord_chk = _projector_coordinate(calibration, orientation, rays[..., None, :], 1.0 / checks)
    t_chk = ((coord_chk - block[..., 5:6].astype(np.float64)) * block[..., 6:7]).astype(np.float32)
    z_fit = _depth_of_t(block, t_chk)
    err = np.abs(z_fit.astype(np.float64) - 1.0 / checks)
    err = np.where(usable[..., None], err, 0.0)
    return block, float(np.nanmax(err, initial=0.0))


def _depth_of_t(block: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Depth (mm) of normalized projector coordinates ``t`` (..., K) from table rows (..., 9)."""
    p = [block[..., i:i + 1] for i in range(5)]
    with np.errstate(divide="ignore", invalid="ignore"):
        return (1 + p[4] * t) / (p[0] + t * (p[1] + t * (p[2] + t * p[3])))


def triangulate(phase_to_depth: PhaseToDepth, absolute_phase) -> np.ndarray:
    """Camera-frame points of an absolute phase map.

    Parameters
    ----------
    phase_to_depth : from :func:`phase_to_depth_table`
    absolute_phase : (H, W) float, rad, NaN where invalid

    Returns
    -------
    xyz : (H, W, 3) float32, mm, camera frame; NaN where the phase is invalid,
        the pixel can't be triangulated or the depth falls outside the depth range.
    """
    table = phase_to_depth.table
    phase = np.asarray(absolute_phase, np.float64)
    if phase.shape != table.shape[:2]:
        raise DecodeError(f"absolute_phase: expected shape {table.shape[:2]}, got {phase.shape}")
    coord = phase * (phase_to_depth.pitch / (2 * np.pi))
    t = (coord - table[..., 5]) * table[..., 6]
    z = _depth_of_t(table, t[..., None])[..., 0]
    ok = np.isfinite(t) & (np.abs(t) <= 1.0) & (table[..., 6] != 0) & (z > 0)
    z = np.where(ok, z, np.nan)
    xyz = np.stack([z * table[..., 7], z * table[..., 8], z], axis=-1)
    return xyz.astype(np.float32)


def ordering_sign(calibration: Calibration, spec: PatternSpec, depth_range: tuple[float, float],
                  max_angle_deg: float = 20.0) -> int:
    """Sign of the fringe coordinate's change along camera rows on any surface both devices see.

    With a baseline roughly along the camera's rows, the camera rows are (close to) the
    epipolar lines, and along them the projector coordinate across the fringes is
    monotonic on every surface seen by both devices (the ordering constraint).
    Returns +1 or -1, or 0 when the epipolar lines are more than ``max_angle_deg`` from
    the rows anywhere in the image or the sign is not the same everywhere (for example
    horizontal fringes with a horizontal baseline).
    """
    w, h = calibration.camera_size
    z_min, z_max = depth_range
    xs = np.linspace(0.1 * w, 0.9 * w, 9)
    ys = np.linspace(0.1 * h, 0.9 * h, 7)
    px = np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2)
    xd, yd = pixel_to_normalized(px, calibration.camera_matrix)
    xn, yn = undistort_normalized(xd, yd, calibration.camera_distortion)
    rays = np.stack([xn, yn], axis=-1)
    if not np.isfinite(rays).all():
        return 0
    signs = set()
    centre = calibration.projector_center
    for z in np.linspace(z_min, z_max, 5):
        pts = np.concatenate([rays * z, np.full((len(rays), 1), z)], axis=1)
        # epipolar direction in the camera image at each point
        near = centre + 0.98 * (pts - centre)
        far = centre + 1.02 * (pts - centre)
        d = calibration.project_to_camera(far) - calibration.project_to_camera(near)
        angle = np.degrees(np.arctan2(np.abs(d[:, 1]), np.abs(d[:, 0])))
        if not np.all(angle <= max_angle_deg):
            return 0
        # fringe coordinate one pixel to the right at the same depth
        px2 = px + np.array([1.0, 0.0])
        xd2, yd2 = pixel_to_normalized(px2, calibration.camera_matrix)
        xn2, yn2 = undistort_normalized(xd2, yd2, calibration.camera_distortion)
        c1 = _projector_coordinate(calibration, spec.orientation, rays, np.full(len(rays), z))
        c2 = _projector_coordinate(calibration, spec.orientation, np.stack([xn2, yn2], -1), np.full(len(rays), z))
        step = c2 - c1
        if not np.all(np.isfinite(step)) or np.min(np.abs(step)) < 0.05:
            return 0
        signs.update(np.sign(step).astype(int).tolist())
    return signs.pop() if len(signs) == 1 else 0
