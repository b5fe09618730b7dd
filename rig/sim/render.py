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
from typing import Annotated

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from rig.calibration import Calibration
from rig.sim._render_kernels import (
    _add_noise,
    _CameraHits,
    _ProjectorModel,
    _rasterize,
    _shade_geometry,
    _shade_images,
    _ShadedMesh,
    _Shading,
    _ShadowMap,
    _vertex_normals,
    _vertex_triangles,
)
from rig.sim.scenes import Mesh, Scene, rigid_points

__all__ = [
    "checked_set",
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


def checked_set(patterns, times, reference_index: int | None) -> tuple[np.ndarray, np.ndarray, int]:
    """:meth:`Renderer.render_set`'s arguments checked: (patterns (N, Hp, Wp), times (N,) float64 s,
    reference_index, the middle one when None). Raises ValueError naming the wrong one."""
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
    return patterns, times, reference_index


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
        patterns, times, reference_index = checked_set(patterns, times, reference_index)
        n = len(patterns)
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
