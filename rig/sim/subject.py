"""The simulated subject: synthetic faces performing expressions, and their scans, with ground truth.

Subjects are the parametric faces of :mod:`rig.sim.face` (other shapes than the
tracker's generic face: identity variation), performing expression sequences
(smile, raised brows, jaw open and mixtures; :func:`rig.sim.face.expression_displacement`,
displacement fields that the tracker's own parameters can't reproduce exactly)
under rigid head motion (up to +-10 degrees and +-20 mm). Markers are points
on the skin (``SurfacePoints``, triangle + barycentric) with their true
trajectories.

Scans come two ways:

- :meth:`SyntheticSequence.scan`: fast direct sampling. The rig camera's
  rays (pinhole of the default calibration: 640x480, f = 1600 px, so 0.5 mm per
  pixel at 800 mm; lens distortion left out, it only moves the samples) are
  cast on the mesh; a hit gets Gaussian noise of 0.2 mm along the ray;
  grazing surfaces (incidence beyond 78 degrees), a few random holes and the
  image border drop points as in a real scan. Seeded per frame.
- :meth:`SyntheticSequence.fringe_scan`: the full simulated rig (render the three fringe images
  through the simulated projector and camera, with lens distortion, shadows and sensor noise, and
  decode them with :mod:`rig.decode`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numba
import numpy as np

from rig.patterns import PatternSpec
from rig.sim.face import FaceIdentity, FaceMesh, SurfacePoints, expression_displacement, face_mesh
from rig.sim.scenes import Mesh, MeshScene

__all__ = [
    "SyntheticScan",
    "SyntheticSequence",
    "EXPRESSION_KINDS",
    "MARKER_NAMES",
    "make_sequence",
    "skin_albedo",
    "sample_scan",
    "default_camera_matrix",
    "landmarks_on_scan",
]

EXPRESSION_KINDS = ("neutral", "smile", "brows_up", "jaw_open", "mixed")

#: Skin markers: the paper's (mouth corner, upper mouth, cheek, nose tip) and more.
MARKER_NAMES = ("mouth_corner_left", "mouth_corner_right", "upper_mouth", "lower_lip", "cheek_left",
                "cheek_right", "nose_tip", "chin", "brow_left", "forehead", "nose_bridge")

#: Head-frame point placed on the optical axis at the working distance.
_FACE_CENTRE = np.array([0.0, 5.0, 0.0])
WORKING_DISTANCE_MM = 800.0


def default_camera_matrix() -> np.ndarray:
    """(3, 3) the simulated rig's camera matrix (f = 1600 px, 640x480)."""
    return np.array([[1600.0, 0.0, 322.5], [0.0, 1600.0, 237.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True, eq=False)
class SyntheticScan:
    """An organized scan with what produced it.

    Attributes
    ----------
    xyz : (H, W, 3) float32, mm, camera frame, NaN where invalid
    texture : (H, W) float32 in [0, 1], NaN where nothing was hit
    triangle : (H, W) int32, hit triangle, -1 where none
    decoded : bool, False when the fringe decode failed (then ``xyz`` is
        all NaN, as the decoder gives it; direct sampling: always True)
    message : str, the decoder's warnings (fringe scans)
    """

    xyz: np.ndarray
    texture: np.ndarray
    triangle: np.ndarray
    decoded: bool = True
    message: str = ""


@numba.njit(cache=True)
def _raycast(vertices, faces, fx, fy, cx, cy, width, height, depth, tri_id, bary):
    for f in range(faces.shape[0]):
        a = vertices[faces[f, 0]]
        b = vertices[faces[f, 1]]
        c = vertices[faces[f, 2]]
        if a[2] <= 1.0 or b[2] <= 1.0 or c[2] <= 1.0:
            continue
        ua, va = fx * a[0] / a[2] + cx, fy * a[1] / a[2] + cy
        ub, vb = fx * b[0] / b[2] + cx, fy * b[1] / b[2] + cy
        uc, vc = fx * c[0] / c[2] + cx, fy * c[1] / c[2] + cy
        u0 = max(int(np.ceil(min(ua, ub, uc))), 0)
        u1 = min(int(np.floor(max(ua, ub, uc))), width - 1)
        v0 = max(int(np.ceil(min(va, vb, vc))), 0)
        v1 = min(int(np.floor(max(va, vb, vc))), height - 1)
        if u0 > u1 or v0 > v1:
            continue
        e1 = b - a
        e2 = c - a
        for v in range(v0, v1 + 1):
            for u in range(u0, u1 + 1):
                dx = (u - cx) / fx
                dy = (v - cy) / fy
                # Moller-Trumbore with ray origin 0, direction (dx, dy, 1)
                px = dy * e2[2] - 1.0 * e2[1]
                py = 1.0 * e2[0] - dx * e2[2]
                pz = dx * e2[1] - dy * e2[0]
                det = e1[0] * px + e1[1] * py + e1[2] * pz
                if abs(det) < 1e-12:
                    continue
                inv = 1.0 / det
                tx, ty, tz = -a[0], -a[1], -a[2]
                bu = (tx * px + ty * py + tz * pz) * inv
                if bu < 0.0 or bu > 1.0:
                    continue
                qx = ty * e1[2] - tz * e1[1]
                qy = tz * e1[0] - tx * e1[2]
                qz = tx * e1[1] - ty * e1[0]
                bv = (dx * qx + dy * qy + 1.0 * qz) * inv
                if bv < 0.0 or bu + bv > 1.0:
                    continue
                t = (e2[0] * qx + e2[1] * qy + e2[2] * qz) * inv
                if t > 0.0 and t < depth[v, u]:
                    depth[v, u] = t
                    tri_id[v, u] = f
                    bary[v, u, 0] = 1.0 - bu - bv
                    bary[v, u, 1] = bu
                    bary[v, u, 2] = bv


def sample_scan(vertices: np.ndarray, faces: np.ndarray, albedo: np.ndarray | None = None, rng=None,
                camera_matrix: np.ndarray | None = None, image_size: tuple[int, int] = (640, 480),
                depth_noise_mm: float = 0.2, n_holes: int = 2, max_incidence_deg: float = 78.0) -> SyntheticScan:
    """Scan a mesh by casting the camera's rays (fast direct sampling).

    Parameters
    ----------
    vertices : (V, 3) float, mm, camera frame (in front of the camera, z > 0)
    faces : (F, 3) int, outward normals ``cross(v1 - v0, v2 - v0)``
    albedo : (V,) float in [0, 1], optional (0.6 everywhere by default)
    rng : seed or numpy Generator (noise and holes)
    camera_matrix : (3, 3), default :func:`default_camera_matrix`
    image_size : (width, height) pixels
    depth_noise_mm : float, standard deviation of the noise along the ray
    n_holes : int, random holes (3-10 px radius) in the face area
    max_incidence_deg : float, points seen more obliquely are dropped

    Returns
    -------
    SyntheticScan
    """
    rng = np.random.default_rng(rng)
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    k = default_camera_matrix() if camera_matrix is None else np.asarray(camera_matrix, dtype=np.float64)
    w, h = image_size
    depth = np.full((h, w), np.inf)
    tri = np.full((h, w), -1, dtype=np.int64)
    bary = np.zeros((h, w, 3))
    _raycast(v, f, k[0, 0], k[1, 1], k[0, 2], k[1, 2], w, h, depth, tri, bary)
    hit = tri >= 0
    uu, vv = np.meshgrid(np.arange(w), np.arange(h))
    ray = np.stack([(uu - k[0, 2]) / k[0, 0], (vv - k[1, 2]) / k[1, 1], np.ones_like(uu, dtype=np.float64)], axis=2)
    tri_safe = np.where(hit, tri, 0)
    fa = f[tri_safe]
    n = np.cross(v[fa[..., 1]] - v[fa[..., 0]], v[fa[..., 2]] - v[fa[..., 0]])
    n /= np.maximum(np.linalg.norm(n, axis=2, keepdims=True), 1e-12)
    ray_unit = ray / np.linalg.norm(ray, axis=2, keepdims=True)
    cos_inc = -np.einsum("hwk,hwk->hw", n, ray_unit)
    valid = hit & (cos_inc > np.cos(np.deg2rad(max_incidence_deg)))
    noise = rng.normal(0.0, depth_noise_mm, size=(h, w)) if depth_noise_mm > 0 else np.zeros((h, w))
    xyz = ray * np.where(valid, depth + noise, np.nan)[..., None]
    if n_holes > 0 and valid.any():
        rows, cols = np.nonzero(valid)
        for _ in range(int(n_holes)):
            j = rng.integers(len(rows))
            radius = rng.uniform(3.0, 10.0)
            hole = (uu - cols[j]) ** 2 + (vv - rows[j]) ** 2 < radius ** 2
            xyz[hole] = np.nan
            valid &= ~hole
    alb = np.full(len(v), 0.6) if albedo is None else np.asarray(albedo, dtype=np.float64)
    a = np.einsum("hwk,hwk->hw", alb[fa], bary)
    texture = np.where(hit, a * np.clip(cos_inc, 0.0, 1.0), np.nan)
    return SyntheticScan(xyz=xyz.astype(np.float32), texture=texture.astype(np.float32),
                         triangle=np.where(valid, tri, -1).astype(np.int32))


def _euler(yaw, pitch, roll) -> np.ndarray:
    cy, sy = np.cos(yaw), np.sin(yaw)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cr, sr = np.cos(roll), np.sin(roll)
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rx = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    rz = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]])
    return ry @ rx @ rz


def _smooth_path(n_frames: int, rng, amplitude: float, dims: int, period: int | None = None) -> np.ndarray:
    """(n_frames, dims) smooth random path, each component within [-amplitude, amplitude], 0 at frame 0.

    Each component is a sum of two sinusoids of random phase: of random periods (60 to 160 frames), or,
    when ``period`` is given, of ``period`` and ``period / 2`` frames, so the path repeats every ``period``.
    """
    t = np.arange(n_frames, dtype=np.float64)
    out = np.zeros((n_frames, dims))
    for d in range(dims):
        for k in range(2):
            p = rng.uniform(60.0, 160.0) if period is None else period / (k + 1)
            phase = rng.uniform(0, 2 * np.pi)
            out[:, d] += np.sin(2 * np.pi * t / p + phase) - np.sin(phase)
        peak = np.abs(out[:, d]).max()
        if peak > 0:
            out[:, d] *= amplitude * rng.uniform(0.6, 1.0) / max(peak, 1.0)
    return out


def _expression_weights(kind: str, n_frames: int, period: int) -> list[dict[str, float]]:
    if kind not in EXPRESSION_KINDS:
        raise ValueError(f"kind: expected one of {EXPRESSION_KINDS}, got {kind!r}")
    t = np.arange(n_frames, dtype=np.float64)
    ramp = 0.5 * (1.0 - np.cos(2 * np.pi * t / period))
    # the second ramp starts a quarter period later, from zero (a face doesn't jump)
    ramp2 = 0.5 * (1.0 - np.cos(2 * np.pi * (t - period / 4) / period)) * (t > period / 4)
    out = []
    for k in range(n_frames):
        if kind == "neutral":
            out.append({})
        elif kind == "mixed":
            out.append({"smile": float(ramp[k]), "brows_up": float(ramp2[k]), "jaw_open": float(0.6 * ramp2[k])})
        else:
            out.append({kind: float(ramp[k])})
    return out


@dataclass(frozen=True, eq=False)
class SyntheticSequence:
    """A subject performing an expression sequence under head motion, with ground truth.

    Attributes
    ----------
    face : FaceMesh, the neutral subject (head frame)
    kind : str, one of :data:`EXPRESSION_KINDS`
    weights : tuple of dict, expression weights per frame
    rotations : (T, 3, 3), translations : (T, 3) mm
        Head pose per frame: ``X_cam = R (X_head - head_center) + head_center + t``
    marker_names : tuple of str
    marker_points : SurfacePoints, the markers on the subject's mesh
    seed : int, base seed of the scans' noise
    albedo : (V,) float64 in [0, 1] or None, the skin's albedo on the
        subject's vertices (``face.albedo`` with fine skin texture, see
        :func:`skin_albedo`; None: ``face.albedo``)
    """

    face: FaceMesh
    kind: str
    weights: tuple
    rotations: np.ndarray
    translations: np.ndarray
    marker_names: tuple
    marker_points: SurfacePoints
    seed: int
    albedo: np.ndarray | None = None
    _cache: dict = field(default_factory=dict, repr=False)

    @property
    def skin_albedo(self) -> np.ndarray:
        """(V,) float64 in [0, 1], the albedo the scans see."""
        return self.face.albedo if self.albedo is None else self.albedo

    @property
    def n_frames(self) -> int:
        return len(self.weights)

    def __len__(self) -> int:
        return self.n_frames

    def vertices(self, t: int) -> np.ndarray:
        """(V, 3) float64, mm, camera frame: the subject at frame ``t``."""
        if not 0 <= t < self.n_frames:
            raise IndexError(f"t: expected a frame in [0, {self.n_frames - 1}], got {t}")
        v = self.face.vertices
        if self.weights[t]:
            v = v + expression_displacement(self.face, self.weights[t])
        c = self.face.head_center
        return (v - c) @ self.rotations[t].T + c + self.translations[t]

    @cached_property
    def markers(self) -> np.ndarray:
        """(T, M, 3) float64, mm, camera frame: the true marker trajectories."""
        return np.stack([self.marker_points.positions(self.vertices(t), self.face.faces)
                         for t in range(self.n_frames)])

    def landmarks(self, t: int = 0, numbers=None, noise_mm: float = 0.0, rng=None) -> dict[int, list[float]]:
        """True iBUG-68 landmarks at frame ``t`` (camera frame, mm), optionally with Gaussian noise."""
        rng = np.random.default_rng(rng)
        pts = self.face.landmark_array(self.vertices(t))
        numbers = tuple(range(18, 69)) if numbers is None else tuple(numbers)
        out = {}
        for n in numbers:
            p = pts[self.face.landmark_ids.index(n)]
            if noise_mm > 0:
                p = p + rng.normal(0.0, noise_mm, 3)
            out[int(n)] = [float(c) for c in p]
        return out

    def scan(self, t: int, depth_noise_mm: float = 0.2, n_holes: int = 2) -> SyntheticScan:
        """Direct-sampled scan of frame ``t`` (seeded by the sequence seed and ``t``)."""
        return sample_scan(self.vertices(t), self.face.faces, self.skin_albedo, rng=(self.seed, t),
                           depth_noise_mm=depth_noise_mm, n_holes=n_holes)

    def fringe_scan(self, t: int, calibration=None, spec=None) -> SyntheticScan:
        """Scan of frame ``t`` by the full simulated rig: render the fringes, decode them.

        The subject's mesh at frame ``t`` (camera frame, with its skin albedo)
        is a static :class:`rig.sim.scenes.MeshScene`; :class:`rig.sim.devices.SimulatedRig`
        captures one phase-shift set of it (projector, camera, lens distortion,
        shadows, sensor noise seeded by the sequence seed and ``t``) and
        :class:`rig.decode.Decoder` decodes it.

        Parameters
        ----------
        t : int, frame
        calibration : rig.calibration.Calibration, optional (the simulated rig's default)
        spec : rig.patterns.PatternSpec, optional (the default pattern set)

        Returns
        -------
        SyntheticScan
            ``xyz`` (H, W, 3) float32 mm, camera frame, NaN where the decoder
            gave no point (all NaN when the decode failed, e.g. the projector's
            marker wasn't found: ``decoded`` False, the tracker then flags the
            frame); ``texture`` (H, W) float32, the decoded texture scaled to
            [0, 1] (NaN where invalid); ``triangle`` all -1 (the decoder doesn't
            know it); ``message`` the decoder's warnings.
        """
        from rig.decode import Decoder  # the decoder and the renderer: heavy, and direct scans don't need them
        from rig.sim.devices import SimulatedRig

        spec = PatternSpec() if spec is None else spec
        mesh = Mesh(vertices=self.vertices(t), faces=self.face.faces, albedo=self.skin_albedo)
        rig = SimulatedRig(MeshScene(mesh), calibration=calibration, rng=(self.seed, t, 7))
        captured = rig.capture_set(spec=spec)
        key = ("decoder", id(rig.calibration) if calibration is not None else None, spec.model_dump_json())
        decoder = self._cache.get(key)
        if decoder is None:
            decoder = self._cache[key] = Decoder(rig.calibration, spec)
        scan = decoder.decode(captured.images)
        xyz = np.where(scan.mask[..., None], scan.xyz, np.nan).astype(np.float32)
        tex = np.asarray(scan.texture, dtype=np.float32)
        peak = float(np.nanmax(np.where(scan.mask, tex, np.nan))) if scan.mask.any() else 1.0
        texture = np.where(scan.mask, tex / max(peak, 1e-6), np.nan).astype(np.float32)
        return SyntheticScan(xyz=xyz, texture=texture, triangle=np.full(scan.mask.shape, -1, dtype=np.int32),
                             decoded=bool(scan.status.ok), message="; ".join(scan.status.warnings))


def landmarks_on_scan(landmarks, xyz, max_distance_mm: float = 2.0) -> dict[int, list[float]]:
    """The landmarks the scan has points at (as a landmark detector on the scan would give them).

    A fringe scan has holes where the projector's light doesn't reach (the
    shadow of the nose, for a projector beside the camera): landmarks there
    have no scan point to sit on.

    Parameters
    ----------
    landmarks : mapping iBUG number -> [x, y, z] mm
    xyz : (H, W, 3) or (N, 3) float, mm, the scan, NaN where invalid
    max_distance_mm : float, mm, a landmark farther from every scan point is left out

    Returns
    -------
    dict iBUG number -> [x, y, z] mm
    """
    from scipy.spatial import cKDTree

    pts = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if len(pts) == 0 or not landmarks:
        return {}
    numbers = list(landmarks)
    d, _ = cKDTree(pts).query(np.array([landmarks[n] for n in numbers], dtype=np.float64))
    return {int(n): [float(c) for c in landmarks[n]] for n, dd in zip(numbers, d) if dd <= max_distance_mm}


def _marker_xy(face: FaceMesh) -> np.ndarray:
    lm = face.landmarks
    xy = {
        "mouth_corner_left": lm[55][:2],
        "mouth_corner_right": lm[49][:2],
        "upper_mouth": lm[52][:2],
        "lower_lip": lm[58][:2],
        "cheek_left": (lm[46][0], lm[46][1] + 24.0),
        "cheek_right": (lm[37][0], lm[37][1] + 24.0),
        "nose_tip": lm[31][:2],
        "chin": (lm[9][0], lm[9][1] - 10.0),
        "brow_left": lm[25][:2],
        "forehead": (0.0, lm[28][1] - 35.0),
        "nose_bridge": lm[28][:2],
    }
    return np.array([xy[n] for n in MARKER_NAMES], dtype=np.float64)


def skin_albedo(face: FaceMesh, contrast: float = 0.1, feature_mm: float = 1.2, rng=None) -> np.ndarray:
    """The face's albedo with fine skin texture (freckles, pores: band-limited noise).

    Real skin is not uniform: the synthetic face's albedo (brows, lips, eyes
    and a slow variation) gets a multiplicative random pattern, Gaussian
    noise on the mesh's vertex grid low-passed to ``feature_mm``, so the
    scans' texture has detail everywhere on the skin, as a real one has.

    Parameters
    ----------
    face : FaceMesh
    contrast : float, relative standard deviation of the pattern (0: none)
    feature_mm : float, mm, standard deviation of the low-pass (the grid is about 1 mm)
    rng : seed or numpy Generator

    Returns
    -------
    (V,) float64 in [0, 1]
    """
    from scipy.ndimage import gaussian_filter

    if contrast < 0 or feature_mm <= 0:
        raise ValueError(f"contrast, feature_mm: expected contrast >= 0 and feature_mm > 0, got {contrast}, "
                         f"{feature_mm}")
    rng = np.random.default_rng(rng)
    rows, cols = face.grid_shape
    noise = gaussian_filter(rng.normal(size=(rows, cols)), sigma=feature_mm, mode="wrap")
    noise /= max(float(noise.std()), 1e-12)
    return np.clip(face.albedo * (1.0 + contrast * noise.reshape(-1)), 0.0, 1.0)


def make_sequence(kind: str = "smile", n_frames: int = 60, rng=0, identity: FaceIdentity | None = None,
                  resolution_mm: float = 1.0, head_motion: bool = True, max_rotation_deg: float = 10.0,
                  max_translation_mm: float = 20.0, period_frames: int = 60,
                  skin_texture: float = 0.1, head_period_frames: int | None = None) -> SyntheticSequence:
    """A synthetic subject performing an expression sequence.

    Parameters
    ----------
    kind : one of :data:`EXPRESSION_KINDS`; the expression goes from neutral
        to full and back every ``period_frames`` frames ("mixed": a smile with
        raised brows and a half-open jaw out of phase).
    n_frames : int
    rng : seed or Generator: the identity (when not given), the head path and
        the scans' noise
    identity : FaceIdentity, optional (random by default)
    resolution_mm : float, the subject mesh's resolution
    head_motion : bool
    max_rotation_deg, max_translation_mm : float, amplitude of the head motion
    period_frames : int
    skin_texture : float, contrast of the fine skin texture added to the
        face's albedo (:func:`skin_albedo`; 0: the face's own albedo only)
    head_period_frames : int, optional
        Make the head path repeat with this period (frames): with
        ``head_period_frames == period_frames`` every period has the same
        poses and expressions, so that marker errors of different periods
        compare like for like (drift). By default the path is aperiodic.

    Returns
    -------
    SyntheticSequence
    """
    if n_frames < 1:
        raise ValueError(f"n_frames: expected at least 1, got {n_frames}")
    if head_period_frames is not None and head_period_frames < 2:
        raise ValueError(f"head_period_frames: expected None or at least 2 frames, got {head_period_frames}")
    rng = np.random.default_rng(rng)
    idt = FaceIdentity.random(rng) if identity is None else identity
    face = face_mesh(idt, resolution_mm)
    weights = _expression_weights(kind, n_frames, period_frames)
    if head_motion:
        angles = np.deg2rad(_smooth_path(n_frames, rng, max_rotation_deg, 3, head_period_frames))
        shifts = _smooth_path(n_frames, rng, max_translation_mm, 3, head_period_frames)
    else:
        angles = np.zeros((n_frames, 3))
        shifts = np.zeros((n_frames, 3))
    rotations = np.stack([_euler(*a) for a in angles])
    place = np.array([0.0, 0.0, WORKING_DISTANCE_MM]) - _FACE_CENTRE
    translations = shifts + place
    # X_cam = R (X - c) + c + t: at frame 0 the face centre lands on the axis.
    markers = face.surface_points(_marker_xy(face))
    seed = int(rng.integers(2 ** 31))
    albedo = skin_albedo(face, skin_texture, rng=(seed, 1)) if skin_texture > 0 else None
    return SyntheticSequence(face=face, kind=kind, weights=tuple(weights), rotations=rotations,
                             translations=translations, marker_names=MARKER_NAMES, marker_points=markers,
                             seed=seed, albedo=albedo)
