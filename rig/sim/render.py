"""A physically based renderer of what the rig's camera sees.

For each camera pixel (centre at integer coordinates, OpenCV convention):

1. **Ray casting with lens distortion.** The pixel grid is undistorted once
   per calibration (``cv2.undistortPoints``, refined by Newton steps to 1e-9 px), giving
   each pixel's exact ray ``(x_n, y_n, 1)`` in the camera frame. The mesh is
   z-buffer rasterized in that ideal (normalized pinhole) plane, where a
   triangle's image is exactly a straight-edged triangle, against each
   pixel's own ray: the depth is exact (``1/Z`` is affine in the normalized
   plane), so ``xyz`` is the exact point of the mesh on the pixel's ray.
2. **Visibility from the projector.** The mesh is rasterized again in the
   projector's ideal plane (a shadow map with the first triangle per texel,
   at the projector's pixel pitch). A camera-visible point is in shadow when
   one of the first triangles of the 3x3 texels round its projector ray, or
   a triangle sharing a corner with one of them, other than its own or a
   neighbour (sharing a vertex), is crossed by that exact ray more than
   ``shadow_bias_mm`` in front of it, or when all nine texels hold such
   nearer triangles (deep inside a shadow). The
   projector's distortion gives the point's projector pixel ``(u, v)``;
   points outside the projector frame (``-0.5 <= u <= width - 0.5``, same for
   ``v``) get no projector light.
3. **Radiance.** The projector emits ``E = black + (1 - black) * (p / 255) ** gamma``
   for pattern level ``p``; the emitted image (optionally blurred, the lens'
   defocus) is sampled bilinearly at ``(u, v)``. A Lambertian surface of albedo
   ``rho`` with smoothly interpolated normal ``n`` gives, in DN::

       S = k * rho * (brightness * E(u, v) * cos(i) * (d_ref / d)**2 + ambient)

   with ``i`` the angle of incidence from the projector, ``d`` the distance to
   the projector's centre, and ``k = gain * exposure_us / reference_exposure_us``.
4. **Sensor.** ``S + N(0, sigma^2)`` with ``sigma^2 = (gain * read_noise)^2 + gain * S /
   electrons_per_dn`` (read noise and Gaussian-approximated shot noise), then
   rounding to 8 bits and clipping to [0, 255] (saturation). The ground truth's
   ``noise_std`` adds the quantization variance 1/12 DN^2.

The defaults give a white-ish face (albedo 0.6-0.7) a peak of about 200-230
DN and a fringe modulation ``B`` of about 75-100 DN on the frontal skin at
the reference exposure (8 ms); the noise is about 1 DN read noise and 30
electrons per DN (about 2.8 DN in all at 200 DN), so the three-step phase
noise floor ``sqrt(2/3) sigma / B`` is about 0.02-0.03 rad on skin.

Pixels are point-sampled at their centres (no area integration).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated, NamedTuple

import cv2
import numpy as np
from numba import njit
from pydantic import BaseModel, ConfigDict, Field

from rig.calibration import Calibration
from rig.sim.scenes import Mesh, Scene, rigid_points

__all__ = [
    "RenderSettings",
    "PixelGeometry",
    "GroundTruth",
    "RenderedSet",
    "Renderer",
    "camera_rays",
]


class RenderSettings(BaseModel):
    """Physical constants of the simulated projector, camera and room."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    projector_brightness_dn: Annotated[float, Field(ge=0.0, description=(
        "DN seen on a white (albedo 1) surface facing the projector at reference_distance_mm under a "
        "full-white projector pixel, at gain 1 and the reference exposure"))] = 340.0
    projector_gamma: Annotated[float, Field(gt=0.1, le=5.0, description=(
        "emitted intensity ~ (level / 255) ** gamma; 1.0 for the DLPC350's binary-weighted bit planes"))] = 1.0
    projector_black_level: Annotated[float, Field(ge=0.0, lt=0.5, description=(
        "light emitted at level 0, fraction of full white"))] = 0.0
    projector_blur_px: Annotated[float, Field(ge=0.0, le=10.0, description=(
        "standard deviation of the projector lens' Gaussian blur, projector pixels"))] = 0.0
    ambient_dn: Annotated[float, Field(ge=0.0, description=(
        "DN of a white surface under the room light alone, at gain 1 and the reference exposure"))] = 20.0
    reference_distance_mm: Annotated[float, Field(gt=0.0, description=(
        "projector distance at which projector_brightness_dn holds (irradiance falls as 1/d^2)"))] = 825.0
    reference_exposure_us: Annotated[float, Field(gt=0.0, description=(
        "exposure at which the DN figures above hold"))] = 8000.0
    read_noise_dn: Annotated[float, Field(ge=0.0, description="read noise at gain 1, DN rms")] = 1.0
    electrons_per_dn: Annotated[float, Field(gt=0.0, description=(
        "conversion gain at gain 1, electrons per DN (shot noise variance = S / electrons_per_dn)"))] = 30.0
    shadow_bias_mm: Annotated[float, Field(ge=0.0, description=(
        "how far an occluder must be in front of a point along the projector ray to shadow it, mm"))] = 0.1
    shadow_map_scale: Annotated[float, Field(ge=0.25, le=4.0, description=(
        "shadow map texels per projector pixel, along each axis"))] = 1.0


# --------------------------------------------------------------------------- results


@dataclass(frozen=True)
class PixelGeometry:
    """What each camera pixel sees of one mesh (no pattern yet).

    Attributes
    ----------
    seen : (H, W) bool, the pixel's ray hits the mesh.
    xyz : (H, W, 3) float64, mm, camera frame; NaN where not seen.
    triangle : (H, W) int32, index of the mesh triangle hit; -1 where not seen.
    barycentric : (H, W, 3) float64, the hit point's weights on its triangle's vertices.
    normal : (H, W, 3) float64, unit surface normal (interpolated), turned towards the camera; NaN where not seen.
    projector_uv : (H, W, 2) float64, distorted projector pixel (u, v) of the point; NaN where not seen.
    in_frame : (H, W) bool, seen and inside the projector's image.
    lit : (H, W) bool, seen, inside the projector's frame, not shadowed and facing the projector.
    albedo : (H, W) float64, albedo at the point (0 where not seen).
    irradiance : (H, W) float64, ``albedo * cos(i) * (d_ref / d)**2`` where lit, else 0.
    """

    seen: np.ndarray
    xyz: np.ndarray
    triangle: np.ndarray
    barycentric: np.ndarray
    normal: np.ndarray
    projector_uv: np.ndarray
    in_frame: np.ndarray
    lit: np.ndarray
    albedo: np.ndarray
    irradiance: np.ndarray


@dataclass(frozen=True)
class GroundTruth:
    """The truth behind one rendered phase-shift set.

    Geometry is that of the reference exposure (``times[reference_index]``,
    the middle one); when the scene moves, the other exposures saw other points.

    Attributes
    ----------
    xyz : (H, W, 3) float32, mm, camera frame: the exact surface point per pixel; NaN where nothing is seen.
    projector_uv : (H, W, 2) float32, distorted projector coordinates (u = column, v = row) of that point; NaN where not seen.
    seen : (H, W) bool, the camera sees a surface.
    lit : (H, W) bool, seen by the camera and lit by the projector (not shadowed, inside its frame).
    images : (N, H, W) float32, DN, the noiseless images (before noise, quantization and clipping).
    noise_std : (N, H, W) float32, DN, the noise standard deviation of each pixel of each image:
        read, shot and quantization noise (``sqrt(read^2 + S / e + 1/12)``).
    times : (N,) float64, s, mid-exposure time of each image.
    reference_index : int, the exposure whose geometry the arrays above describe.
    static : bool, True when all exposures saw the same geometry.
    """

    xyz: np.ndarray
    projector_uv: np.ndarray
    seen: np.ndarray
    lit: np.ndarray
    images: np.ndarray
    noise_std: np.ndarray
    times: np.ndarray
    reference_index: int
    static: bool

    @property
    def noise_std_rms(self) -> np.ndarray:
        """(H, W) float32, DN: ``sqrt(mean_k noise_std_k^2)``, the sigma of the phase noise floor
        ``sqrt(2/3) * sigma / B`` of three-step phase shifting (averaged over the phase)."""
        return np.sqrt(np.mean(self.noise_std.astype(np.float64) ** 2, axis=0)).astype(np.float32)


@dataclass(frozen=True)
class RenderedSet:
    """One phase-shift set as the camera captured it, with its truth.

    Attributes
    ----------
    images : (N, H, W) uint8, in projection order.
    truth : GroundTruth.
    """

    images: np.ndarray
    truth: GroundTruth


# --------------------------------------------------------------------------- numba kernels


@njit(cache=True)
def _distort(x, y, k1, k2, p1, p2, k3):
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return xd, yd


@njit(cache=True)
def _table_index(table, t0, inv_dt, x, below, above):
    """Look ``x`` up in a table sampled at ``t0 + b / inv_dt``; ``below``/``above`` outside it."""
    f = (x - t0) * inv_dt
    if f < 0.0:
        return below
    b = int(f)
    if b >= table.shape[0]:
        return above
    return table[b]


@njit(cache=True)
def _rasterize(verts, faces, ray_x, ray_y, col_start, col_end, row_start, row_end, table_origin, table_inv_dt,
               near, depth, tri_out, bary_out, want_bary):
    """Z-buffer the triangles against each sample's ray (x_n, y_n, 1) in the device frame.

    verts are device-frame points; ray_x/ray_y (H, W) the samples' normalized
    coordinates. A triangle whose normalized bounding box is [x0, x1] x [y0, y1]
    can only cover columns col_start[bin(x0)] <= j < col_end[bin(x1)] and rows
    row_start[bin(y0)] <= i < row_end[bin(y1)] (conservative tables, see
    ``_SampleGrid``). depth, tri_out and (if want_bary) bary_out, the
    perspective-correct barycentric weights, are updated in place.
    """
    h, w = ray_x.shape
    n_tri = faces.shape[0]
    tx0, ty0 = table_origin[0], table_origin[1]
    ix, iy = table_inv_dt[0], table_inv_dt[1]
    for t in range(n_tri):
        i0, i1, i2 = faces[t, 0], faces[t, 1], faces[t, 2]
        z0, z1, z2 = verts[i0, 2], verts[i1, 2], verts[i2, 2]
        if z0 < near or z1 < near or z2 < near:
            continue
        x0, y0 = verts[i0, 0] / z0, verts[i0, 1] / z0
        x1, y1 = verts[i1, 0] / z1, verts[i1, 1] / z1
        x2, y2 = verts[i2, 0] / z2, verts[i2, 1] / z2
        area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
        if area == 0.0:
            continue
        inv_area = 1.0 / area
        bx0 = min(x0, min(x1, x2))
        bx1 = max(x0, max(x1, x2))
        by0 = min(y0, min(y1, y2))
        by1 = max(y0, max(y1, y2))
        j_start = _table_index(col_start, tx0, ix, bx0, 0, w)
        j_end = _table_index(col_end, tx0, ix, bx1, 0, w)
        if j_start >= j_end:
            continue
        r_start = _table_index(row_start, ty0, iy, by0, 0, h)
        r_end = _table_index(row_end, ty0, iy, by1, 0, h)
        if r_start >= r_end:
            continue
        iz0, iz1, iz2 = 1.0 / z0, 1.0 / z1, 1.0 / z2
        eps = -1e-12
        for i in range(r_start, r_end):
            for j in range(j_start, j_end):
                qx = ray_x[i, j]
                qy = ray_y[i, j]
                if qx < bx0 or qx > bx1 or qy < by0 or qy > by1:
                    continue
                w0 = ((x1 - qx) * (y2 - qy) - (x2 - qx) * (y1 - qy)) * inv_area
                w1 = ((x2 - qx) * (y0 - qy) - (x0 - qx) * (y2 - qy)) * inv_area
                w2 = 1.0 - w0 - w1
                if w0 < eps or w1 < eps or w2 < eps:
                    continue
                inv_z = w0 * iz0 + w1 * iz1 + w2 * iz2
                z = 1.0 / inv_z
                if z < depth[i, j]:
                    depth[i, j] = z
                    tri_out[i, j] = t
                    if want_bary:
                        bary_out[i, j, 0] = w0 * iz0 * z
                        bary_out[i, j, 1] = w1 * iz1 * z
                        bary_out[i, j, 2] = w2 * iz2 * z


@njit(cache=True)
def _vertex_triangles(faces, n_vertices):
    """CSR lists of the triangles round each vertex: those of vertex v are vt_tris[vt_start[v]:vt_start[v + 1]]."""
    counts = np.zeros(n_vertices + 1, dtype=np.int64)
    for t in range(faces.shape[0]):
        for k in range(3):
            counts[faces[t, k] + 1] += 1
    start = np.cumsum(counts)
    fill = start[:-1].copy()
    tris = np.empty(3 * faces.shape[0], dtype=np.int64)
    for t in range(faces.shape[0]):
        for k in range(3):
            v = faces[t, k]
            tris[fill[v]] = t
            fill[v] += 1
    return start, tris


@njit(cache=True)
def _vertex_normals(vertices, faces):
    """(V, 3) area-weighted vertex normals (unnormalized: the shader normalizes)."""
    out = np.zeros_like(vertices)
    for t in range(faces.shape[0]):
        a, b, c = faces[t, 0], faces[t, 1], faces[t, 2]
        e1x = vertices[b, 0] - vertices[a, 0]
        e1y = vertices[b, 1] - vertices[a, 1]
        e1z = vertices[b, 2] - vertices[a, 2]
        e2x = vertices[c, 0] - vertices[a, 0]
        e2y = vertices[c, 1] - vertices[a, 1]
        e2z = vertices[c, 2] - vertices[a, 2]
        nx = e1y * e2z - e1z * e2y
        ny = e1z * e2x - e1x * e2z
        nz = e1x * e2y - e1y * e2x
        for v in (a, b, c):
            out[v, 0] += nx
            out[v, 1] += ny
            out[v, 2] += nz
    return out


@njit(cache=True)
def _ray_hits(verts_proj, c0, c1, c2, xn, yn, z_max):
    """Does the projector ray (xn, yn, 1) cross triangle (c0, c1, c2) (projector frame) nearer than z_max?"""
    z0, z1, z2 = verts_proj[c0, 2], verts_proj[c1, 2], verts_proj[c2, 2]
    if z0 <= 0.0 or z1 <= 0.0 or z2 <= 0.0:
        return False
    x0, y0 = verts_proj[c0, 0] / z0, verts_proj[c0, 1] / z0
    x1, y1 = verts_proj[c1, 0] / z1, verts_proj[c1, 1] / z1
    x2, y2 = verts_proj[c2, 0] / z2, verts_proj[c2, 1] / z2
    area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
    if area == 0.0:
        return False
    w0 = ((x1 - xn) * (y2 - yn) - (x2 - xn) * (y1 - yn)) / area
    w1 = ((x2 - xn) * (y0 - yn) - (x0 - xn) * (y2 - yn)) / area
    w2 = 1.0 - w0 - w1
    if w0 < 0.0 or w1 < 0.0 or w2 < 0.0:
        return False
    return 1.0 / (w0 / z0 + w1 / z1 + w2 / z2) < z_max


@njit(cache=True)
def _ray_plane_depth(verts_proj, c0, c1, c2, xn, yn):
    """Depth at which the projector ray (xn, yn, 1) meets the plane of triangle (c0, c1, c2); inf if parallel."""
    e1x = verts_proj[c1, 0] - verts_proj[c0, 0]
    e1y = verts_proj[c1, 1] - verts_proj[c0, 1]
    e1z = verts_proj[c1, 2] - verts_proj[c0, 2]
    e2x = verts_proj[c2, 0] - verts_proj[c0, 0]
    e2y = verts_proj[c2, 1] - verts_proj[c0, 1]
    e2z = verts_proj[c2, 2] - verts_proj[c0, 2]
    mx = e1y * e2z - e1z * e2y
    my = e1z * e2x - e1x * e2z
    mz = e1x * e2y - e1y * e2x
    den = mx * xn + my * yn + mz
    if den == 0.0:
        return math.inf
    z = (mx * verts_proj[c0, 0] + my * verts_proj[c0, 1] + mz * verts_proj[c0, 2]) / den
    return z if z > 0.0 else math.inf


class _CameraHits(NamedTuple):
    """What the camera's z-buffer found per pixel: its ray ``(ray_x, ray_y, 1)`` (H, W), the depth (H, W) mm,
    the triangle hit (H, W) int32 (-1: none) and the hit's barycentric weights (H, W, 3)."""

    ray_x: np.ndarray
    ray_y: np.ndarray
    depth: np.ndarray
    triangle: np.ndarray
    barycentric: np.ndarray


class _ShadedMesh(NamedTuple):
    """The mesh as the shader reads it: faces (F, 3), the CSR lists of the triangles round each vertex
    (``vt_start``, ``vt_tris``, :func:`_vertex_triangles`), vertex normals (V, 3) and albedo (V,), and the
    vertices in the projector frame (V, 3) mm."""

    faces: np.ndarray
    vt_start: np.ndarray
    vt_tris: np.ndarray
    vertex_normals: np.ndarray
    albedo: np.ndarray
    verts_proj: np.ndarray


class _ProjectorModel(NamedTuple):
    """The projector: pose ``X_p = rotation X_c + translation`` (mm), its centre in the camera frame (3,) mm,
    its camera matrix (3, 3), OpenCV distortion (5,) and image width and height (px)."""

    rotation: np.ndarray
    translation: np.ndarray
    center: np.ndarray
    matrix: np.ndarray
    distortion: np.ndarray
    width: float
    height: float


class _ShadowMap(NamedTuple):
    """The projector's shadow map: the first triangle (Hs, Ws) int32 (-1: none) and its depth (Hs, Ws) mm per
    texel, texel (0, 0) at normalized (x0, y0), texels (dx, dy) apart."""

    triangle: np.ndarray
    depth: np.ndarray
    x0: float
    y0: float
    dx: float
    dy: float


class _Shading(NamedTuple):
    """The shader's outputs, the arrays of :class:`PixelGeometry` of the same names (written where seen)."""

    xyz: np.ndarray
    normal: np.ndarray
    uv: np.ndarray
    in_frame: np.ndarray
    lit: np.ndarray
    albedo: np.ndarray
    irradiance: np.ndarray


@njit(cache=True, inline="always")
def _shares_vertex(c0, c1, c2, a0, a1, a2):
    """Do triangles (c0, c1, c2) and (a0, a1, a2) share a vertex?"""
    return (c0 == a0 or c0 == a1 or c0 == a2 or c1 == a0 or c1 == a1 or c1 == a2
            or c2 == a0 or c2 == a1 or c2 == a2)


@njit(cache=True)
def _corner_triangles_hit(faces, vt_start, vt_tris, verts_proj, c0, c1, c2, a0, a1, a2, xn, yn, z_max):
    """Does the projector ray (xn, yn, 1) cross, nearer than ``z_max``, one of the triangles round the corners
    c0, c1, c2 that shares no vertex with the point's own triangle (a0, a1, a2)?"""
    for c in (c0, c1, c2):
        for q in range(vt_start[c], vt_start[c + 1]):
            o2 = vt_tris[q]
            d0, d1, d2 = faces[o2, 0], faces[o2, 1], faces[o2, 2]
            if _shares_vertex(d0, d1, d2, a0, a1, a2):
                continue
            if _ray_hits(verts_proj, d0, d1, d2, xn, yn, z_max):
                return True
    return False


@njit(cache=True, inline="always")
def _surface_normal(vertex_normals, a0, a1, a2, b0, b1, b2, X, Y, Z):
    """The unit normal at barycentric (b0, b1, b2) of triangle (a0, a1, a2), interpolated from the vertex
    normals and turned towards the camera (the point is (X, Y, Z), camera frame)."""
    nx = b0 * vertex_normals[a0, 0] + b1 * vertex_normals[a1, 0] + b2 * vertex_normals[a2, 0]
    ny = b0 * vertex_normals[a0, 1] + b1 * vertex_normals[a1, 1] + b2 * vertex_normals[a2, 1]
    nz = b0 * vertex_normals[a0, 2] + b1 * vertex_normals[a1, 2] + b2 * vertex_normals[a2, 2]
    nn = math.sqrt(nx * nx + ny * ny + nz * nz)
    if nn > 0.0:
        nx, ny, nz = nx / nn, ny / nn, nz / nn
    if nx * X + ny * Y + nz * Z > 0.0:  # turn it towards the camera
        nx, ny, nz = -nx, -ny, -nz
    return nx, ny, nz


@njit(cache=True)
def _shade_geometry(hits, mesh, projector, smap, near, bias, ref_dist, out):
    """Shade every camera pixel whose ray hits the mesh into ``out``: its point, normal and albedo; its
    projector pixel; whether it is inside the projector's frame, facing it and not in shadow (lit); and its
    irradiance ``albedo * cos(i) * (d_ref / d)^2``.

    The groups' arrays are taken out once, here, and helpers called per pixel or texel get at most the few
    arrays they read: numba counts references to the arrays an inlined helper or a tuple field hands over,
    which inside these loops would cost more than the shading.
    """
    ray_x, ray_y, depth, tri, bary = hits
    faces, vt_start, vt_tris, vertex_normals, albedo_v, verts_proj = mesh
    rot, trans, proj_center, kp, dp, proj_w, proj_h = projector
    smap_tri, smap_depth, sx0, sy0, sdx, sdy = smap
    xyz, normal, uv, in_frame, lit, albedo, irradiance = out
    h, w = ray_x.shape
    fx, skew, cx, fy, cy = kp[0, 0], kp[0, 1], kp[0, 2], kp[1, 1], kp[1, 2]
    k1, k2, p1, p2, k3 = dp[0], dp[1], dp[2], dp[3], dp[4]
    sh, sw = smap_tri.shape
    for i in range(h):
        for j in range(w):
            t = tri[i, j]
            if t < 0:
                continue
            z = depth[i, j]
            X = ray_x[i, j] * z
            Y = ray_y[i, j] * z
            Z = z
            xyz[i, j, 0], xyz[i, j, 1], xyz[i, j, 2] = X, Y, Z
            a0, a1, a2 = faces[t, 0], faces[t, 1], faces[t, 2]
            b0, b1, b2 = bary[i, j, 0], bary[i, j, 1], bary[i, j, 2]
            nx, ny, nz = _surface_normal(vertex_normals, a0, a1, a2, b0, b1, b2, X, Y, Z)
            normal[i, j, 0], normal[i, j, 1], normal[i, j, 2] = nx, ny, nz
            alb = b0 * albedo_v[a0] + b1 * albedo_v[a1] + b2 * albedo_v[a2]
            albedo[i, j] = alb
            # the point in the projector frame
            px = rot[0, 0] * X + rot[0, 1] * Y + rot[0, 2] * Z + trans[0]
            py = rot[1, 0] * X + rot[1, 1] * Y + rot[1, 2] * Z + trans[1]
            pz = rot[2, 0] * X + rot[2, 1] * Y + rot[2, 2] * Z + trans[2]
            if pz < near:
                continue
            xn, yn = px / pz, py / pz
            xd, yd = _distort(xn, yn, k1, k2, p1, p2, k3)
            u = fx * xd + skew * yd + cx
            v = fy * yd + cy
            uv[i, j, 0], uv[i, j, 1] = u, v
            if u < -0.5 or u > proj_w - 0.5 or v < -0.5 or v > proj_h - 0.5:
                continue
            in_frame[i, j] = True
            # facing the projector?
            lx, ly, lz = proj_center[0] - X, proj_center[1] - Y, proj_center[2] - Z
            dist = math.sqrt(lx * lx + ly * ly + lz * lz)
            cos_i = (nx * lx + ny * ly + nz * lz) / dist
            if cos_i <= 0.0:
                continue
            # shadow: is a triangle other than the point's own (or a neighbour) on the projector
            # ray in front of it? Candidates are the first triangles of the 3x3 shadow-map texels
            # round the ray, each tested exactly against the ray; a point whose whole
            # neighbourhood is covered by nearer surfaces is in shadow too.
            sj = int(math.floor((xn - sx0) / sdx + 0.5))
            si = int(math.floor((yn - sy0) / sdy + 0.5))
            shadowed = False
            covered = True
            occluder_gap = max(bias, 1.0)
            for di in range(-1, 2):
                for dj in range(-1, 2):
                    ii, jj = si + di, sj + dj
                    if not (0 <= ii < sh and 0 <= jj < sw):
                        covered = False
                        continue
                    o = smap_tri[ii, jj]
                    if o < 0 or o == t:
                        covered = False
                        continue
                    c0, c1, c2 = faces[o, 0], faces[o, 1], faces[o, 2]
                    if _shares_vertex(c0, c1, c2, a0, a1, a2) or smap_depth[ii, jj] >= pz - bias:
                        covered = False
                        continue
                    if _ray_hits(verts_proj, c0, c1, c2, xn, yn, pz - bias):
                        shadowed = True
                        break
                    # the ray may cross a neighbour of the stored triangle instead (small or
                    # steep triangles): if the stored triangle's plane lies well in front of the
                    # point along the ray (an occluding surface, not the point's own surface
                    # seen beside it), test the triangles round its corners
                    if _ray_plane_depth(verts_proj, c0, c1, c2, xn, yn) >= pz - occluder_gap:
                        continue
                    if _corner_triangles_hit(faces, vt_start, vt_tris, verts_proj, c0, c1, c2, a0, a1, a2, xn,
                                             yn, pz - bias):
                        shadowed = True
                        break
                if shadowed:
                    break
            shadowed = shadowed or covered
            if shadowed:
                continue
            lit[i, j] = True
            irradiance[i, j] = alb * cos_i * (ref_dist / dist) ** 2


@njit(cache=True)
def _shade_images(lit, uv, irradiance, albedo, emitted, mixing, k_ambient, k_projector, out):
    """out[m] = k_ambient * albedo + k_projector * irradiance * sum_k mixing[m, k] * E_k(u, v), E_k sampled
    bilinearly (centres at integers, edges clamped) at each lit pixel's projector coordinates."""
    n, hp, wp = emitted.shape
    n_out = mixing.shape[0]
    h, w = lit.shape
    sample = np.empty(n)
    for i in range(h):
        for j in range(w):
            base = k_ambient * albedo[i, j]
            if not lit[i, j]:
                for m in range(n_out):
                    out[m, i, j] = base
                continue
            uu = min(max(uv[i, j, 0], 0.0), wp - 1.0)
            vv = min(max(uv[i, j, 1], 0.0), hp - 1.0)
            j0 = int(math.floor(uu))
            i0 = int(math.floor(vv))
            j1 = min(j0 + 1, wp - 1)
            i1 = min(i0 + 1, hp - 1)
            fu = uu - j0
            fv = vv - i0
            for k in range(n):
                top = emitted[k, i0, j0] * (1.0 - fu) + emitted[k, i0, j1] * fu
                bot = emitted[k, i1, j0] * (1.0 - fu) + emitted[k, i1, j1] * fu
                sample[k] = top * (1.0 - fv) + bot * fv
            light = k_projector * irradiance[i, j]
            for m in range(n_out):
                acc = 0.0
                for k in range(n):
                    acc += mixing[m, k] * sample[k]
                out[m, i, j] = base + light * acc


@njit(cache=True)
def _add_noise(signal, z, read_var, shot_per_dn, out):
    """out = clip(rint(signal + sqrt(read_var + shot_per_dn * max(signal, 0)) * z), 0, 255) as uint8."""
    flat_s = signal.reshape(-1)
    flat_z = z.reshape(-1)
    flat_o = out.reshape(-1)
    for q in range(flat_s.shape[0]):
        sg = flat_s[q]
        sd = math.sqrt(read_var + shot_per_dn * max(sg, 0.0))
        v = np.rint(sg + sd * flat_z[q])
        flat_o[q] = np.uint8(min(max(v, 0.0), 255.0))


# --------------------------------------------------------------------------- rays


def camera_rays(camera_matrix: np.ndarray, distortion: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H, W, 2) float64: the normalized ray ``(x_n, y_n)`` (ray = ``(x_n, y_n, 1)``) of each pixel centre.

    The inverse of OpenCV's distortion model, refined by Newton steps so that
    re-projecting each ray lands on its pixel centre within 1e-9 px.
    """
    w, h = size
    jj, ii = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pix = np.stack([jj, ii], -1).reshape(-1, 1, 2)
    k = np.asarray(camera_matrix, np.float64)
    d = np.asarray(distortion, np.float64).reshape(-1)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
    und = cv2.undistortPoints(pix, k, d, None, None, None, crit).reshape(-1, 2)
    target = pix.reshape(-1, 2)
    # Newton refinement on the forward model (vectorized, numerical Jacobian free: analytic)
    x, y = und[:, 0].copy(), und[:, 1].copy()
    k1, k2, p1, p2, k3 = d[:5]
    fx, s, cx, fy, cy = k[0, 0], k[0, 1], k[0, 2], k[1, 1], k[1, 2]
    for _ in range(6):
        r2 = x * x + y * y
        rad = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        drad = k1 + r2 * (2 * k2 + 3 * k3 * r2)  # d rad / d r2
        xd = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        u = fx * xd + s * yd + cx
        v = fy * yd + cy
        # Jacobian of (xd, yd) wrt (x, y)
        a = rad + x * drad * 2 * x + 2 * p1 * y + 6 * p2 * x
        b = x * drad * 2 * y + 2 * p1 * x + 2 * p2 * y
        c = y * drad * 2 * x + 2 * p1 * x + 2 * p2 * y
        e = rad + y * drad * 2 * y + 6 * p1 * y + 2 * p2 * x
        ju = np.stack([fx * a + s * c, fx * b + s * e], -1)
        jv = np.stack([fy * c, fy * e], -1)
        ru, rv = target[:, 0] - u, target[:, 1] - v
        det = ju[:, 0] * jv[:, 1] - ju[:, 1] * jv[:, 0]
        x += (jv[:, 1] * ru - ju[:, 1] * rv) / det
        y += (-jv[:, 0] * ru + ju[:, 0] * rv) / det
    return np.stack([x, y], -1).reshape(h, w, 2)


class _SampleGrid:
    """Sample rays of a device (camera pixels or shadow-map texels) and the rasterizer's lookup tables.

    ``ray_x``, ``ray_y`` (H, W): normalized coordinates of each sample's ray.
    The tables map a normalized coordinate, binned at ``bins_per_sample``
    bins per sample spacing, to a conservative range of columns (rows):
    ``col_start[b]`` is the first column holding any sample with
    ``x >= bin_start(b)`` and ``col_end[b]`` one past the last column holding
    any sample with ``x <= bin_end(b)`` (monotone because the columns' x
    ranges are: lens distortion keeps the pixel grid's order).
    """

    def __init__(self, ray_x: np.ndarray, ray_y: np.ndarray, bins_per_sample: int = 4):
        self.ray_x = np.ascontiguousarray(ray_x, dtype=np.float64)
        self.ray_y = np.ascontiguousarray(ray_y, dtype=np.float64)
        h, w = self.ray_x.shape
        col_hi = np.maximum.accumulate(self.ray_x.max(axis=0))
        col_lo = np.minimum.accumulate(self.ray_x.min(axis=0)[::-1])[::-1]
        row_hi = np.maximum.accumulate(self.ray_y.max(axis=1))
        row_lo = np.minimum.accumulate(self.ray_y.min(axis=1)[::-1])[::-1]
        dx = (col_hi[-1] - col_lo[0]) / max(w - 1, 1) / bins_per_sample
        dy = (row_hi[-1] - row_lo[0]) / max(h - 1, 1) / bins_per_sample
        x0, y0 = col_lo[0] - 2 * dx, row_lo[0] - 2 * dy
        nx = int(math.ceil((col_hi[-1] - x0) / dx)) + 3
        ny = int(math.ceil((row_hi[-1] - y0) / dy)) + 3
        bx = x0 + dx * np.arange(nx + 1)
        by = y0 + dy * np.arange(ny + 1)
        self.col_start = np.searchsorted(col_hi, bx[:-1], side="left").astype(np.int64)
        self.col_end = np.searchsorted(col_lo, bx[1:], side="right").astype(np.int64)
        self.row_start = np.searchsorted(row_hi, by[:-1], side="left").astype(np.int64)
        self.row_end = np.searchsorted(row_lo, by[1:], side="right").astype(np.int64)
        self.origin = np.array([x0, y0])
        self.inv_dt = np.array([1.0 / dx, 1.0 / dy])

    def rasterize(self, verts: np.ndarray, faces: np.ndarray, near: float, want_bary: bool):
        """Depth (H, W) float64 (inf: nothing), triangle (H, W) int32 (-1) and barycentric (H, W, 3) or None."""
        h, w = self.ray_x.shape
        depth = np.full((h, w), np.inf)
        tri = np.full((h, w), -1, dtype=np.int32)
        bary = np.zeros((h, w, 3)) if want_bary else np.zeros((1, 1, 3))
        _rasterize(np.ascontiguousarray(verts, dtype=np.float64), faces, self.ray_x, self.ray_y,
                   self.col_start, self.col_end, self.row_start, self.row_end, self.origin, self.inv_dt,
                   float(near), depth, tri, bary, bool(want_bary))
        return depth, tri, (bary if want_bary else None)


# --------------------------------------------------------------------------- renderer


class Renderer:
    """Renders meshes as the calibrated rig's camera sees them under its projector.

    Parameters
    ----------
    calibration : Calibration of the rig (camera and projector intrinsics, distortion, pose).
    settings : RenderSettings (defaults documented there).

    The camera rays and the shadow-map grid are computed once here. The last
    mesh's :class:`PixelGeometry` is cached (keyed on the Mesh object), so the
    exposures of a static scene share one ray casting.

    Examples
    --------
    >>> from rig.sim.calibration import simulated_calibration
    >>> from rig.sim.scenes import plane_scene
    >>> from rig.patterns import PatternSpec, fringe_patterns
    >>> r = Renderer(simulated_calibration())
    >>> s = r.render_set(plane_scene(), fringe_patterns(PatternSpec()), times=[0.0, 0.01, 0.02], rng=0)
    >>> s.images.shape
    (3, 480, 640)
    """

    near_mm = 1.0

    def __init__(self, calibration: Calibration, settings: RenderSettings | None = None):
        if not isinstance(calibration, Calibration):
            raise TypeError(f"calibration: expected a Calibration, got {type(calibration).__name__}")
        if settings is None:
            settings = RenderSettings()
        if not isinstance(settings, RenderSettings):
            raise TypeError(f"settings: expected RenderSettings or None, got {type(settings).__name__}")
        self.calibration = calibration
        self.settings = settings
        cal = calibration
        rays = camera_rays(cal.camera_matrix, cal.camera_distortion, cal.camera_size)
        self._camera_grid = _SampleGrid(rays[..., 0], rays[..., 1])
        # shadow map: a regular grid in the projector's normalized plane covering its (undistorted) frame
        pw, ph = cal.projector_size
        border = np.concatenate([
            np.stack([np.linspace(-0.5, pw - 0.5, 64), np.full(64, -0.5)], 1),
            np.stack([np.linspace(-0.5, pw - 0.5, 64), np.full(64, ph - 0.5)], 1),
            np.stack([np.full(64, -0.5), np.linspace(-0.5, ph - 0.5, 64)], 1),
            np.stack([np.full(64, pw - 0.5), np.linspace(-0.5, ph - 0.5, 64)], 1),
        ])
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
        bn = cv2.undistortPoints(border.reshape(-1, 1, 2), cal.projector_matrix, cal.projector_distortion,
                                 None, None, None, crit).reshape(-1, 2)
        sdx = 1.0 / (cal.projector_matrix[0, 0] * settings.shadow_map_scale)
        sdy = 1.0 / (cal.projector_matrix[1, 1] * settings.shadow_map_scale)
        x0, x1 = bn[:, 0].min() - 4 * sdx, bn[:, 0].max() + 4 * sdx
        y0, y1 = bn[:, 1].min() - 4 * sdy, bn[:, 1].max() + 4 * sdy
        sw, sh = int(math.ceil((x1 - x0) / sdx)) + 1, int(math.ceil((y1 - y0) / sdy)) + 1
        self._smap = (x0, y0, sdx, sdy)
        gx = x0 + sdx * np.arange(sw)
        gy = y0 + sdy * np.arange(sh)
        self._shadow_grid = _SampleGrid(np.broadcast_to(gx[None, :], (sh, sw)),
                                        np.broadcast_to(gy[:, None], (sh, sw)), bins_per_sample=2)
        self._cache_mesh = None
        self._cache_geometry = None
        self._cache_patterns = None
        self._cache_emitted = None

    @property
    def image_shape(self) -> tuple[int, int]:
        """(H, W) of the camera images."""
        w, h = self.calibration.camera_size
        return (h, w)

    # ---- geometry

    def geometry(self, mesh: Mesh) -> PixelGeometry:
        """Ray-cast ``mesh`` (camera frame, mm) from the camera and the projector.

        Returns
        -------
        PixelGeometry (cached for the last Mesh object passed).
        """
        if not isinstance(mesh, Mesh):
            raise TypeError(f"mesh: expected a Mesh, got {type(mesh).__name__}")
        if mesh is self._cache_mesh:
            return self._cache_geometry
        cal, st = self.calibration, self.settings
        h, w = self.image_shape
        verts = mesh.vertices
        faces = mesh.faces
        # camera z-buffer
        depth, tri, bary = self._camera_grid.rasterize(verts, faces, self.near_mm, want_bary=True)
        # projector shadow map
        rot, trans = np.ascontiguousarray(cal.R), np.ascontiguousarray(cal.T)
        verts_proj = rigid_points(verts, rot, trans)
        s_depth, s_tri, _ = self._shadow_grid.rasterize(verts_proj, faces, self.near_mm, want_bary=False)
        # shading geometry
        vn = _vertex_normals(verts, faces)
        xyz = np.full((h, w, 3), np.nan)
        normal = np.full((h, w, 3), np.nan)
        uv = np.full((h, w, 2), np.nan)
        in_frame = np.zeros((h, w), dtype=bool)
        lit = np.zeros((h, w), dtype=bool)
        albedo = np.zeros((h, w))
        irradiance = np.zeros((h, w))
        pw, ph = cal.projector_size
        x0, y0, sdx, sdy = self._smap
        vt_start, vt_tris = _vertex_triangles(faces, len(verts))
        hits = _CameraHits(self._camera_grid.ray_x, self._camera_grid.ray_y, depth, tri, bary)
        shaded = _ShadedMesh(faces, vt_start, vt_tris, vn, mesh.albedo, verts_proj)
        projector = _ProjectorModel(rot, trans, np.ascontiguousarray(cal.projector_center),
                                    np.ascontiguousarray(cal.projector_matrix),
                                    np.ascontiguousarray(cal.projector_distortion), float(pw), float(ph))
        out = _Shading(xyz, normal, uv, in_frame, lit, albedo, irradiance)
        _shade_geometry(hits, shaded, projector, _ShadowMap(s_tri, s_depth, x0, y0, sdx, sdy), self.near_mm,
                        st.shadow_bias_mm, st.reference_distance_mm, out)
        seen = tri >= 0
        geometry = PixelGeometry(seen=seen, xyz=xyz, triangle=tri, barycentric=bary, normal=normal,
                                 projector_uv=uv, in_frame=in_frame, lit=lit, albedo=albedo, irradiance=irradiance)
        for arr in (seen, xyz, tri, bary, normal, uv, in_frame, lit, albedo, irradiance):
            arr.setflags(write=False)
        self._cache_mesh, self._cache_geometry = mesh, geometry
        return geometry

    # ---- projector light

    def emitted(self, patterns: np.ndarray) -> np.ndarray:
        """(N, Hp, Wp) float32: the light the projector emits for 8-bit ``patterns`` (fraction of full white).

        ``black + (1 - black) * (p / 255) ** gamma``, blurred by ``projector_blur_px``.
        Accepts one (Hp, Wp) image too (returned as (1, Hp, Wp)).
        """
        p = np.asarray(patterns)
        if p.ndim == 2:
            p = p[None]
        pw, ph = self.calibration.projector_size
        if p.ndim != 3 or p.shape[1:] != (ph, pw) or p.dtype != np.uint8:
            raise ValueError(f"patterns: expected (N, {ph}, {pw}) uint8 projector images, got {p.shape} {p.dtype}")
        if self._cache_patterns is not None and self._cache_patterns.shape == p.shape and np.array_equal(
                self._cache_patterns, p):
            return self._cache_emitted.copy()
        st = self.settings
        lut = (st.projector_black_level + (1 - st.projector_black_level)
               * (np.arange(256) / 255.0) ** st.projector_gamma).astype(np.float32)
        out = lut[p]
        if st.projector_blur_px > 0:
            for k in range(len(out)):
                out[k] = cv2.GaussianBlur(out[k], (0, 0), st.projector_blur_px, borderType=cv2.BORDER_REPLICATE)
        self._cache_patterns, self._cache_emitted = p.copy(), out.copy()
        return out

    def radiance(self, geometry: PixelGeometry, emitted: np.ndarray, exposure_us: float | None = None,
                 gain: float = 1.0) -> np.ndarray:
        """(N, H, W) float32, DN: the noiseless images of ``geometry``, one per emitted image.

        Parameters
        ----------
        geometry : PixelGeometry of the exposure.
        emitted : (N, Hp, Wp) float32 from :meth:`emitted`, each shown for the whole exposure.
        exposure_us : camera exposure, µs (default: the reference exposure).
        gain : camera analog gain (multiplies the signal).
        """
        emitted = self._check_emitted(emitted)
        return self._shade(geometry, emitted, np.eye(len(emitted)), exposure_us, gain)

    def exposure_image(self, geometry: PixelGeometry, emitted: np.ndarray, weights, exposure_us: float | None = None,
                       gain: float = 1.0) -> np.ndarray:
        """(H, W) float32, DN: one noiseless exposure during which the projector showed several images.

        ``weights[k]`` is the fraction of the exposure during which ``emitted[k]``
        was shown (the projector is dark for the rest); the room light lasts the
        whole exposure.
        """
        emitted = self._check_emitted(emitted)
        weights = np.asarray(weights, dtype=np.float64).reshape(-1)
        if weights.shape != (len(emitted),) or np.any(weights < 0):
            raise ValueError(f"weights: expected {len(emitted)} non-negative fractions, got {weights.tolist()}")
        return self._shade(geometry, emitted, weights[None, :], exposure_us, gain)[0]

    def _shade(self, geometry: PixelGeometry, emitted: np.ndarray, mixing: np.ndarray, exposure_us, gain):
        k = self._scale(exposure_us, gain)
        st = self.settings
        h, w = self.image_shape
        out = np.empty((len(mixing), h, w), dtype=np.float32)
        if len(emitted) == 0:
            emitted, mixing = np.zeros((1, 1, 1), np.float32), np.zeros((len(mixing), 1))
        _shade_images(geometry.lit, geometry.projector_uv, geometry.irradiance, geometry.albedo, emitted,
                      np.ascontiguousarray(mixing, dtype=np.float64), k * st.ambient_dn,
                      k * st.projector_brightness_dn, out)
        return out

    def _check_emitted(self, emitted) -> np.ndarray:
        emitted = np.asarray(emitted, dtype=np.float32)
        if emitted.ndim == 2:
            emitted = emitted[None]
        pw, ph = self.calibration.projector_size
        if emitted.ndim != 3 or emitted.shape[1:] != (ph, pw):
            raise ValueError(f"emitted: expected (N, {ph}, {pw}) emitted images, got {emitted.shape}")
        return np.ascontiguousarray(emitted)

    def _scale(self, exposure_us, gain) -> float:
        st = self.settings
        if exposure_us is None:
            exposure_us = st.reference_exposure_us
        if not (exposure_us > 0 and math.isfinite(exposure_us)):
            raise ValueError(f"exposure_us: expected a positive exposure in µs, got {exposure_us}")
        if not (gain > 0 and math.isfinite(gain)):
            raise ValueError(f"gain: expected a positive gain, got {gain}")
        return float(gain) * float(exposure_us) / st.reference_exposure_us

    # ---- sensor

    def noise_std(self, signal: np.ndarray, gain: float = 1.0, quantization: bool = True) -> np.ndarray:
        """Noise standard deviation (DN) of pixels with noiseless ``signal`` (DN): read, shot, and
        (with ``quantization``) the 8-bit rounding's 1/12 DN^2."""
        st = self.settings
        var = (gain * st.read_noise_dn) ** 2 + gain * np.maximum(signal, 0.0) / st.electrons_per_dn
        if quantization:
            var = var + 1.0 / 12.0
        return np.sqrt(var).astype(np.float32)

    def expose(self, signal: np.ndarray, rng=None, gain: float = 1.0) -> np.ndarray:
        """uint8 images from noiseless ``signal`` (DN): Gaussian read and shot noise, rounding, clipping at 0 and 255."""
        rng = np.random.default_rng(rng)
        signal = np.ascontiguousarray(signal, dtype=np.float32)
        st = self.settings
        z = rng.standard_normal(signal.shape, dtype=np.float32)
        out = np.empty(signal.shape, dtype=np.uint8)
        _add_noise(signal, z, (gain * st.read_noise_dn) ** 2, gain / st.electrons_per_dn, out)
        return out

    # ---- one set

    def render_set(self, scene: Scene, patterns: np.ndarray, times, exposure_us: float | None = None,
                   gain: float = 1.0, rng=None, reference_index: int | None = None) -> RenderedSet:
        """Capture one phase-shift set: pattern ``k`` lights the scene at ``times[k]``.

        Parameters
        ----------
        scene : Scene (``mesh_at(t)``, camera frame).
        patterns : (N, Hp, Wp) uint8 projector images in projection order.
        times : (N,) float, s, mid-exposure time of each capture.
        exposure_us, gain : camera settings (see :meth:`radiance`).
        rng : seed or Generator for the sensor noise.
        reference_index : exposure whose geometry the ground truth describes (default: the middle one, N // 2).

        Returns
        -------
        RenderedSet: images (N, H, W) uint8 and their GroundTruth.
        """
        patterns = np.asarray(patterns)
        if patterns.ndim != 3:
            raise ValueError(f"patterns: expected (N, Hp, Wp) uint8, got shape {patterns.shape}")
        times = np.asarray(times, dtype=np.float64).reshape(-1)
        n = len(patterns)
        if times.shape != (n,):
            raise ValueError(f"times: expected {n} times (one per pattern), got {times.shape[0]}")
        if reference_index is None:
            reference_index = n // 2
        if not 0 <= reference_index < n:
            raise ValueError(f"reference_index: expected 0 <= index < {n}, got {reference_index}")
        rng = np.random.default_rng(rng)
        emitted = self.emitted(patterns)
        h, w = self.image_shape
        images = np.empty((n, h, w), dtype=np.float32)
        meshes = [scene.mesh_at(float(t)) for t in times]
        static = all(m is meshes[0] for m in meshes)
        if static:
            geometry = self.geometry(meshes[0])
            images[:] = self.radiance(geometry, emitted, exposure_us, gain)
            ref = geometry
        else:
            ref = None
            for k, m in enumerate(meshes):
                g = self.geometry(m)
                images[k] = self.radiance(g, emitted[k:k + 1], exposure_us, gain)[0]
                if k == reference_index:
                    ref = g
        captured = self.expose(images, rng, gain)
        truth = GroundTruth(
            xyz=ref.xyz.astype(np.float32),
            projector_uv=ref.projector_uv.astype(np.float32),
            seen=ref.seen.copy(),
            lit=ref.lit.copy(),
            images=images,
            noise_std=self.noise_std(images, gain),
            times=times.copy(),
            reference_index=int(reference_index),
            static=bool(static),
        )
        return RenderedSet(images=captured, truth=truth)
