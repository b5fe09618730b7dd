"""Points on a triangle mesh that follow its deformations: a triangle and barycentric weights each.

The simulated face's landmarks and skin markers are :class:`SurfacePoints`
(:mod:`rig.sim.face`): found once on the rest mesh, frontally
(:func:`surface_points_frontal`, the first surface a ray along ``+z`` meets) or
by the closest point to given 3D positions (:func:`closest_surface_points`),
they are where they are on any mesh of the same topology
(:meth:`SurfacePoints.positions`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["SurfacePoints", "surface_points_frontal", "closest_surface_points"]


@dataclass(frozen=True)
class SurfacePoints:
    """Points on a triangle mesh, as triangle index plus barycentric coordinates.

    Attributes
    ----------
    triangles : (K,) int64, row of ``faces`` holding each point.
    barycentric : (K, 3) float64, weights of the triangle's three vertices (sum 1).
    """

    triangles: np.ndarray
    barycentric: np.ndarray

    def __post_init__(self) -> None:
        tri = np.asarray(self.triangles, dtype=np.int64).reshape(-1)
        bary = np.asarray(self.barycentric, dtype=np.float64).reshape(-1, 3)
        if bary.shape[0] != tri.shape[0]:
            raise ValueError(
                f"barycentric: expected one row per triangle index ({tri.shape[0]}), got {bary.shape[0]}")
        tri.setflags(write=False)
        bary.setflags(write=False)
        object.__setattr__(self, "triangles", tri)
        object.__setattr__(self, "barycentric", bary)

    def __len__(self) -> int:
        return int(self.triangles.shape[0])

    def positions(self, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
        """(K, 3) float64: the points on a mesh with these (possibly deformed) vertices.

        Parameters
        ----------
        vertices : (V, 3) float, mm.
        faces : (F, 3) int, the mesh's triangles (the same topology the points were made on).
        """
        vertices = np.asarray(vertices, dtype=np.float64)
        faces = np.asarray(faces)
        if vertices.ndim != 2 or vertices.shape[1] != 3:
            raise ValueError(f"vertices: expected (V, 3), got {vertices.shape}")
        corners = vertices[faces[self.triangles]]  # (K, 3, 3)
        return np.einsum("kj,kjc->kc", self.barycentric, corners)

    def subset(self, index) -> "SurfacePoints":
        """The points selected by ``index`` (int array or boolean mask)."""
        return SurfacePoints(self.triangles[index], self.barycentric[index])


def surface_points_frontal(vertices: np.ndarray, faces: np.ndarray, xy: np.ndarray) -> SurfacePoints:
    """Surface points hit by rays along ``+z`` through frontal positions ``xy``.

    The first surface met by a ray coming from ``z = -inf`` (the one a frontal
    camera sees) is taken.

    Parameters
    ----------
    vertices : (V, 3) float, mm.
    faces : (F, 3) int.
    xy : (K, 2) float, mm, frontal positions.

    Returns
    -------
    SurfacePoints with K points.

    Raises
    ------
    ValueError if a ray misses the mesh.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    lo = np.minimum(np.minimum(a[:, :2], b[:, :2]), c[:, :2])
    hi = np.maximum(np.maximum(a[:, :2], b[:, :2]), c[:, :2])
    tree = cKDTree((lo + hi) / 2)
    _, near = tree.query(xy, k=min(64, len(f)))
    near = np.atleast_2d(near)
    tris = np.empty(len(xy), dtype=np.int64)
    barys = np.empty((len(xy), 3))
    for k, p in enumerate(xy):
        found = _first_hit(p, near[k], a, b, c, lo, hi)
        if found is None:  # a large triangle far from the nearest centres: test them all
            found = _first_hit(p, np.arange(len(f)), a, b, c, lo, hi)
        if found is None:
            raise ValueError(f"xy: the frontal ray through {p.tolist()} misses the mesh")
        tris[k], barys[k] = found
    return SurfacePoints(tris, barys)


def _first_hit(p, candidates, a, b, c, lo, hi):
    """Among candidate triangles, the nearest (smallest z) whose frontal projection holds p."""
    cand = candidates[np.all((lo[candidates] <= p + 1e-9) & (hi[candidates] >= p - 1e-9), axis=1)]
    best, best_z, best_w = -1, np.inf, None
    for t in cand:
        w = _barycentric_2d(p, a[t, :2], b[t, :2], c[t, :2])
        if w is None or w.min() < -1e-9:
            continue
        z = w @ np.array([a[t, 2], b[t, 2], c[t, 2]])
        if z < best_z:
            w = np.clip(w, 0.0, None)
            best, best_z, best_w = t, z, w / w.sum()
    return None if best < 0 else (best, best_w)


def _barycentric_2d(p, a, b, c):
    d = (b[1] - c[1]) * (a[0] - c[0]) + (c[0] - b[0]) * (a[1] - c[1])
    if abs(d) < 1e-14:
        return None
    w0 = ((b[1] - c[1]) * (p[0] - c[0]) + (c[0] - b[0]) * (p[1] - c[1])) / d
    w1 = ((c[1] - a[1]) * (p[0] - c[0]) + (a[0] - c[0]) * (p[1] - c[1])) / d
    return np.array([w0, w1, 1.0 - w0 - w1])


def closest_surface_points(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> SurfacePoints:
    """The surface points of a mesh closest to 3D ``points`` (exact point-triangle distance).

    Candidate triangles are those around the nearest vertices, so ``points``
    should lie near the surface (within a few triangle sizes).

    Parameters
    ----------
    vertices : (V, 3) float, mm.
    faces : (F, 3) int.
    points : (K, 3) float, mm.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    centroids = v[f].mean(axis=1)
    tree = cKDTree(centroids)
    _, cand = tree.query(pts, k=min(32, len(f)))
    cand = np.atleast_2d(cand)
    tris = np.empty(len(pts), dtype=np.int64)
    barys = np.empty((len(pts), 3))
    for k, p in enumerate(pts):
        best_d, best = np.inf, None
        for t in cand[k]:
            q, w = _closest_on_triangle(p, *v[f[t]])
            d = np.sum((q - p) ** 2)
            if d < best_d:
                best_d, best = d, (t, w)
        tris[k], barys[k] = best
    return SurfacePoints(tris, barys)


def _closest_on_triangle(p, a, b, c):
    """Closest point of triangle abc to p (Ericson, Real-Time Collision Detection 5.1.5) and its weights."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = ab @ ap, ac @ ap
    if d1 <= 0 and d2 <= 0:
        return a, np.array([1.0, 0.0, 0.0])
    bp = p - b
    d3, d4 = ab @ bp, ac @ bp
    if d3 >= 0 and d4 <= d3:
        return b, np.array([0.0, 1.0, 0.0])
    vc = d1 * d4 - d3 * d2
    if vc <= 0 and d1 >= 0 and d3 <= 0:
        t = d1 / (d1 - d3)
        return a + t * ab, np.array([1 - t, t, 0.0])
    cp = p - c
    d5, d6 = ab @ cp, ac @ cp
    if d6 >= 0 and d5 <= d6:
        return c, np.array([0.0, 0.0, 1.0])
    vb = d5 * d2 - d1 * d6
    if vb <= 0 and d2 >= 0 and d6 <= 0:
        t = d2 / (d2 - d6)
        return a + t * ac, np.array([1 - t, 0.0, t])
    va = d3 * d6 - d5 * d4
    if va <= 0 and (d4 - d3) >= 0 and (d5 - d6) >= 0:
        t = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        return b + t * (c - b), np.array([0.0, 1 - t, t])
    denom = 1.0 / (va + vb + vc)
    v_, w_ = vb * denom, vc * denom
    return a + ab * v_ + ac * w_, np.array([1 - v_ - w_, v_, w_])
