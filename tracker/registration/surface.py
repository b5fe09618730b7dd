"""The scan as a surface to register to: points, normals, border, k-d tree.

A decoded scan is organized (one 3D point per camera pixel, NaN where
invalid). :func:`prepare_scan` turns it (or an unorganized point cloud) into a
:class:`ScanSurface`: a subsampled point set with unit normals facing the
camera, a flag for points that must not take part in a correspondence (the
scan's border, the rims of holes and depth discontinuities: a closest point
there is where the model hangs over missing data) and a k-d tree for
closest-point queries.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numba
import numpy as np
from scipy.spatial import cKDTree

__all__ = ["ScanError", "ScanSurface", "Correspondences", "prepare_scan", "closest_points", "MIN_SCAN_POINTS"]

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
def _organized_samples(xyz, stride, step, border_width):
    """Kept pixels of an organized scan with their normals and border flags.

    Every ``stride``-th valid pixel is kept; its normal is the cross product of
    the central differences ``step`` pixels apart (oriented towards the camera);
    it is border when an invalid pixel or the image edge lies within
    ``border_width`` pixels, when a difference is missing, or at a depth
    discontinuity (a difference over 4 times the typical one).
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
            rows[n] = r
            cols[n] = c
            bad = False
            if r - border_width < 0 or r + border_width >= h or c - border_width < 0 or c + border_width >= w:
                bad = True
            else:
                for rr in range(r - border_width, r + border_width + 1, max(1, border_width)):
                    for cc in range(c - border_width, c + border_width + 1):
                        if not np.isfinite(xyz[rr, cc, 2]):
                            bad = True
                for cc in range(c - border_width, c + border_width + 1, max(1, border_width)):
                    for rr in range(r - border_width, r + border_width + 1):
                        if not np.isfinite(xyz[rr, cc, 2]):
                            bad = True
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
            lengths[n] = max(lu, lv)
            if not np.isfinite(ln) or ln == 0.0:
                bad = True
                normals[n, 2] = -1.0
            else:
                if nx * xyz[r, c, 0] + ny * xyz[r, c, 1] + nz * xyz[r, c, 2] > 0:
                    ln = -ln
                normals[n, 0] = nx / ln
                normals[n, 1] = ny / ln
                normals[n, 2] = nz / ln
            border[n] = bad
            n += 1
    return rows[:n], cols[:n], normals[:n], border[:n], lengths[:n]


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
    arr = np.asarray(xyz)
    if arr.dtype.kind not in "fiu":
        raise ScanError(f"xyz: expected a numeric array, got dtype {arr.dtype}")
    if arr.dtype not in (np.float32, np.float64):
        arr = arr.astype(np.float64)
    organized = arr.ndim == 3
    if not ((organized and arr.shape[2] == 3) or (arr.ndim == 2 and arr.shape[1] == 3)):
        raise ScanError(f"xyz: expected an organized (H, W, 3) scan or (N, 3) points, got shape {arr.shape}")
    tex = None if texture is None else np.asarray(texture, dtype=np.float64)
    if tex is not None and tex.shape != arr.shape[:-1]:
        raise ScanError(f"texture: expected shape {arr.shape[:-1]} to match xyz, got {tex.shape}")
    if organized:
        valid = np.isfinite(arr[..., 2])
        n_valid = int(valid.sum())
        if n_valid < min_points:
            raise ScanError(f"xyz: expected a scan with at least {min_points} valid points, got {n_valid}")
        rows, cols, nrm, border, lengths = _organized_samples(np.ascontiguousarray(arr), max(1, stride), max(1, stride), border_width)
        ok_len = lengths[np.isfinite(lengths)]
        typical = float(np.median(ok_len)) if ok_len.size else 1.0
        border = border | ~(lengths < 4.0 * typical)
        pts = arr[rows, cols].astype(np.float64)
        pix = np.stack([rows, cols], axis=1)
        tx = None if tex is None else tex[rows, cols]
        projection, fit_err = _fit_pinhole(pts, rows, cols)
    else:
        finite = np.all(np.isfinite(arr), axis=1)
        pts = arr[finite].astype(np.float64)
        n_valid = int(len(pts))
        if n_valid < min_points:
            raise ScanError(f"xyz: expected a point cloud with at least {min_points} valid points, got {n_valid}")
        pix = None
        tx = None if tex is None else tex[finite]
        nrm = border = None
        projection, fit_err = None, 0.0
    if roi is not None:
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
    grid = None
    window = 3
    if organized:
        hs, ws = -(-arr.shape[0] // stride), -(-arr.shape[1] // stride)
        grid = np.full((hs, ws), -1, dtype=np.int64)
        grid[pix[:, 0] // stride, pix[:, 1] // stride] = np.arange(len(pts))
        window = 3 + int(np.ceil(fit_err / stride))
        every = max(1, len(pts) // 500)
        right = grid[pix[::every, 0] // stride, np.minimum(pix[::every, 1] // stride + 1, ws - 1)]
        ok = right >= 0
        gap = np.linalg.norm(pts[right[ok]] - pts[::every][ok], axis=1)
        spacing = float(np.median(gap)) if gap.size else 1.0
        surface = ScanSurface(points=pts, normals=nrm, border=border, texture=tx, pixels=pix, spacing=spacing,
                              n_valid=n_valid, grid=grid, projection=projection, stride=stride, window=window)
    else:
        tree = cKDTree(pts, balanced_tree=False, compact_nodes=False)
        nrm, border = _cloud_normals(pts, tree)
        d, _ = tree.query(pts[:: max(1, len(pts) // 500)], k=2)
        spacing = float(np.median(d[:, 1]))
        surface = ScanSurface(points=pts, normals=nrm, border=border, texture=tx, pixels=pix, spacing=spacing,
                              n_valid=n_valid)
        surface.__dict__["tree"] = tree
    return surface


def _fit_pinhole(pts: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> tuple[np.ndarray, float]:
    """Pinhole (fx, fy, cx, cy) that best maps the points to their pixels, and its worst error (px)."""
    z = pts[:, 2]
    a = np.stack([pts[:, 0] / z, np.ones_like(z)], axis=1)
    (fx, cx), *_ = np.linalg.lstsq(a, cols.astype(np.float64), rcond=None)
    b = np.stack([pts[:, 1] / z, np.ones_like(z)], axis=1)
    (fy, cy), *_ = np.linalg.lstsq(b, rows.astype(np.float64), rcond=None)
    err = max(np.abs(a @ [fx, cx] - cols).max(), np.abs(b @ [fy, cy] - rows).max())
    return np.array([fx, fy, cx, cy]), float(err)


@numba.njit(cache=True, nogil=True)
def _projective_nearest(query, points, grid, fx, fy, cx, cy, stride, window, max_distance):
    n = query.shape[0]
    hs, ws = grid.shape
    idx = np.zeros(n, np.int64)
    dist = np.full(n, np.inf)
    md2 = max_distance * max_distance
    for i in range(n):
        z = query[i, 2]
        if not z > 0:
            continue
        gc = int(np.floor((fx * query[i, 0] / z + cx) / stride + 0.5))
        gr = int(np.floor((fy * query[i, 1] / z + cy) / stride + 0.5))
        best = md2
        bi = -1
        for r in range(max(gr - window, 0), min(gr + window + 1, hs)):
            for c in range(max(gc - window, 0), min(gc + window + 1, ws)):
                j = grid[r, c]
                if j < 0:
                    continue
                dx = points[j, 0] - query[i, 0]
                dy = points[j, 1] - query[i, 1]
                dz = points[j, 2] - query[i, 2]
                d2 = dx * dx + dy * dy + dz * dz
                if d2 < best:
                    best = d2
                    bi = j
        if bi >= 0:
            idx[i] = bi
            dist[i] = np.sqrt(best)
    return idx, dist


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
    if surface.grid is not None and not exact:
        fx, fy, cx, cy = surface.projection
        idx, dist = _projective_nearest(q, surface.points, surface.grid, fx, fy, cx, cy, surface.stride,
                                        surface.window, max_distance)
    else:
        dist, idx = surface.tree.query(q, k=1, distance_upper_bound=max_distance,
                                       workers=-1 if len(q) > 6000 else 1)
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
