"""The scan as a surface to register to: points, normals, border, k-d tree.

A decoded scan is organized (one 3D point per camera pixel, NaN where
invalid). :func:`prepare_scan` turns it (or an unorganized point cloud) into a
:class:`ScanSurface`: a subsampled point set with unit normals facing the
camera, a flag for points that must not take part in a correspondence (the
scan's border, the rims of holes and depth discontinuities: a closest point
there is where the model hangs over missing data) and a k-d tree for
closest-point queries.

Closest points on an organized scan are searched projectively: the query is
projected by the pinhole fitted to the scan's pixels and the kept points of
the grid cells around it are visited ring by ring; a ring is left out once
no point in it can be closer than the best so far (the distance to the plane
through the camera centre that bounds its pixels, less the pinhole's worst
error), so the answer is that of the whole window at a fraction of the cost.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numba
import numpy as np
from scipy.spatial import cKDTree

__all__ = ["ScanError", "ScanSurface", "Correspondences", "prepare_scan", "closest_points", "projective_nearest",
           "MIN_SCAN_POINTS"]

#: Fewer valid points than this (after cropping) is not a face scan.
MIN_SCAN_POINTS = 500


class ScanError(ValueError):
    """A scan that can't be registered to (empty, tiny, malformed)."""


@dataclass(frozen=True, eq=False)
class ScanSurface:
    """A scan prepared for closest-point queries.

    Attributes
    ----------
    points : (M, 3) float64, mm, camera frame
    normals : (M, 3) float64, unit, facing the camera (``n . p < 0``)
    border : (M,) bool, True where correspondences are rejected
    tree : scipy.spatial.cKDTree over ``points`` (built when first used)
    texture : (M,) float64 or None, the scan's texture at the points
    pixels : (M, 2) int64 (row, col) in the organized scan, or None
    spacing : float, mm, median distance between neighbouring kept points
    n_valid : int, valid points of the full scan
    grid : (Hs, Ws) int64 or None, index of the kept point of each
        ``stride`` x ``stride`` cell of an organized scan (-1 where none)
    projection : (4,) float64 or None, the pinhole (fx, fy, cx, cy) fitted to
        the organized scan's pixels, for projective closest-point search
    stride : int
    window : int, half width (cells) of the projective search window
    grid_points : (Hs, Ws, 3) float32 or float64 (the organized scan's
        dtype) or None, the kept point of each grid cell (NaN where none): the
        projective search reads its window here, row by row, instead of
        through ``grid`` and ``points``
    pinhole_error_px : float, worst distance (pixels) between a kept point's
        pixel and its image by ``projection`` (bounds the projective search)
    """

    points: np.ndarray
    normals: np.ndarray
    border: np.ndarray
    texture: np.ndarray | None
    pixels: np.ndarray | None
    spacing: float
    n_valid: int
    grid: np.ndarray | None = field(default=None, repr=False)
    projection: np.ndarray | None = field(default=None, repr=False)
    stride: int = 1
    window: int = 3
    grid_points: np.ndarray | None = field(default=None, repr=False)
    pinhole_error_px: float = 0.0

    @property
    def n_points(self) -> int:
        return int(self.points.shape[0])

    @cached_property
    def tree(self) -> cKDTree:
        """k-d tree over ``points`` (built on first use)."""
        return cKDTree(self.points, balanced_tree=False, compact_nodes=False)


@dataclass(frozen=True)
class Correspondences:
    """Closest scan points of query points.

    Attributes
    ----------
    index : (N,) int64, into ``ScanSurface.points``
    points : (N, 3) float64, mm
    normals : (N, 3) float64, scan normals there
    distance : (N,) float64, mm, Euclidean distance to the closest point
    signed_distance : (N,) float64, mm, ``n . (query - closest)``: the
        point-to-plane distance (positive in front of the scan, camera side)
    valid : (N,) bool, not rejected (border, too far, normals incompatible)
    """

    index: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    distance: np.ndarray
    signed_distance: np.ndarray
    valid: np.ndarray


@numba.njit(cache=True, nogil=True)
def _count_valid(xyz):
    """Pixels of an organized scan with a finite depth."""
    n = 0
    for r in range(xyz.shape[0]):
        for c in range(xyz.shape[1]):
            if np.isfinite(xyz[r, c, 2]):
                n += 1
    return n


@numba.njit(cache=True, nogil=True, inline="always")
def _near_invalid(xyz, r, c, border_width):
    """Does an invalid pixel on the rows or columns ``border_width`` apart through (r, c) lie within
    ``border_width`` pixels of it (which lies at least that far inside the image)?"""
    for rr in range(r - border_width, r + border_width + 1, max(1, border_width)):
        for cc in range(c - border_width, c + border_width + 1):
            if not np.isfinite(xyz[rr, cc, 2]):
                return True
    for cc in range(c - border_width, c + border_width + 1, max(1, border_width)):
        for rr in range(r - border_width, r + border_width + 1):
            if not np.isfinite(xyz[rr, cc, 2]):
                return True
    return False


@numba.njit(cache=True, nogil=True, inline="always")
def _central_normal(xyz, r, c, step):
    """The normal of pixel (r, c): the cross product of the central differences ``step`` pixels apart,
    oriented towards the camera, as (nx, ny, nz, length, missing): ``length`` is the longer difference per
    pixel, ``missing`` where there is no normal ((0, 0, -1) then)."""
    h, w = xyz.shape[0], xyz.shape[1]
    r0, r1 = max(r - step, 0), min(r + step, h - 1)
    c0, c1 = max(c - step, 0), min(c + step, w - 1)
    ux = xyz[r, c1, 0] - xyz[r, c0, 0]
    uy = xyz[r, c1, 1] - xyz[r, c0, 1]
    uz = xyz[r, c1, 2] - xyz[r, c0, 2]
    vx = xyz[r1, c, 0] - xyz[r0, c, 0]
    vy = xyz[r1, c, 1] - xyz[r0, c, 1]
    vz = xyz[r1, c, 2] - xyz[r0, c, 2]
    nx = uy * vz - uz * vy
    ny = uz * vx - ux * vz
    nz = ux * vy - uy * vx
    ln = np.sqrt(nx * nx + ny * ny + nz * nz)
    lu = np.sqrt(ux * ux + uy * uy + uz * uz) / max(c1 - c0, 1)
    lv = np.sqrt(vx * vx + vy * vy + vz * vz) / max(r1 - r0, 1)
    length = max(lu, lv)
    if not np.isfinite(ln) or ln == 0.0:
        return 0.0, 0.0, -1.0, length, True
    if nx * xyz[r, c, 0] + ny * xyz[r, c, 1] + nz * xyz[r, c, 2] > 0:
        ln = -ln
    return nx / ln, ny / ln, nz / ln, length, False


@numba.njit(cache=True, nogil=True)
def _organized_samples(xyz, stride, step, border_width, lo, hi):
    """Kept pixels of an organized scan with their normals and border flags.

    Every ``stride``-th valid pixel inside the box [lo, hi] is kept; its normal
    is the cross product of the central differences ``step`` pixels apart
    (oriented towards the camera); it is border when an invalid pixel or the
    image edge lies within ``border_width`` pixels, when a difference is
    missing, or at a depth discontinuity (a difference over 4 times the
    typical one, which the caller tests on ``lengths``).
    """
    h, w = xyz.shape[0], xyz.shape[1]
    n_max = ((h + stride - 1) // stride) * ((w + stride - 1) // stride)
    rows = np.empty(n_max, np.int64)
    cols = np.empty(n_max, np.int64)
    normals = np.zeros((n_max, 3))
    border = np.zeros(n_max, np.bool_)
    lengths = np.empty(n_max)
    n = 0
    for r in range(0, h, stride):
        for c in range(0, w, stride):
            if not np.isfinite(xyz[r, c, 2]):
                continue
            if not (lo[0] <= xyz[r, c, 0] <= hi[0] and lo[1] <= xyz[r, c, 1] <= hi[1]
                    and lo[2] <= xyz[r, c, 2] <= hi[2]):
                continue
            rows[n] = r
            cols[n] = c
            at_edge = r - border_width < 0 or r + border_width >= h or c - border_width < 0 or c + border_width >= w
            bad = at_edge or _near_invalid(xyz, r, c, border_width)
            nx, ny, nz, lengths[n], missing = _central_normal(xyz, r, c, step)
            normals[n, 0], normals[n, 1], normals[n, 2] = nx, ny, nz
            border[n] = bad or missing
            n += 1
    return rows[:n], cols[:n], normals[:n], border[:n], lengths[:n]


@numba.njit(cache=True, nogil=True)
def _kept_points(xyz, tex, has_texture, rows, cols, stride, grid_points):
    """The kept pixels' points (float64) and texture, the grid of their indices (-1 where none), and the
    grid of their points written into ``grid_points`` (Hs, Ws, 3), NaN on entry."""
    n = rows.shape[0]
    hs, ws = grid_points.shape[0], grid_points.shape[1]
    pts = np.empty((n, 3))
    tx = np.empty(n if has_texture else 0)
    grid = np.full((hs, ws), -1, np.int64)
    for i in range(n):
        r, c = rows[i], cols[i]
        gr, gc = r // stride, c // stride
        grid[gr, gc] = i
        for k in range(3):
            v = np.float64(xyz[r, c, k])
            pts[i, k] = v
            grid_points[gr, gc, k] = v
        if has_texture:
            tx[i] = tex[r, c]
    return pts, tx, grid


def _cloud_normals(points: np.ndarray, tree: cKDTree, k: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """PCA normals and a border flag for an unorganized cloud."""
    k = min(k, len(points))
    dist, idx = tree.query(points, k=k, workers=-1)
    nb = points[idx]
    centroid = nb.mean(axis=1)
    d = nb - centroid[:, None]
    cov = np.einsum("nki,nkj->nij", d, d)
    _, vecs = np.linalg.eigh(cov)
    n = vecs[:, :, 0]
    flip = np.einsum("ij,ij->i", n, points) > 0
    n[flip] *= -1.0
    mean_d = dist[:, 1:].mean(axis=1)
    offset = np.linalg.norm(centroid - points - np.einsum("ij,ij->i", centroid - points, n)[:, None] * n, axis=1)
    border = offset > 0.35 * mean_d
    return n, border


def prepare_scan(xyz, texture=None, stride: int = 2, border_width: int = 2,
                 roi: tuple[np.ndarray, np.ndarray] | None = None, min_points: int = MIN_SCAN_POINTS) -> ScanSurface:
    """Prepare a scan for registration.

    Parameters
    ----------
    xyz : (H, W, 3) float array (organized, NaN where invalid) or (N, 3)
        (unorganized point cloud), mm, camera frame.
    texture : (H, W) or (N,) array, optional
        The scan's texture (fringe-free intensity).
    stride : int
        Keep every ``stride``-th pixel in both directions (organized scans):
        2 keeps about 1 mm spacing from the rig's 0.5 mm. Normals and the
        border are computed at full resolution.
    border_width : int
        Pixels within this distance of an invalid pixel or the image edge are
        border (organized scans).
    roi : (lo, hi) pair of (3,) arrays, optional
        Keep only points inside this box (mm, camera frame).
    min_points : int
        Fewer valid points than this raises :class:`ScanError`.

    Returns
    -------
    ScanSurface

    Raises
    ------
    ScanError
        Wrong shape, or fewer than ``min_points`` valid points.
    """
    if int(stride) != stride or stride < 1:
        raise ValueError(f"stride: expected a positive integer, got {stride!r}")
    stride = int(stride)
    arr = np.asarray(xyz)
    if arr.dtype.kind not in "fiu":
        raise ScanError(f"xyz: expected a numeric array, got dtype {arr.dtype}")
    if arr.dtype not in (np.float32, np.float64):
        arr = arr.astype(np.float64)
    organized = arr.ndim == 3
    if not ((organized and arr.shape[2] == 3) or (arr.ndim == 2 and arr.shape[1] == 3)):
        raise ScanError(f"xyz: expected an organized (H, W, 3) scan or (N, 3) points, got shape {arr.shape}")
    tex = None if texture is None else np.asarray(texture)
    if tex is not None and tex.shape != arr.shape[:-1]:
        raise ScanError(f"texture: expected shape {arr.shape[:-1]} to match xyz, got {tex.shape}")
    if organized:
        n_valid = _count_valid(arr)
        if n_valid < min_points:
            raise ScanError(f"xyz: expected a scan with at least {min_points} valid points, got {n_valid}")
        if roi is None:
            lo, hi = np.full(3, -np.inf), np.full(3, np.inf)
        else:
            lo, hi = (np.asarray(b, dtype=np.float64).reshape(3) for b in roi)
        rows, cols, nrm, border, lengths = _organized_samples(np.ascontiguousarray(arr), stride,
                                                              stride, border_width, lo, hi)
        if roi is not None and len(rows) < min_points:
            raise ScanError(f"xyz: expected at least {min_points} valid points near the face, got {len(rows)}")
        ok_len = lengths[np.isfinite(lengths)]
        typical = float(np.median(ok_len)) if ok_len.size else 1.0
        border = border | ~(lengths < 4.0 * typical)
        hs, ws = -(-arr.shape[0] // stride), -(-arr.shape[1] // stride)
        tex_in = np.zeros((1, 1)) if tex is None else np.ascontiguousarray(tex)
        # in the scan's dtype: float32 holds a float32 scan's points exactly, in half the memory that the
        # projective searches read
        grid_points = np.full((hs, ws, 3), np.nan, dtype=arr.dtype)
        pts, tx, grid = _kept_points(np.ascontiguousarray(arr), tex_in, tex is not None, rows, cols, stride,
                                     grid_points)
        tx = None if tex is None else tx
        pix = np.stack([rows, cols], axis=1)
        projection, fit_err = _fit_pinhole(pts, rows, cols)
    else:
        finite = np.all(np.isfinite(arr), axis=1)
        pts = arr[finite].astype(np.float64)
        n_valid = int(len(pts))
        if n_valid < min_points:
            raise ScanError(f"xyz: expected a point cloud with at least {min_points} valid points, got {n_valid}")
        pix = None
        tx = None if tex is None else tex[finite].astype(np.float64)
        nrm = border = None
        projection, fit_err = None, 0.0
    if roi is not None and not organized:
        lo, hi = (np.asarray(b, dtype=np.float64) for b in roi)
        inside = np.all((pts >= lo) & (pts <= hi), axis=1)
        pts = pts[inside]
        if nrm is not None:
            nrm, border = nrm[inside], border[inside]
        pix = None if pix is None else pix[inside]
        tx = None if tx is None else tx[inside]
        if len(pts) < min_points:
            raise ScanError(f"xyz: expected at least {min_points} valid points near the face, got {len(pts)}")
    pts = np.ascontiguousarray(pts)
    window = 3
    if organized:
        window = 3 + int(np.ceil(fit_err / stride))
        every = max(1, len(pts) // 500)
        right = grid[pix[::every, 0] // stride, np.minimum(pix[::every, 1] // stride + 1, ws - 1)]
        ok = right >= 0
        gap = np.linalg.norm(pts[right[ok]] - pts[::every][ok], axis=1)
        spacing = float(np.median(gap)) if gap.size else 1.0
        surface = ScanSurface(points=pts, normals=nrm, border=border, texture=tx, pixels=pix, spacing=spacing,
                              n_valid=n_valid, grid=grid, projection=projection, stride=stride, window=window,
                              grid_points=grid_points, pinhole_error_px=fit_err)
    else:
        tree = cKDTree(pts, balanced_tree=False, compact_nodes=False)
        nrm, border = _cloud_normals(pts, tree)
        d, _ = tree.query(pts[:: max(1, len(pts) // 500)], k=2)
        spacing = float(np.median(d[:, 1]))
        surface = ScanSurface(points=pts, normals=nrm, border=border, texture=tx, pixels=pix, spacing=spacing,
                              n_valid=n_valid)
        surface.__dict__["tree"] = tree
    return surface


@numba.njit(cache=True, nogil=True)
def _fit_axis(ray, pixel):
    """Least squares ``pixel ~ f ray + c`` (centred normal equations) and its worst error."""
    n = ray.shape[0]
    if n == 0:
        return 0.0, 0.0, 0.0
    mu = 0.0
    mp = 0.0
    for i in range(n):
        mu += ray[i]
        mp += pixel[i]
    mu /= n
    mp /= n
    var = 0.0
    cov = 0.0
    for i in range(n):
        dr = ray[i] - mu
        var += dr * dr
        cov += dr * (pixel[i] - mp)
    f = cov / var if var > 0 else 0.0
    c = mp - f * mu
    err = 0.0
    for i in range(n):
        err = max(err, abs(f * ray[i] + c - pixel[i]))
    return f, c, err


def _fit_pinhole(pts: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> tuple[np.ndarray, float]:
    """Pinhole (fx, fy, cx, cy) that best maps the points to their pixels, and its worst error (px).

    Least squares ``col ~ fx X/Z + cx`` and ``row ~ fy Y/Z + cy`` by their 2x2 normal equations (the
    centred form, well conditioned).
    """
    z = pts[:, 2]
    fx, cx, err_x = _fit_axis(pts[:, 0] / z, cols.astype(np.float64))
    fy, cy, err_y = _fit_axis(pts[:, 1] / z, rows.astype(np.float64))
    return np.array([fx, fy, cx, cy]), float(max(err_x, err_y))


@numba.njit(cache=True, nogil=True)
def nearest_in_window(qx, qy, qz, grid_points, fx, fy, cx, cy, stride, window, error_px, max_d2):
    """The kept point nearest to (qx, qy, qz) among the grid cells within ``window`` cells of its
    pinhole projection: ``(row, col, d2)`` of its cell, ``row = -1`` when none is within ``sqrt(max_d2)``.

    The cells are visited ring by ring outwards; the search stops once no farther ring can hold a
    closer point, so the answer is that of the whole window. The bound: every point whose pinhole pixel
    is at least ``d = stride (k + 1/2) - error_px`` pixels from the query's along one axis (those beyond
    ring ``k``) lies beyond the plane through the camera centre at that pixel offset, whose distance from
    the query is ``z d / (f sqrt(1 + a^2))``, ``a = (|offset| + d) / f``; taking ``a`` at the window's
    edge for every ring makes it a little smaller (still a bound) for one square root per query."""
    hs, ws = grid_points.shape[0], grid_points.shape[1]
    pc = fx * qx / qz + cx
    pr = fy * qy / qz + cy
    gc = int(np.floor(pc / stride + 0.5))
    gr = int(np.floor(pr / stride + 0.5))
    d_max = stride * (window + 0.5)
    ax = (abs(pc - cx) + d_max) / fx
    ay = (abs(pr - cy) + d_max) / fy
    scale = min(qz / (fx * np.sqrt(1.0 + ax * ax)), qz / (fy * np.sqrt(1.0 + ay * ay)))
    best = max_d2
    br = -1
    bc = -1
    for k in range(window + 1):
        r0, r1 = gr - k, gr + k
        for r in range(max(r0, 0), min(r1, hs - 1) + 1):
            edge_row = r == r0 or r == r1
            c = max(gc - k, 0)
            c_end = min(gc + k, ws - 1)
            while c <= c_end:
                dx = grid_points[r, c, 0] - qx
                dy = grid_points[r, c, 1] - qy
                dz = grid_points[r, c, 2] - qz
                d2 = dx * dx + dy * dy + dz * dz
                if d2 < best:
                    best = d2
                    br = r
                    bc = c
                if edge_row or c == gc + k or k == 0:
                    c += 1
                else:
                    c = gc + k  # inner rows of the ring: only its two columns
        if k < window:
            d = stride * (k + 0.5) - error_px
            if d > 0.0:
                bound = d * scale
                if best <= bound * bound:
                    break
    return br, bc, best


@numba.njit(cache=True, nogil=True)
def _projective_nearest(query, grid_points, grid, fx, fy, cx, cy, stride, window, error_px, max_distance):
    n = query.shape[0]
    idx = np.zeros(n, np.int64)
    dist = np.full(n, np.inf)
    md2 = max_distance * max_distance
    for i in range(n):
        z = query[i, 2]
        if not z > 0:
            continue
        br, bc, best = nearest_in_window(query[i, 0], query[i, 1], z, grid_points, fx, fy, cx, cy, stride, window,
                                         error_px, md2)
        if br >= 0:
            idx[i] = grid[br, bc]
            dist[i] = np.sqrt(best)
    return idx, dist


@numba.njit(cache=True, nogil=True)
def projective_correspondences(query, query_normals, cos_min, points, normals, border, grid_points, grid, fx, fy,
                               cx, cy, stride, window, error_px, max_distance, idx, pts, nrm, dist, signed, valid):
    """:func:`closest_points` on an organized scan in one pass: the projective search of each query
    point, then its closest point, normal, distances and rejections (border; ``query_normals``, when it
    has rows, farther than ``acos(cos_min)`` from the scan normal)."""
    md2 = max_distance * max_distance
    check_normals = query_normals.shape[0] > 0
    for i in range(query.shape[0]):
        qx, qy, qz = query[i, 0], query[i, 1], query[i, 2]
        j = 0
        found = False
        d2 = 0.0
        if qz > 0:
            br, bc, d2 = nearest_in_window(qx, qy, qz, grid_points, fx, fy, cx, cy, stride, window, error_px, md2)
            if br >= 0:
                j = grid[br, bc]
                found = True
        idx[i] = j
        px, py, pz = points[j, 0], points[j, 1], points[j, 2]
        n0, n1, n2 = normals[j, 0], normals[j, 1], normals[j, 2]
        pts[i, 0], pts[i, 1], pts[i, 2] = px, py, pz
        nrm[i, 0], nrm[i, 1], nrm[i, 2] = n0, n1, n2
        dist[i] = np.sqrt(d2) if found else np.inf
        signed[i] = (qx - px) * n0 + (qy - py) * n1 + (qz - pz) * n2
        ok = found and not border[j]
        if ok and check_normals:
            ok = n0 * query_normals[i, 0] + n1 * query_normals[i, 1] + n2 * query_normals[i, 2] > cos_min
        valid[i] = ok


def projective_nearest(surface: ScanSurface, query: np.ndarray, max_distance: float,
                       window: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Nearest kept points of an organized scan's surface by projective search.

    Parameters
    ----------
    surface : ScanSurface of an organized scan
    query : (N, 3) float64, mm, camera frame, C-contiguous
    max_distance : float, mm
    window : int, optional, half width of the search window in grid cells (the surface's by default)

    Returns
    -------
    index : (N,) int64 into ``surface.points`` (0 where none)
    distance : (N,) float64, mm (inf where none within ``max_distance``)
    """
    fx, fy, cx, cy = surface.projection
    win = surface.window if window is None else int(window)
    return _projective_nearest(query, surface.grid_points, surface.grid, fx, fy, cx, cy, surface.stride, win,
                               float(surface.pinhole_error_px), float(max_distance))


def closest_points(surface: ScanSurface, query: np.ndarray, query_normals: np.ndarray | None = None,
                   max_distance: float = 10.0, max_angle_deg: float = 60.0, exact: bool = False) -> Correspondences:
    """Closest scan points of ``query`` with the usual rejections.

    Parameters
    ----------
    surface : ScanSurface
    query : (N, 3) float, mm
    query_normals : (N, 3) float, optional; pairs whose normals differ by
        more than ``max_angle_deg`` are rejected.
    max_distance : float, mm; farther pairs are rejected.
    exact : bool
        Search the k-d tree. Otherwise an organized scan is searched
        projectively: the query point is projected into the scan's pixel grid
        (fitted pinhole) and its nearest kept point within ``window`` cells
        is taken, which is the closest point for query points within a few
        mm of the surface (the tracking case) and much faster.

    Returns
    -------
    Correspondences
    """
    q = np.ascontiguousarray(query, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != 3:
        raise ValueError(f"query: expected (N, 3) points, got shape {q.shape}")
    if query_normals is not None and np.shape(query_normals) != q.shape:
        raise ValueError(f"query_normals: expected shape {q.shape} to match query, got {np.shape(query_normals)}")
    if surface.grid is not None and not exact:
        n = len(q)
        qn = np.zeros((0, 3)) if query_normals is None else np.ascontiguousarray(query_normals, dtype=np.float64)
        idx = np.empty(n, dtype=np.int64)
        pts = np.empty((n, 3))
        nrm = np.empty((n, 3))
        dist = np.empty(n)
        signed = np.empty(n)
        valid = np.empty(n, dtype=np.bool_)
        fx, fy, cx, cy = surface.projection
        projective_correspondences(q, qn, float(np.cos(np.deg2rad(max_angle_deg))), surface.points,
                                   surface.normals, surface.border, surface.grid_points, surface.grid, fx, fy, cx,
                                   cy, surface.stride, surface.window, float(surface.pinhole_error_px),
                                   float(max_distance), idx, pts, nrm, dist, signed, valid)
        return Correspondences(index=idx, points=pts, normals=nrm, distance=dist, signed_distance=signed,
                               valid=valid)
    dist, idx = surface.tree.query(q, k=1, distance_upper_bound=max_distance, workers=-1 if len(q) > 6000 else 1)
    found = np.isfinite(dist)
    idx = np.where(found, idx, 0)
    pts = surface.points[idx]
    nrm = surface.normals[idx]
    valid = found & ~surface.border[idx]
    if query_normals is not None:
        cos = np.einsum("ij,ij->i", nrm, query_normals)
        valid &= cos > np.cos(np.deg2rad(max_angle_deg))
    signed = np.einsum("ij,ij->i", q - pts, nrm)
    return Correspondences(index=idx, points=pts, normals=nrm, distance=np.where(found, dist, np.inf),
                           signed_distance=signed, valid=valid)
