"""A small analytic fringe renderer for known-answer tests of the decoder.

Independent of the decoder's code: each camera pixel centre is back-projected
with OpenCV's iterative undistortion (checked by re-projection to 1e-6 px),
its ray is intersected with exact surfaces (planes and spheres), the hit
point is tested for visibility from the projector (shadows cast by the other
surfaces, back faces), projected into the projector with its lens distortion
(``cv2.projectPoints``), and the fringe intensities follow the pattern model
of :mod:`rig.patterns`::

    I_k = ambient + gain * albedo * cos(i) * (offset + modulation * m * cos(Phi + delta_k)) + noise

with ``cos(i)`` the Lambertian shading by the projector (``shading=False``: 1),

sampled at the pixel centre (no blur), so the true phase of every pixel is
known exactly. Noise is Gaussian with a given sigma (DN), from ``rng``;
``quantize`` rounds to 8-bit like a camera.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from rig.calibration import Calibration
from rig.patterns import Orientation, PatternSpec


@dataclass(frozen=True)
class Plane:
    point: tuple[float, float, float]
    normal: tuple[float, float, float]

    def intersect(self, origin: np.ndarray, direction: np.ndarray) -> np.ndarray:
        """Ray parameter t of origin + t * direction (NaN for no hit or t <= 0)."""
        n = np.asarray(self.normal, float)
        n = n / np.linalg.norm(n)
        den = direction @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((np.asarray(self.point) - origin) @ n) / den
        return np.where((np.abs(den) > 1e-12) & (t > 1e-9), t, np.nan)

    def normal_at(self, xyz: np.ndarray) -> np.ndarray:
        n = np.asarray(self.normal, float)
        return np.broadcast_to(n / np.linalg.norm(n), xyz.shape)


@dataclass(frozen=True)
class Sphere:
    center: tuple[float, float, float]
    radius: float

    def intersect(self, origin: np.ndarray, direction: np.ndarray) -> np.ndarray:
        """Nearest positive ray parameter t (direction need not be unit)."""
        c = np.asarray(self.center, float)
        oc = origin - c
        a = np.sum(direction * direction, axis=-1)
        b = 2 * np.sum(direction * oc, axis=-1)
        cc = np.sum(oc * oc, axis=-1) - self.radius**2
        disc = b * b - 4 * a * cc
        with np.errstate(invalid="ignore"):
            sq = np.sqrt(disc)
            t1 = (-b - sq) / (2 * a)
            t2 = (-b + sq) / (2 * a)
        t = np.where(t1 > 1e-9, t1, np.where(t2 > 1e-9, t2, np.nan))
        return np.where(disc >= 0, t, np.nan)

    def normal_at(self, xyz: np.ndarray) -> np.ndarray:
        d = xyz - np.asarray(self.center, float)
        return d / np.linalg.norm(d, axis=-1, keepdims=True)


@dataclass(frozen=True)
class Rendering:
    """Images and the ground truth of one rendered set.

    images : (N, H, W) uint8 (quantize) or float64, DN
    phase : (H, W) float64, true absolute phase (rad), NaN where not lit
    projector_uv : (H, W, 2) float64, projector pixel seen by each camera pixel, NaN where not lit
    xyz : (H, W, 3) float64, mm, camera frame, the surface point of each pixel (NaN: background)
    lit : (H, W) bool, seen by the camera and lit by the projector (inside its image)
    modulation : (H, W) float64, true fringe modulation B (DN), 0 where not lit
    in_marker : (H, W) bool, the pixel sees a cross of the marker (the main one or a further one)
    """

    images: np.ndarray
    phase: np.ndarray
    projector_uv: np.ndarray
    xyz: np.ndarray
    lit: np.ndarray
    modulation: np.ndarray
    in_marker: np.ndarray


def camera_rays(calibration: Calibration) -> np.ndarray:
    """(H, W, 3) float64 ray directions (z = 1) through the camera pixel centres."""
    w, h = calibration.camera_size
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pix = np.stack([xs.ravel(), ys.ravel()], axis=1).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    norm = cv2.undistortPoints(pix, calibration.camera_matrix, calibration.camera_distortion,
                               criteria=crit).reshape(-1, 2)
    rays = np.concatenate([norm, np.ones((norm.shape[0], 1))], axis=1)
    back = calibration.project_to_camera(rays)
    err = np.abs(back - pix.reshape(-1, 2)).max()
    if err > 1e-6:
        raise RuntimeError(f"camera_rays: undistortion did not converge ({err:.2e} px)")
    return rays.reshape(h, w, 3)


def render(calibration: Calibration, spec: PatternSpec, surfaces, *, noise_sigma: float = 1.0,
           gain: float = 200.0, ambient: float = 10.0, albedo: float = 0.8, quantize: bool = True,
           shading: bool = True, rng=None) -> Rendering:
    """Render the camera images of one set of ``spec`` on ``surfaces`` (planes, spheres)."""
    rng = np.random.default_rng(rng)
    rays = camera_rays(calibration)
    h, w = rays.shape[:2]
    origin = np.zeros(3)
    ts = np.stack([s.intersect(origin, rays) for s in surfaces])
    t = np.nanmin(np.where(np.isnan(ts), np.inf, ts), axis=0)
    hit = np.isfinite(t)
    t = np.where(hit, t, np.nan)
    xyz = rays * t[..., None]

    # Visibility from the projector: no other surface between the projector centre and the point,
    # and the point's surface faces the projector.
    pc = calibration.projector_center
    to_pt = np.where(hit[..., None], xyz - pc, 0.0)
    lit = hit.copy()
    for s in surfaces:
        ts_p = s.intersect(pc, to_pt)
        lit &= ~(ts_p < 1 - 1e-7)
    which = np.argmin(np.where(np.isnan(ts), np.inf, ts), axis=0)
    normals = np.zeros_like(xyz)
    for i, s in enumerate(surfaces):
        sel = hit & (which == i)
        normals[sel] = s.normal_at(xyz[sel])
    facing_cam = np.sum(normals * (-xyz), axis=-1)
    facing_proj = np.sum(normals * (pc - xyz), axis=-1)
    lit &= np.sign(facing_cam) == np.sign(facing_proj)

    uv = np.full((h, w, 2), np.nan)
    pts = xyz[hit]
    if len(pts):
        uv[hit] = calibration.project_to_projector(pts)
    pw, ph = calibration.projector_size
    inside = (uv[..., 0] >= -0.5) & (uv[..., 0] <= pw - 0.5) & (uv[..., 1] >= -0.5) & (uv[..., 1] <= ph - 0.5)
    lit &= inside
    uv[~lit] = np.nan

    coord = uv[..., 0] if spec.orientation is Orientation.vertical else uv[..., 1]
    phase = 2 * np.pi * coord / spec.pitch
    m = np.ones((h, w))
    in_marker = np.zeros((h, w), bool)
    if spec.marker is not None:
        mk = spec.marker
        for cu, cv in spec.marker_centers():  # the main cross and the further ones
            du = np.abs(uv[..., 0] - cu)
            dv = np.abs(uv[..., 1] - cv)
            with np.errstate(invalid="ignore"):
                in_marker |= lit & (((du < mk.arm_length / 2) & (dv < mk.arm_width / 2))
                                    | ((dv < mk.arm_length / 2) & (du < mk.arm_width / 2)))
        m[in_marker] = mk.contrast
    if shading:
        to_proj = pc - xyz
        cos_i = np.abs(facing_proj) / np.maximum(np.linalg.norm(np.where(hit[..., None], to_proj, 1.0), axis=-1), 1e-9)
    else:
        cos_i = np.ones((h, w))
    cos_i = np.where(lit, cos_i, 0.0)
    amp = np.where(lit, gain * albedo * cos_i * spec.modulation * m, 0.0)
    mean = ambient + np.where(lit, gain * albedo * cos_i * spec.offset, 0.0)
    images = np.empty((spec.n_patterns, h, w))
    ph_safe = np.where(lit, phase, 0.0)
    for k, delta in enumerate(spec.shifts):
        images[k] = mean + amp * np.cos(ph_safe + delta)
    images += rng.normal(0.0, noise_sigma, images.shape)
    if quantize:
        images = np.clip(np.rint(images), 0, 255).astype(np.uint8)
    return Rendering(images=images, phase=np.where(lit, phase, np.nan), projector_uv=uv, xyz=xyz,
                     lit=lit, modulation=amp, in_marker=in_marker)
