"""A parametric human face as a triangle mesh, generated in code.

The face is built on a grid of rows (``y``) and columns (the angle ``theta``
around a vertical axis), like a bust turned on a lathe and then sculpted: each
row of the grid is an ellipse-like cross-section of the head (or neck) whose
front is pushed forwards or backwards by the facial features (forehead, brow
ridge, eye sockets with eyeballs and eyelids, a nose with steep sides, alae
and nostrils, cheeks, lips with a mouth line, chin, jaw and neck). The frontal
projection ``(x, y)`` of a vertex depends only on its grid position, so the
surface is a height field seen from the front, with steep parts (the nose's
sides and underside, the jaw line) where the camera sees it at grazing angles.

Head frame
----------
Millimetres, aligned with the camera frame when the head is frontal: ``x``
to the right in the image (the subject's left), ``y`` down, ``z`` away from
the camera, so the face looks towards ``-z``. **The origin is the nose tip**
(pronasale, iBUG landmark 31), which is the point of the face closest to a
frontal camera: every vertex has ``z >= 0``. :attr:`FaceMesh.head_center`
gives a point between the ears about which the head turns.

Surface points
--------------
Landmarks and skin markers are :class:`SurfacePoints`: a triangle index and
barycentric coordinates per point, so they move with any deformation of the
vertices (``points.positions(deformed_vertices)``).

Typical sizes with the default identity: about 148 mm across the cheeks,
205 mm from chin to hairline, the nose 21 mm in front of the upper lip; at
``resolution_mm=1`` about 75k vertices and 150k triangles.

Examples
--------
>>> face = face_mesh()
>>> tip = face.landmark_array()[31 - 1]          # landmark 31, the nose tip
>>> bool(abs(tip).max() < 1e-9)
True
>>> moved = face.vertices + expression_displacement(face, {"smile": 1.0})
>>> corner = face.landmark_points.positions(moved, face.faces)[55 - 1]
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import NamedTuple

import numpy as np
from scipy.interpolate import PchipInterpolator

from rig.sim.surface_points import SurfacePoints, closest_surface_points, surface_points_frontal

__all__ = [
    "FaceIdentity",
    "FaceMesh",
    "SurfacePoints",
    "EXPRESSIONS",
    "face_mesh",
    "expression_displacement",
    "surface_points_frontal",
    "closest_surface_points",
]

#: Names accepted by :func:`expression_displacement`.
EXPRESSIONS = ("smile", "brows_up", "jaw_open")


# --------------------------------------------------------------------------- identity


@dataclass(frozen=True)
class FaceIdentity:
    """Shape of one synthetic subject (mm unless said otherwise).

    Attributes
    ----------
    face_width : width across the cheekbones (bizygomatic), mm.
    face_length : hairline (trichion) to chin (menton), mm.
    nose_length : nasion (top of the nose, between the eyes) to subnasale, mm.
    nose_width : width across the alae (nostril wings), mm.
    nose_height : protrusion of the nose tip in front of the upper lip, mm.
    jaw_width : width across the jaw angles (bigonial), mm.
    eye_spacing : interpupillary distance, mm.
    lip_fullness : scale of the lips' thickness and protrusion (1 = average).
    brow_height : height of the brows above the pupils, mm.
    chin_protrusion : forward offset of the chin from average, mm.
    skin_albedo : diffuse reflectance of the skin, in (0, 1).
    """

    face_width: float = 148.0
    face_length: float = 205.0
    nose_length: float = 50.0
    nose_width: float = 34.0
    nose_height: float = 21.0
    jaw_width: float = 108.0
    eye_spacing: float = 63.0
    lip_fullness: float = 1.0
    brow_height: float = 22.0
    chin_protrusion: float = 0.0
    skin_albedo: float = 0.6

    #: (mean, standard deviation, low, high) of each parameter for :meth:`random`.
    _RANGES = {
        "face_width": (146.0, 6.0, 130.0, 162.0),
        "face_length": (205.0, 9.0, 185.0, 228.0),
        "nose_length": (50.0, 4.0, 42.0, 60.0),
        "nose_width": (34.0, 3.0, 28.0, 42.0),
        "nose_height": (20.0, 2.5, 15.0, 26.0),
        "jaw_width": (106.0, 7.0, 90.0, 124.0),
        "eye_spacing": (63.0, 3.0, 56.0, 70.0),
        "lip_fullness": (1.0, 0.15, 0.65, 1.4),
        "brow_height": (22.0, 2.5, 16.0, 28.0),
        "chin_protrusion": (0.0, 3.0, -7.0, 7.0),
        "skin_albedo": (0.6, 0.04, 0.5, 0.7),
    }

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"{f.name}: expected a finite number, got {value!r}")
            _, _, lo, hi = self._RANGES[f.name]
            if not lo <= value <= hi:
                raise ValueError(f"{f.name}: expected a value in [{lo}, {hi}], got {value}")

    @classmethod
    def random(cls, rng=None) -> "FaceIdentity":
        """A random plausible subject: each parameter normal around the average, clipped to its range.

        Parameters
        ----------
        rng : seed or numpy Generator, passed to ``np.random.default_rng``.
        """
        rng = np.random.default_rng(rng)
        values = {}
        for name, (mean, sd, lo, hi) in cls._RANGES.items():
            values[name] = float(np.clip(rng.normal(mean, sd), lo, hi))
        return cls(**values)


# --------------------------------------------------------------------------- the mesh


@dataclass(frozen=True)
class FaceMesh:
    """A face mesh in the head frame (see the module docstring).

    Attributes
    ----------
    vertices : (V, 3) float64, mm, head frame (origin at the nose tip, face towards -z).
    faces : (F, 3) int32, triangles ordered so their normals
        ``cross(v1 - v0, v2 - v0)`` point out of the skin (towards the viewer).
    albedo : (V,) float64 in [0, 1], diffuse reflectance.
    landmarks : dict int -> (3,) float64, the iBUG-68 landmarks (1-based) on the surface, mm.
    landmark_ids : tuple of int, the landmark numbers in the order of ``landmark_points``.
    landmark_points : SurfacePoints, the same landmarks as (triangle, barycentric).
    identity : FaceIdentity it was made from.
    grid_shape : (rows, columns) of the vertex grid (vertex ``i * columns + j``).
    head_center : (3,) float64, mm, a point between the ears about which the head turns.
    regions : dict str -> (V,) float64 in [0, 1], soft masks of anatomical regions
        ("brows", "eyes", "nose", "lips", "mouth", "cheeks", "chin", "jaw", "forehead", "neck").
    """

    vertices: np.ndarray
    faces: np.ndarray
    albedo: np.ndarray
    landmarks: dict
    landmark_ids: tuple
    landmark_points: SurfacePoints
    identity: FaceIdentity
    grid_shape: tuple
    head_center: np.ndarray
    regions: dict
    _layout: "_Layout"

    def surface_points(self, xy: np.ndarray) -> SurfacePoints:
        """Surface points seen frontally at head-frame positions ``xy`` ((K, 2), mm)."""
        return surface_points_frontal(self.vertices, self.faces, xy)

    def landmark_array(self, vertices: np.ndarray | None = None) -> np.ndarray:
        """(68, 3) float64: landmarks 1..68 in order, on ``vertices`` (default: this mesh's)."""
        v = self.vertices if vertices is None else vertices
        return self.landmark_points.positions(v, self.faces)


@dataclass(frozen=True)
class _Layout:
    """Anatomical reference positions of one identity, head frame before the final shift (mm)."""

    y_hair: float
    y_brow: float
    y_glabella: float
    y_nasion: float
    y_eye: float
    y_alar: float
    y_subnasale: float
    y_ls: float
    y_stomion: float
    y_li: float
    y_sulcus: float
    y_pogonion: float
    y_chin: float
    y_gonion: float
    y_bottom: float
    x_eye: float
    eye_half_width: float
    x_alar: float
    x_mouth: float
    x_gonion: float
    x_cheek: float
    z_face: float


def _layout(idt: FaceIdentity) -> _Layout:
    y_sn = 0.24 * idt.nose_length
    y_nasion = y_sn - idt.nose_length
    y_eye = y_nasion + 8.0
    y_brow = y_eye - idt.brow_height
    y_chin = y_sn + 0.35 * idt.face_length
    y_stomion = y_sn + 0.31 * (y_chin - y_sn)
    lip = idt.lip_fullness
    y_li = y_stomion + 9.0 * lip
    return _Layout(
        y_hair=y_chin - idt.face_length,
        y_brow=y_brow,
        y_glabella=y_brow + 4.0,
        y_nasion=y_nasion,
        y_eye=y_eye,
        y_alar=y_sn - 5.0,
        y_subnasale=y_sn,
        y_ls=y_stomion - 7.0 * lip,
        y_stomion=y_stomion,
        y_li=y_li,
        y_sulcus=0.5 * (y_li + y_chin) - 2.0,
        y_pogonion=y_chin - 11.0,
        y_chin=y_chin,
        y_gonion=y_stomion + 0.45 * (y_chin - y_stomion),
        y_bottom=y_chin + 55.0,
        x_eye=idt.eye_spacing / 2,
        eye_half_width=14.5 * idt.eye_spacing / 63.0,
        x_alar=idt.nose_width / 2,
        x_mouth=0.74 * idt.nose_width,
        x_gonion=idt.jaw_width / 2,
        x_cheek=0.31 * idt.face_width,
        z_face=idt.nose_height + 2.0,
    )


def _smoothstep(e0, e1, x):
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _bump(x, y, cx, cy, rx, ry):
    """C2 compact bump: (1 - r^2)^3 inside the ellipse, 0 outside; 1 at the centre."""
    r2 = ((x - cx) / rx) ** 2 + ((y - cy) / ry) ** 2
    return np.where(r2 < 1.0, (1.0 - np.minimum(r2, 1.0)) ** 3, 0.0)


def _cap(x, y, cx, cy, rx, ry, sharp=0.5):
    """Rounded cap with steep sides: (1 - r^2)^sharp inside the ellipse."""
    r2 = ((x - cx) / rx) ** 2 + ((y - cy) / ry) ** 2
    return np.where(r2 < 1.0, (1.0 - np.minimum(r2, 1.0)) ** sharp, 0.0)


def _smax(a, b, k):
    """Polynomial smooth maximum of a and b with blend width k."""
    h = np.clip(0.5 + 0.5 * (a - b) / k, 0.0, 1.0)
    return b + (a - b) * h + k * h * (1.0 - h)


def _smin(a, b, k):
    return -_smax(-a, -b, k)


def _eye_fissure(x, y, lay: _Layout):
    """Signed distance-like value (mm, > 0 inside the palpebral fissure) and the normalized column s."""
    ax = np.abs(x)
    s = (ax - lay.x_eye) / lay.eye_half_width  # -1 at the inner corner, +1 at the outer corner
    centre_line = lay.y_eye + 0.5 - 1.5 * s  # outer corner a little higher
    shape = np.clip(1.0 - s * s, 0.0, None) ** 0.75
    upper = centre_line - 5.5 * shape - 0.3
    lower = centre_line + 4.0 * shape + 0.3
    d = np.minimum(y - upper, lower - y)
    d = np.where(np.abs(s) <= 1.0, d, -np.abs(np.abs(s) - 1.0) * lay.eye_half_width - 0.5)
    return d, s


class _LipOutline(NamedTuple):
    """The vermilion's outline at each point: ``s_m`` = |x| / mouth half-width (clipped to 1.5), the lips'
    taper ``1 - s_m^2`` (0 beyond the corners), and the upper border ``y_top`` and lower border ``y_bot``
    (mm) at the point's column."""

    s_m: np.ndarray
    taper: np.ndarray
    y_top: np.ndarray
    y_bot: np.ndarray


class _Eyes(NamedTuple):
    """The eyes at each point: the palpebral fissure's value ``d`` and column ``s`` (:func:`_eye_fissure`),
    the squared distance ``rr2`` (mm^2) to the nearer pupil's axis, and ``in_orbit``, inside an eye's orbit."""

    d: np.ndarray
    s: np.ndarray
    rr2: np.ndarray
    in_orbit: np.ndarray


def _shape(x, y, cos_theta, idt: FaceIdentity, lay: _Layout):
    """Depth z (mm, before shifting the nose tip to the origin), albedo and region masks at (x, y).

    ``cos_theta`` is the cosine of the grid angle round the vertical axis: negative
    past the sides of the head, where the surface turns towards the back.
    """
    ax = np.abs(x)
    z, below_jaw = _head_and_neck(x, y, ax, cos_theta, idt, lay)
    lips = _lip_outline(ax, lay)
    h = np.zeros_like(x)  # feature height, towards the camera (mm)
    h += _forehead_relief(x, ax, y, lay)
    h += _cheek_relief(ax, y, idt, lay)
    h += _socket_relief(ax, y, lay)
    h += 5.0 * _bump(x, y, 0.0, lay.y_stomion - 3.0, lay.x_mouth + 14.0, 30.0)  # the muzzle of the jaws
    h += _mouth_relief(x, ax, y, idt, lay, lips)
    nose, nostril = _nose_relief(ax, y, lay)
    h = _smax(h, h + nose, 1.5)
    h = h * _smoothstep(-0.05, 0.25, cos_theta)  # the features stay on the front of the head
    z, eyes = _eyes(x, y, ax, z - h, lay)
    brow = _brow_mask(ax, y, lay)
    vermilion = (_smoothstep(lips.y_top - 0.8, lips.y_top + 0.4, y)
                 * (1.0 - _smoothstep(lips.y_bot - 0.4, lips.y_bot + 0.8, y)) * _smoothstep(-1.0, -0.85, -lips.s_m))
    alb = _skin_albedo(x, ax, y, idt, lay, brow, vermilion, lips, nostril)
    alb = np.clip(_eye_albedo(alb, eyes), 0.0, 1.0)
    regions = {
        "forehead": (1.0 - _smoothstep(lay.y_brow - 12, lay.y_brow - 2, y)) * (1.0 - below_jaw),
        "brows": np.maximum(brow, _bump(ax, y, lay.x_eye, lay.y_brow, 24.0, 8.0)),
        "eyes": _bump(ax, y, lay.x_eye, lay.y_eye, 20.0, 11.0),
        "nose": np.clip(nose / max(lay.z_face, 1.0) * 3.0, 0.0, 1.0),
        "lips": np.maximum(vermilion, 0.0),
        "mouth": _bump(x, y, 0.0, lay.y_stomion, lay.x_mouth + 10.0, 18.0),
        "cheeks": _bump(ax, y, lay.x_cheek, lay.y_eye + 28.0, 30.0, 30.0),
        "chin": _bump(x, y, 0.0, lay.y_pogonion, 25.0, 16.0),
        "jaw": _bump(ax, y, lay.x_gonion - 5, lay.y_gonion + 5, 25.0, 30.0) * (1.0 - below_jaw),
        "neck": below_jaw,
    }
    return z, alb, regions


def _head_and_neck(x, y, ax, cos_theta, idt: FaceIdentity, lay: _Layout):
    """Depth z (mm) of the head's envelope, an ellipse per row with its front at ``z_front(y)``, turning under
    the jaw line into a cylinder for the neck; and ``below_jaw``, 0 on the face to 1 on the neck."""
    front = np.where(cos_theta >= 0, 1.0, -1.0)
    zf_knots_y = [lay.y_hair - 30, lay.y_hair, lay.y_glabella, lay.y_nasion, lay.y_subnasale, lay.y_stomion,
                  lay.y_chin, lay.y_chin + 40]
    z0 = lay.z_face
    zf_knots_z = [z0 + 33, z0 + 16, z0 + 1.0, z0 + 2.0, z0 - 1.0, z0 - 0.5, z0 + 4.0 - idt.chin_protrusion,
                  z0 + 10.0]
    z_front = PchipInterpolator(zf_knots_y, zf_knots_z)(y)
    half_depth = 86.0
    a_face = _face_half_width(y, idt, lay)
    sx = np.clip(x / a_face, -1.0, 1.0)
    z_head = z_front + half_depth * (1.0 - front * np.sqrt(1.0 - sx * sx))
    # neck: a cylinder below the jaw line
    a_neck = 0.5 * idt.jaw_width * 0.98
    z_neck_front = z0 + 50.0
    nx = np.clip(x / a_neck, -1.0, 1.0)
    z_neck = z_neck_front + 48.0 * (1.0 - front * np.sqrt(1.0 - nx * nx))
    y_jaw = _jaw_line(ax, lay)
    below_jaw = _smoothstep(-1.0, 5.0, y - y_jaw)
    # chin and jaw have a little thickness: the surface turns under the jaw steeply
    z = z_head + below_jaw * (z_neck - z_head)
    return np.where(below_jaw >= 1.0, z_neck, z), below_jaw


def _forehead_relief(x, ax, y, lay: _Layout):
    """Height (mm, towards the camera) of the brow ridge, the glabella and the frontal bossing."""
    brow_ridge = 4.5 * _bump(ax, y, lay.x_eye - 2.0, lay.y_brow + 2.0, 26.0, 10.0)
    glabella = 2.0 * _bump(x, y, 0.0, lay.y_glabella, 16.0, 10.0)
    frontal_bossing = 2.0 * _bump(ax, y, 0.55 * lay.x_eye, lay.y_hair + 0.45 * (lay.y_brow - lay.y_hair), 35.0, 30.0)
    return brow_ridge + glabella + frontal_bossing


def _cheek_relief(ax, y, idt: FaceIdentity, lay: _Layout):
    """Height (mm) of the cheeks and temples, and the nasolabial fold: a crease from beside the ala to
    beside the mouth corner, the cheek standing out lateral of it."""
    cheek = 6.0 * _bump(ax, y, lay.x_cheek + 2.0, lay.y_eye + 26.0, 30.0, 26.0)
    cheek_low = 3.0 * _bump(ax, y, lay.x_mouth + 12.0, lay.y_stomion - 4.0, 22.0, 20.0)
    temple = -3.0 * _bump(ax, y, 0.47 * idt.face_width, lay.y_brow + 6, 14.0, 22.0)
    fx0, fy0 = lay.x_alar + 3.0, lay.y_alar + 1.0
    fx1, fy1 = lay.x_mouth + 5.0, lay.y_stomion + 6.0
    ex, ey = fx1 - fx0, fy1 - fy0
    seg = np.clip(((ax - fx0) * ex + (y - fy0) * ey) / (ex * ex + ey * ey), 0.0, 1.0)
    dist = np.hypot(ax - (fx0 + seg * ex), y - (fy0 + seg * ey))
    side = np.sign((ax - fx0) * ey - (y - fy0) * ex)  # > 0 lateral of the fold
    fold = np.exp(-0.5 * (dist / 2.5) ** 2) * np.sin(np.pi * seg) ** 0.5
    return cheek + cheek_low + temple - 1.2 * fold + 1.2 * fold * (side > 0) * _smoothstep(0, 4, dist)


def _socket_relief(ax, y, lay: _Layout):
    """Height (mm, negative) of the eye sockets, deeper beside the nose."""
    socket = -6.5 * _bump(ax, y, lay.x_eye, lay.y_eye + 0.5, 22.0, 16.0)
    socket += -2.0 * _bump(ax, y, lay.x_eye - 11.0, lay.y_eye, 8.0, 9.0)
    return socket


def _lip_outline(ax, lay: _Layout) -> _LipOutline:
    """The vermilion's borders: cupid's bow above the upper lip, the lower lip's curve below."""
    s_m = np.clip(ax / lay.x_mouth, 0.0, 1.5)
    lip_taper = np.clip(1.0 - s_m**2, 0.0, None)
    bow = 1.2 * np.exp(-0.5 * ((ax - 5.0) / 3.0) ** 2) - 0.8 * np.exp(-0.5 * (ax / 2.0) ** 2)
    y_top = lay.y_stomion - (lay.y_stomion - lay.y_ls) * lip_taper**0.5 - bow * lip_taper
    y_bot = lay.y_stomion + (lay.y_li - lay.y_stomion) * lip_taper**0.6
    return _LipOutline(s_m=s_m, taper=lip_taper, y_top=y_top, y_bot=y_bot)


def _mouth_relief(x, ax, y, idt: FaceIdentity, lay: _Layout, lips: _LipOutline):
    """Height (mm) of the lips (blended into the skin at the vermilion borders), the philtrum, the mouth
    line and its corner dimples, the labiomental sulcus and the chin."""
    lip = idt.lip_fullness
    y_top, y_bot, lip_taper = lips.y_top, lips.y_bot, lips.taper
    up_t = np.clip((y - y_top) / np.maximum(lay.y_stomion - y_top, 0.3), 0.0, 1.0)
    lo_t = np.clip((y - lay.y_stomion) / np.maximum(y_bot - lay.y_stomion, 0.3), 0.0, 1.0)
    in_upper = (y >= y_top - 1.0) & (y <= lay.y_stomion)
    in_lower = (y > lay.y_stomion) & (y <= y_bot + 1.0)
    upper_lip = 3.5 * lip * np.sin(np.pi * (0.15 + 0.85 * up_t)) ** 0.6 * lip_taper**0.4
    lower_lip = 4.0 * lip * np.sin(np.pi * (0.1 + 0.9 * lo_t)) ** 0.6 * lip_taper**0.4
    lips_h = np.where(in_upper, upper_lip, 0.0) + np.where(in_lower, lower_lip, 0.0)
    lips_h *= _smoothstep(y_top - 1.5, y_top + 0.5, y) * (1.0 - _smoothstep(y_bot - 0.5, y_bot + 1.5, y))
    philtrum = 1.0 * _bump(ax, y, 4.5, 0.5 * (lay.y_subnasale + lay.y_ls), 2.5, 8.0)
    philtrum -= 0.6 * _bump(x, y, 0.0, 0.5 * (lay.y_subnasale + lay.y_ls), 2.5, 7.0)
    mouth_line = -2.5 * np.exp(-0.5 * ((y - lay.y_stomion) / 0.7) ** 2) * np.clip(1.05 - lips.s_m**4, 0.0, 1.0)
    corner_dimple = -1.5 * _bump(ax, y, lay.x_mouth + 1.0, lay.y_stomion, 3.5, 3.5)
    sulcus = -3.0 * _bump(x, y, 0.0, lay.y_sulcus, 20.0, 5.0)
    chin = (6.0 + 0.5 * idt.chin_protrusion) * _bump(x, y, 0.0, lay.y_pogonion, 21.0, 14.0)
    return lips_h + philtrum + mouth_line + corner_dimple + sulcus + chin


def _nose_relief(ax, y, lay: _Layout):
    """Height (mm) of the nose over the face envelope, and the nostrils' depth profile (0..1).

    The body is a ridge from the nasion over the tip to the subnasale with steep sides, its midline height
    and half-width varying along y (pchip through anatomical knots); the alae (nostril wings) sit low on
    the sides of the tip, the nostrils are dents in the underside between the columella and the alae.
    """
    nh = lay.z_face  # height of the tip over the face envelope (the envelope front is at z_face)
    y_n, y_sn = lay.y_nasion, lay.y_subnasale
    k_y = [y_n - 8.0, y_n, y_n + 10.0, 0.35 * y_n, -4.0, 0.0, 3.0, 0.6 * y_sn + 1.0, y_sn, y_sn + 2.5]
    k_h = [0.0, 2.5, 5.0, 0.6 * nh, nh - 1.0, nh, nh - 1.3, 0.55 * nh, 0.18 * nh, 0.0]
    k_w = [7.0, 7.5, 9.0, 0.6 * lay.x_alar, 0.62 * lay.x_alar, 0.58 * lay.x_alar, 0.5 * lay.x_alar,
           0.4 * lay.x_alar, 0.3 * lay.x_alar, 0.3 * lay.x_alar]
    yc = np.clip(y, k_y[0], k_y[-1])
    ridge_h = PchipInterpolator(k_y, k_h)(yc) * ((y >= k_y[0]) & (y <= k_y[-1]))
    ridge_w = PchipInterpolator(k_y, k_w)(yc)
    body = ridge_h * np.clip(1.0 - (ax / ridge_w) ** 2, 0.0, None) ** 0.65
    ala_x = lay.x_alar - 6.0
    alae = 0.36 * nh * _cap(ax, y, ala_x, lay.y_alar + 1.5, 7.0, 5.5, sharp=0.6)
    nose = _smax(body, alae, 5.0)
    nostril = _cap(ax, y, 0.42 * lay.x_alar, y_sn - 3.0, 0.2 * lay.x_alar, 3.0, sharp=0.7)
    nostril *= _smoothstep(1.0, 4.0, y)
    return nose - 2.5 * nostril, nostril


def _eyes(x, y, ax, z_skin, lay: _Layout):
    """Depth z (mm) with the eyeballs and lids in the sockets of the skin ``z_skin``, and the eyes' layout.

    The eyeball under the lids is a mound (paraboloid, radius of curvature 13 mm) with the cornea bulging
    1.6 mm more over the iris, about 12 mm behind the nasion; the lids are 2 mm thick except in the open
    fissure.
    """
    d, s = _eye_fissure(x, y, lay)
    pupil_x = lay.x_eye
    z_cornea_apex = lay.z_face + 12.0
    cx = np.where(x < 0, -pupil_x, pupil_x)
    rr2 = (x - cx) ** 2 + (y - lay.y_eye) ** 2
    z_ball = z_cornea_apex + 1.6 + rr2 / (2 * 13.0)
    z_ball -= 1.6 * _cap(x, y, cx, lay.y_eye, 6.5, 6.5, sharp=0.5)
    lid = 2.0 * (1.0 - _smoothstep(-0.8, 0.6, d))
    z_eye = _smin(z_skin, z_ball - lid, 4.0)
    in_orbit = _bump(ax, y, lay.x_eye, lay.y_eye, 24.0, 16.0) > 0
    return np.where(in_orbit, z_eye, z_skin), _Eyes(d=d, s=s, rr2=rr2, in_orbit=in_orbit)


def _brow_mask(ax, y, lay: _Layout):
    """The brows (0..1): an arch over each eye, thicker at the inner end."""
    bs = (ax - (lay.x_eye - lay.eye_half_width - 2.0)) / (2 * lay.eye_half_width + 8.0)
    brow_y = lay.y_brow + 3.0 - 6.0 * np.sin(np.pi * np.clip(bs, 0, 1) * 0.9) * 0.6
    brow_thick = 4.5 - 2.5 * np.clip(bs, 0, 1)
    brow = (np.clip(1.0 - np.abs(y - brow_y) / brow_thick, 0.0, 1.0) ** 0.5) * (bs >= 0) * (bs <= 1)
    brow *= _smoothstep(0.0, 0.08, bs) * (1.0 - _smoothstep(0.9, 1.0, bs))
    return brow


def _skin_albedo(x, ax, y, idt: FaceIdentity, lay: _Layout, brow, vermilion, lips: _LipOutline, nostril):
    """The skin's albedo: a faint mottle, flushed cheeks, darker brows, lips, mouth line and nostrils."""
    alb = idt.skin_albedo * (1.0 + 0.03 * np.sin(0.21 * x + 0.5) * np.cos(0.17 * y) + 0.02 * np.sin(0.5 * y + 0.3 * x))
    cheek_flush = _bump(ax, y, lay.x_cheek, lay.y_eye + 30.0, 22.0, 18.0)
    alb *= 1.0 - 0.05 * cheek_flush
    alb = alb * (1.0 - 0.62 * brow)
    alb = alb * (1.0 - 0.3 * vermilion)
    mouth_dark = np.exp(-0.5 * ((y - lay.y_stomion) / 0.9) ** 2) * np.clip(1.0 - lips.s_m**4, 0.0, 1.0)
    alb = alb * (1.0 - 0.6 * mouth_dark)
    return alb * (1.0 - 0.75 * _smoothstep(0.1, 0.5, nostril) * _smoothstep(0.0, 3.0, y))


def _eye_albedo(alb, eyes: _Eyes):
    """``alb`` with the eyes in the orbits: sclera, iris, pupil, and lashes on the lid margins."""
    inside = _smoothstep(-0.3, 0.3, eyes.d)
    r_iris = np.sqrt(eyes.rr2)
    eye_alb = np.where(r_iris < 5.8, np.where(r_iris < 2.0, 0.04, 0.22), 0.72)
    alb = np.where(eyes.in_orbit, alb * (1.0 - inside) + eye_alb * inside, alb)
    lashes = np.exp(-0.5 * (eyes.d / 0.6) ** 2) * np.clip(1.0 - eyes.s * eyes.s, 0.0, 1.0) ** 0.3
    return np.where(eyes.in_orbit, alb * (1.0 - 0.6 * lashes), alb)


def _jaw_line(ax, lay: _Layout):
    """y (mm) of the jaw line seen from the front at |x| = ax: from the chin (menton) to the jaw
    angles (gonion) and on up the ramus; the face turns under into the neck just below it."""
    t = np.clip(np.asarray(ax, dtype=np.float64) / lay.x_gonion, 0.0, None)
    return lay.y_chin - (lay.y_chin - lay.y_gonion) * t**2.2


def _face_half_width(y, idt: FaceIdentity, lay: _Layout):
    """Half-width (mm) of the head envelope at each row, from forehead to jaw and neck."""
    w = idt.face_width / 2
    knots_y = [lay.y_hair - 40, lay.y_hair, lay.y_brow, lay.y_eye + 18, lay.y_stomion, lay.y_gonion,
               lay.y_chin, lay.y_bottom + 10]
    knots_a = [0.86 * w, 0.9 * w, 0.95 * w, w, 0.88 * w, lay.x_gonion + 4.0, 0.5 * idt.jaw_width * 0.98,
               0.5 * idt.jaw_width * 0.98]
    return PchipInterpolator(knots_y, knots_a)(y)


def _envelope_half_width(y, idt, lay):
    return np.maximum(_face_half_width(y, idt, lay), 0.5 * idt.jaw_width * 0.98)


# --------------------------------------------------------------------------- landmarks (frontal xy)


def _landmark_xy(idt: FaceIdentity, lay: _Layout) -> dict[int, tuple[float, float]]:
    """Frontal (x, y) of the iBUG-68 landmarks, head frame before the final shift (mm).

    iBUG point 1 is at the image left (negative x); left/right pairs mirror.
    """
    pts: dict[int, tuple[float, float]] = {}
    # jaw 1..17: from the image left, down the side of the face from beside the eye to the jaw
    # angle (gonion, 4 and 14), then along the jaw line just above its edge to the chin (9)
    for k in range(17):
        j, side = min(k, 16 - k), (-1.0 if k < 8 else 1.0)
        if j <= 3:
            y = _lerp(lay.y_eye + 6.0, lay.y_gonion - 4.0, j / 3.0)
            x = float(_face_half_width(np.array([y]), idt, lay)[0]) - 4.0
        else:
            x = (lay.x_gonion - 2.0) * (1.0 - (j - 3) / 5.0) ** 0.8
            y = _jaw_line(x, lay) - 1.0
        pts[k + 1] = (float(side * x) if k != 8 else 0.0, float(y))
    # brows 18..22 (image left: the subject's right brow), 23..27 mirror
    for k in range(5):
        bs = 0.05 + 0.9 * (1.0 - k / 4.0)  # 18 is the outer end
        ax = (lay.x_eye - lay.eye_half_width - 2.0) + bs * (2 * lay.eye_half_width + 8.0)
        y = lay.y_brow + 3.0 - 6.0 * np.sin(np.pi * bs * 0.9) * 0.6 - 0.5
        pts[18 + k] = (-float(ax), float(y))
        pts[27 - k] = (float(ax), float(y))
    # nose bridge 28..31: nasion to tip
    for k in range(4):
        pts[28 + k] = (0.0, float(lay.y_nasion + 3.0 + (0.0 - lay.y_nasion - 3.0) * k / 3.0))
    # nostrils base 32..36
    for k, xr in enumerate((-0.62, -0.33, 0.0, 0.33, 0.62)):
        y = lay.y_subnasale - 2.5 + 1.8 * abs(xr)
        if xr == 0.0:
            y = lay.y_subnasale
        pts[32 + k] = (float(xr * lay.x_alar), float(y))
    # eyes 37..42 (image-left eye), 43..48 (image-right eye); 37 outer corner, 40 inner corner
    def eye_point(s, upper):
        shape = max(1.0 - s * s, 0.0) ** 0.75
        centre = lay.y_eye + 0.5 - 1.5 * s
        return centre - 5.5 * shape if upper else centre + 4.0 * shape

    def eye(sign, order):
        out = []
        for s, upper in order:
            ax = lay.x_eye + s * lay.eye_half_width
            out.append((sign * float(ax), float(eye_point(s, upper))))
        return out

    left = eye(-1, [(0.97, True), (0.35, True), (-0.35, True), (-0.97, True), (-0.35, False), (0.35, False)])
    right = eye(1, [(-0.97, True), (-0.35, True), (0.35, True), (0.97, True), (0.35, False), (-0.35, False)])
    for k in range(6):
        pts[37 + k] = left[k]
        pts[43 + k] = right[k]
    # lips: outer 49..60, inner 61..68
    lip = idt.lip_fullness
    xm = lay.x_mouth
    up, lo = lay.y_stomion - lay.y_ls, lay.y_li - lay.y_stomion
    ys = lay.y_stomion
    outer = [(-xm, ys), (-0.6 * xm, ys - 0.75 * up), (-0.2 * xm, ys - 1.05 * up), (0.0, ys - 0.9 * up),
             (0.2 * xm, ys - 1.05 * up), (0.6 * xm, ys - 0.75 * up), (xm, ys),
             (0.6 * xm, ys + 0.8 * lo), (0.2 * xm, ys + 0.98 * lo), (0.0, ys + lo), (-0.2 * xm, ys + 0.98 * lo),
             (-0.6 * xm, ys + 0.8 * lo)]
    for k, p in enumerate(outer):
        pts[49 + k] = (float(p[0]), float(p[1]))
    d = 0.5 * lip
    inner = [(-0.85 * xm, ys), (-0.35 * xm, ys - d), (0.0, ys - d), (0.35 * xm, ys - d), (0.85 * xm, ys),
             (0.35 * xm, ys + d), (0.0, ys + d), (-0.35 * xm, ys + d)]
    for k, p in enumerate(inner):
        pts[61 + k] = (float(p[0]), float(p[1]))
    return pts


def _lerp(a, b, t):
    return a + (b - a) * t


# --------------------------------------------------------------------------- construction


def face_mesh(identity: FaceIdentity | None = None, resolution_mm: float = 1.0) -> FaceMesh:
    """Build the face mesh of a subject.

    Parameters
    ----------
    identity : FaceIdentity or None
        The subject's shape; ``None`` gives the average face.
    resolution_mm : float
        Approximate edge length of the grid, mm (0.3 to 10). 1 mm gives about
        150k triangles; the renderer's cost grows with the triangle count.

    Returns
    -------
    FaceMesh in the head frame (origin at the nose tip, face towards -z).
    """
    if identity is None:
        identity = FaceIdentity()
    if not isinstance(identity, FaceIdentity):
        raise TypeError(f"identity: expected a FaceIdentity or None, got {type(identity).__name__}")
    if not (isinstance(resolution_mm, (int, float)) and 0.3 <= resolution_mm <= 10.0):
        raise ValueError(f"resolution_mm: expected a number in [0.3, 10], got {resolution_mm!r}")
    idt, lay = identity, _layout(identity)

    # rows: y values containing y = 0 (the nose tip) exactly
    dy = float(resolution_mm)
    i0, i1 = math.floor(lay.y_hair / dy), math.ceil(lay.y_bottom / dy)
    ys = np.arange(i0, i1 + 1) * dy
    # columns: angle around the vertical axis, uniform, containing theta = 0
    theta_max = math.radians(96.0)
    a_max = 0.5 * idt.face_width
    arc = 2 * theta_max * (a_max + 86.0) / 2  # rough arc length of the widest section
    n_half = max(4, math.ceil(arc / 2 / dy))
    thetas = np.linspace(-theta_max, theta_max, 2 * n_half + 1)
    yy, tt = np.meshgrid(ys, thetas, indexing="ij")
    a_env = _envelope_half_width(yy, idt, lay)
    xx = a_env * np.sin(tt)
    z, alb, regions = _shape(xx, yy, np.cos(tt), idt, lay)
    n_rows, n_cols = yy.shape

    vertices = np.stack([xx, yy, z], axis=-1).reshape(-1, 3)
    # shift so that the nose tip (grid point x = 0, y = 0) is at the origin
    tip_index = int(np.argmin(np.abs(ys))) * n_cols + n_half
    vertices[:, 2] -= vertices[tip_index, 2]
    albedo = alb.reshape(-1)

    # triangles: two per grid cell, normals towards -z (the viewer)
    ii, jj = np.meshgrid(np.arange(n_rows - 1), np.arange(n_cols - 1), indexing="ij")
    a = (ii * n_cols + jj).ravel()
    b, c = a + 1, a + n_cols
    d = c + 1
    faces = np.concatenate([np.stack([a, c, b], 1), np.stack([b, c, d], 1)]).astype(np.int32)

    # landmarks on the surface
    lm_xy = _landmark_xy(idt, lay)
    ids = tuple(sorted(lm_xy))
    points = surface_points_frontal(vertices, faces, np.array([lm_xy[k] for k in ids]))
    pos = points.positions(vertices, faces)
    landmarks = {k: pos[n].copy() for n, k in enumerate(ids)}

    head_center = np.array([0.0, lay.y_eye + 30.0, 100.0])
    for arr in (vertices, faces, albedo, head_center):
        arr.setflags(write=False)
    regions = {k: np.ascontiguousarray(v.reshape(-1)) for k, v in regions.items()}
    for v in regions.values():
        v.setflags(write=False)
    return FaceMesh(vertices=vertices, faces=faces, albedo=albedo, landmarks=landmarks, landmark_ids=ids,
                    landmark_points=points, identity=idt, grid_shape=(n_rows, n_cols), head_center=head_center,
                    regions=regions, _layout=lay)


# --------------------------------------------------------------------------- expressions


def expression_displacement(face: FaceMesh, weights: dict[str, float]) -> np.ndarray:
    """Displacement of the face's vertices for an expression (mm, head frame).

    A smooth displacement field, sum of the named components, each scaled by
    its weight in [0, 1]:

    ``smile``
        the mouth corners move up ~6 mm, back ~6 mm and out ~5 mm (about
        10 mm in all at weight 1), the cheeks rise and bulge, the lips stretch
        and thin, the nasolabial folds deepen;
    ``brows_up``
        the brows rise ~8 mm, the forehead skin above them rises less towards
        the hairline, the upper lids open a little;
    ``jaw_open``
        everything below the mouth line turns about the jaw joints (in front
        of the ears) by 7 degrees, so the chin drops ~13 mm and moves back a
        little; the lips part and the mouth line sinks into the mouth.

    Parameters
    ----------
    face : FaceMesh
    weights : dict str -> float in [0, 1], keys from :data:`EXPRESSIONS`.

    Returns
    -------
    (V, 3) float64, mm: add to ``face.vertices``.
    """
    if not isinstance(face, FaceMesh):
        raise TypeError(f"face: expected a FaceMesh, got {type(face).__name__}")
    for name, w in weights.items():
        if name not in EXPRESSIONS:
            raise ValueError(f"weights: unknown expression {name!r}, expected some of {EXPRESSIONS}")
        if not (isinstance(w, (int, float)) and 0.0 <= w <= 1.0):
            raise ValueError(f"weights[{name!r}]: expected a number in [0, 1], got {w!r}")
    lay = face._layout
    v = face.vertices
    x, y, z = v[:, 0], v[:, 1], v[:, 2]
    ax = np.abs(x)
    sgn = np.where(x < 0, -1.0, 1.0)
    # landmark positions are in the shifted frame: layout y is unchanged by the z shift
    disp = np.zeros_like(v)

    w = float(weights.get("smile", 0.0))
    if w > 0:
        xm, ym = lay.x_mouth, lay.y_stomion
        corner = np.exp(-0.5 * (((ax - xm) / 14.0) ** 2 + ((y - ym) / 12.0) ** 2))
        cheek = np.exp(-0.5 * (((ax - lay.x_cheek) / 18.0) ** 2 + ((y - (lay.y_eye + 24.0)) / 14.0) ** 2))
        lips = np.exp(-0.5 * ((x / (xm * 0.9)) ** 2 + ((y - ym) / 8.0) ** 2))
        disp[:, 0] += w * (5.0 * corner * sgn * np.clip(ax / xm, 0, 1) + 1.0 * cheek * sgn)
        disp[:, 1] += w * (-6.0 * corner - 3.0 * cheek + 1.0 * lips * (y > ym))
        disp[:, 2] += w * (6.0 * corner * np.clip(ax / xm, 0.3, 1) - 3.0 * cheek + 1.0 * lips)

    w = float(weights.get("brows_up", 0.0))
    if w > 0:
        rise = (_smoothstep(lay.y_eye - 3.0, lay.y_brow, y)  # nothing at the lid fold, full at the brow
                * (1.0 - 0.6 * _smoothstep(lay.y_brow, lay.y_hair, y)))
        lateral = np.exp(-0.5 * (np.clip(ax - lay.x_eye, 0, None) / 30.0) ** 2)
        disp[:, 1] += -8.0 * w * rise * lateral
        disp[:, 2] += -0.8 * w * rise * lateral * _bump(ax, y, lay.x_eye, lay.y_brow, 30.0, 14.0)

    w = float(weights.get("jaw_open", 0.0))
    if w > 0:
        # the mandible turns about the jaw joints (in front of the ears) and glides forward a little
        angle = math.radians(10.0) * w
        pivot_y, pivot_z = lay.y_eye + 22.0, 85.0
        glide_y, glide_z = 2.0 * w, -7.0 * w
        # weight of the mandible's motion: a sharp step at the mouth line between the lips; lateral
        # to the mouth corners the cheek skin stretches over ~40 mm down to the jaw
        lateral = _smoothstep(lay.x_mouth - 2.0, lay.x_mouth + 25.0, ax)
        centre = lay.y_stomion + 12.0 * lateral
        half = 0.8 + 20.0 * lateral
        lower = _smoothstep(centre - half, centre + half, y)
        # the front of the neck stretches rather than turning with the jaw
        lower = lower * (1.0 - 0.7 * face.regions["neck"] * _smoothstep(lay.y_chin, lay.y_chin + 45.0, y))
        dyp, dzp = y - pivot_y, z - pivot_z
        c, s = math.cos(angle), math.sin(angle)
        # rotation in the y-z plane that takes the chin (below, in front of the pivot) down and back
        ry = c * dyp - s * dzp
        rz = s * dyp + c * dzp
        disp[:, 1] += lower * (ry - dyp + glide_y)
        disp[:, 2] += lower * (rz - dzp + glide_z)
        # the lips part: the mouth line sinks into the opening mouth
        gap = np.exp(-0.5 * ((y - lay.y_stomion) / 1.0) ** 2) * np.clip(1.0 - (ax / lay.x_mouth) ** 4, 0, 1)
        disp[:, 2] += 15.0 * w * gap
    return disp
