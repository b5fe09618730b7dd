"""The fringe-free texture inside the marker's crosses.

The crosses project the fringes at ``contrast`` times the modulation (0.5 by
default), so the texture ``A + B`` (the full-white image for sinusoidal
fringes) is about a quarter darker on them: a dark cross, fixed in the
projector, that slides over the skin as the head moves and that a tracker's
texture term would take for a feature of the skin.

Once a pixel is triangulated its projector point ``(u, v)`` is known
(projecting its ``xyz``), and with it the share ``c`` of the pixel that lies on
a cross (1 inside, 0 outside, a ramp of ``edge_width`` projector pixels across
the cross's border). A pixel of reflectance ``L`` that sees ``D`` under the
ambient light alone sees ``A = D + L a`` and ``B = L b``, with ``a`` and ``b``
the average and modulation of the emitted pattern levels (with the projector's
gamma, at the pixel's phase), mixed by ``c`` between those of the fringes
outside (``a_0, b_0``) and inside the cross. Its texture is made what it would
have been without the cross: with ``texture = A + B g`` the convention outside
(``g`` 1, or the gamma's gain ``T(phi)``), that is ``D + L (a_0 + b_0 g)``, so
``A + B (a_0 - a) / b + (texture - A) b_0 / b``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numba
import numpy as np

from rig.calibration import Calibration
from rig.decode._kernels import project_distorted
from rig.decode.fringe import shift_pseudo_inverse
from rig.patterns import Orientation, PatternSpec

__all__ = ["CrossTexture", "cross_texture_model", "uncross_texture"]

_TWO_PI = 2 * math.pi


class CrossTexture(NamedTuple):
    """What the texture correction needs of the rig and the pattern (:func:`cross_texture_model`).

    Attributes
    ----------
    centers : (K, 2) float64, projector pixels (u, v) of the crosses' centres (K = 0: no marker).
    half_length, half_width : float, projector pixels, half the length and width of a bar.
    along : int, 0 when the fringes are vertical (the phase gives u), 1 when horizontal (v).
    pitch : float, projector pixels per fringe.
    rotation, translation : (3, 3), (3,) float64, camera frame -> projector frame (mm).
    matrix : (3, 3) float64, the projector's camera matrix; distortion (5,) float64, k1 k2 p1 p2 k3.
    rows : (K, 2) int64, the camera rows [first, last) each cross can fall on (at a depth inside the
        triangulation's range).
    levels : (2, 2, n_bins) float64, [outside | inside a cross][average a | modulation b] of the
        emitted pattern levels (full white 1), at the bin centres ``-pi + (i + 0.5) 2 pi / n_bins``
        of the wrapped phase.
    edge_width : float, projector pixels over which a camera pixel goes from off to on a cross.
    """

    centers: np.ndarray
    half_length: float
    half_width: float
    along: int
    pitch: float
    rotation: np.ndarray
    translation: np.ndarray
    matrix: np.ndarray
    distortion: np.ndarray
    rows: np.ndarray
    levels: np.ndarray
    edge_width: float


def _emitted_levels(spec: PatternSpec, modulation: float, gamma: float, n_bins: int) -> np.ndarray:
    """(2, n_bins): average ``a`` and N-step modulation ``b`` of the emitted levels (full white 1)."""
    centres = -np.pi + (np.arange(n_bins) + 0.5) * (_TWO_PI / n_bins)
    d = np.asarray(spec.shifts, np.float64)[:, None]
    e = np.clip(spec.offset + modulation * np.cos(centres[None, :] + d), 0, 1) ** gamma
    a, c, s = shift_pseudo_inverse(spec.shifts) @ e
    return np.stack([a, np.hypot(c, s)])


def _cross_rows(calibration: Calibration, center, half_length: float, depth_range) -> tuple[int, int]:
    """Camera rows [first, last) on which the cross's square (side 2 half_length) can be seen at a
    camera depth inside ``depth_range`` (mm)."""
    u0, v0 = center
    reach = half_length + 2
    corners = np.array([[u0 + su * reach, v0 + sv * reach] for su in (-1, 1) for sv in (-1, 1)], np.float64)
    rays = np.c_[corners, np.ones(4)] @ np.linalg.inv(calibration.projector_matrix).T  # projector frame
    r_inv, t = calibration.R.T, calibration.T.reshape(3)
    points = (rays[None, :, :] * np.geomspace(10.0, 1e5, 400)[:, None, None] - t) @ r_inv.T  # camera frame
    points = points.reshape(-1, 3)
    z_min, z_max = depth_range
    points = points[(points[:, 2] >= z_min) & (points[:, 2] <= z_max)]
    rows = calibration.project_to_camera(points)[:, 1] if len(points) else np.zeros(0)
    rows = rows[np.isfinite(rows)]
    h = calibration.camera_size[1]
    if not rows.size:
        return 0, 0
    return int(np.clip(math.floor(rows.min()) - 3, 0, h)), int(np.clip(math.ceil(rows.max()) + 4, 0, h))


def cross_texture_model(calibration: Calibration, spec: PatternSpec, depth_range: tuple[float, float],
                        gamma: float | None = None, edge_width: float = 1.0, n_bins: int = 256) -> CrossTexture:
    """The texture correction's view of the rig and the pattern.

    Parameters
    ----------
    calibration : the rig (the projector's pose, matrix and distortion).
    spec : the pattern specification (its marker's crosses, levels and shifts).
    depth_range : (z_min, z_max), mm, camera z of the points the triangulation makes.
    gamma : the projector's response exponent (None: 1, a linear projector).
    edge_width : projector pixels, the width of a cross's border as a camera pixel sees it: 1 for a
        camera that samples the projected image at its pixel centre (the simulated rig's bilinear
        sampling); wider for pixels whose footprint or blur spans more of the projector.
    n_bins : phase bins of the level tables.
    """
    if not (edge_width > 0 and math.isfinite(edge_width)):
        raise ValueError(f"edge_width: expected a positive number of projector pixels, got {edge_width}")
    gamma = 1.0 if gamma is None else float(gamma)
    if not (gamma > 0 and math.isfinite(gamma)):
        raise ValueError(f"gamma: expected a positive finite exponent, got {gamma}")
    marker = spec.marker
    centers = np.zeros((0, 2), np.float64) if marker is None else np.asarray(spec.marker_centers(), np.float64)
    half_length = 0.0 if marker is None else marker.arm_length / 2
    half_width = 0.0 if marker is None else marker.arm_width / 2
    contrast = 1.0 if marker is None else marker.contrast
    levels = np.stack([_emitted_levels(spec, spec.modulation, gamma, n_bins),
                       _emitted_levels(spec, spec.modulation * contrast, gamma, n_bins)])
    rows = np.array([_cross_rows(calibration, c, half_length, depth_range) for c in centers], np.int64).reshape(-1, 2)
    return CrossTexture(centers=centers, half_length=half_length, half_width=half_width,
                        along=0 if spec.orientation is Orientation.vertical else 1, pitch=float(spec.pitch),
                        rotation=np.ascontiguousarray(calibration.R, np.float64),
                        translation=np.ascontiguousarray(calibration.T, np.float64).reshape(3),
                        matrix=np.ascontiguousarray(calibration.projector_matrix, np.float64),
                        distortion=np.ascontiguousarray(calibration.projector_distortion, np.float64).reshape(5),
                        rows=rows, levels=levels, edge_width=float(edge_width))


@numba.njit(inline="always")
def _share(d, half, edge):
    """Share of a pixel at distance ``d`` from a bar's axis that lies within ``half`` of it."""
    s = (half - abs(d)) / edge + 0.5
    return min(max(s, 0.0), 1.0)


@numba.njit(cache=True, nogil=True)
def _uncross_kernel(texture, average, modulation, phase, xyz, absolute, centers, half_length, half_width, along, pitch,
                    rotation, translation, matrix, distortion, rows, levels, edge_width, pad):
    """In place on ``texture`` (H, W); ``average`` / ``modulation`` / ``phase`` are padded by ``pad``
    pixels. Returns the number of pixels corrected."""
    h, w = texture.shape
    n_bins = levels.shape[2]
    bin_scale = n_bins / (2 * math.pi)
    coord_scale = pitch / (2 * math.pi)
    reach = half_length + edge_width
    n = 0
    near = np.zeros((w + 7) // 8 * 8, np.uint8)  # per column of a row: near the cross along the phase
    words = near.view(np.uint64)
    for c in range(centers.shape[0]):
        c_along = centers[c, along]
        cu, cv = centers[c, 0], centers[c, 1]
        for i in range(rows[c, 0], rows[c, 1]):
            row = absolute[i]
            for j in range(w):  # branch-free, vectorized; NaN off the mask: not near
                near[j] = np.uint8(1) if abs(row[j] * coord_scale - c_along) < reach else np.uint8(0)
            j = -1
            while j + 1 < w:
                j += 1
                if j & 7 == 0 and words[j >> 3] == 0:  # eight columns at a time off the cross
                    j += 7
                    continue
                if near[j] == 0:
                    continue
                u, v, depth = project_distorted(xyz[i, j, 0], xyz[i, j, 1], xyz[i, j, 2], rotation, translation,
                                                matrix, distortion)
                if not depth > 0:
                    continue
                du, dv = u - cu, v - cv
                share = max(_share(du, half_length, edge_width) * _share(dv, half_width, edge_width),
                            _share(du, half_width, edge_width) * _share(dv, half_length, edge_width))
                if share <= 0.0:
                    continue
                b = int((phase[i + pad, j + pad] + math.pi) * bin_scale)
                b = min(max(b, 0), n_bins - 1)
                a_out, b_out = levels[0, 0, b], levels[0, 1, b]
                a_mix = a_out + share * (levels[1, 0, b] - a_out)
                b_mix = b_out + share * (levels[1, 1, b] - b_out)
                avg = average[i + pad, j + pad]
                texture[i, j] = np.float32(avg + (modulation[i + pad, j + pad] * (a_out - a_mix)
                                                  + (texture[i, j] - avg) * b_out) / b_mix)
                n += 1
    return n


def uncross_texture(texture: np.ndarray, average: np.ndarray, modulation: np.ndarray, wrapped_phase: np.ndarray,
                    xyz: np.ndarray, absolute_phase: np.ndarray, model: CrossTexture) -> np.ndarray:
    """The texture with the marker's crosses taken out.

    Parameters
    ----------
    texture : (H, W) float32, DN, the fringe-free texture (``A + B``, or ``A + B T(phi)`` with the
        gamma's gain table).
    average, modulation : (H, W) float32, DN, the average intensity ``A`` and modulation ``B``.
    wrapped_phase : (H, W) float32, rad, in [-pi, pi).
    xyz : (H, W, 3) float32, mm, camera frame, NaN where no point.
    absolute_phase : (H, W) float32, rad, NaN where no point.
    model : CrossTexture of the rig (:func:`cross_texture_model`).

    Returns
    -------
    (H, W) float32, DN: a copy of ``texture``, each triangulated pixel on a cross (or on its border)
    as it would have been without the cross. Pixels without a point keep their value.
    """
    texture = np.asarray(texture)
    shape = texture.shape
    if texture.ndim != 2:
        raise ValueError(f"texture: expected an (H, W) image, got shape {shape}")
    arrays = {"average": average, "modulation": modulation, "wrapped_phase": wrapped_phase, "xyz": xyz,
              "absolute_phase": absolute_phase}
    for name, a in arrays.items():
        want = shape + (3,) if name == "xyz" else shape
        if np.shape(a) != want:
            raise ValueError(f"{name}: expected shape {want} (the texture's), got {np.shape(a)}")
    out = np.array(texture, np.float32, copy=True)
    correct_texture_in_place(out, *(np.ascontiguousarray(a, np.float32) for a in arrays.values()), model, pad=0)
    return out


def correct_texture_in_place(texture, average, modulation, phase, xyz, absolute, model: CrossTexture,
                             pad: int = 1) -> int:
    """:func:`uncross_texture` on the decoder's arrays: ``texture`` (H, W) float32 in place,
    ``average``, ``modulation`` and ``phase`` padded by ``pad`` pixels. Returns the pixels corrected."""
    if model.centers.shape[0] == 0:
        return 0
    return int(_uncross_kernel(texture, average, modulation, phase, xyz, absolute, model.centers, model.half_length,
                               model.half_width, model.along, model.pitch, model.rotation, model.translation,
                               model.matrix, model.distortion, model.rows, model.levels, model.edge_width, pad))
