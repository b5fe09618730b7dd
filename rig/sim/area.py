"""Camera pixels that integrate the light over their area, and auto exposure.

:class:`rig.sim.render.Renderer` point-samples each pixel at its centre. A
real pixel integrates the light falling on its whole area (a box of one
pixel; the lens' blur is left out), which matters where the image changes
within a pixel: a fine fringe loses modulation (a box filter multiplies a
sinusoid of period ``P`` camera pixels by ``sinc(1 / P)``), and a pixel across
a silhouette or a shadow's edge mixes the two sides.

:class:`AreaRenderer` wraps a ``Renderer`` built on a **supersampled copy of
the camera** (:func:`supersampled_calibration`): the same lens on a sensor of
``S x S`` times as many pixels, so subpixel ``(j', i')`` sees exactly the ray of
camera coordinate ``((j' + 0.5) / S - 0.5, (i' + 0.5) / S - 0.5)``. It renders
the **noiseless** radiance at the subpixels, averages each ``S x S`` block to
one camera pixel, and only then adds the sensor's noise (the noise of one
pixel of the summed signal, :meth:`rig.sim.render.Renderer.expose`).

Ground truth
------------
With an odd ``S`` (3 by default) the centre subpixel of each block sits
exactly on the pixel's centre, so the :class:`~rig.sim.render.GroundTruth`
(``xyz``, ``projector_uv``, ``seen``, ``lit``) is that of the pixel's centre,
as the point-sampling renderer gives it. Its ``images`` and ``noise_std`` are
those of the integrated pixels. Where a pixel straddles an edge, its
integrated value mixes surfaces that its centre's truth does not name: the
subpixels' own truth (:attr:`AreaRenderedSet.subpixel_projector_uv`,
``subpixel_lit``) says which surfaces a pixel saw.

Auto exposure
-------------
:func:`exposure_gain` sets the camera gain as an operator does: the high
percentile of the noiseless full-white image over a region (the lit skin of
the face) is brought to a target level (220 DN by default), within the
camera's gain range (0.5-8); where even the lowest gain is too bright, the
exposure is shortened.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from rig.calibration import Calibration
from rig.sim.render import GroundTruth, PixelGeometry, Renderer, RenderSettings, checked_set
from rig.sim.scenes import Mesh, Scene

__all__ = ["supersampled_calibration", "AreaRenderedSet", "AreaRenderer", "ExposureGain", "exposure_gain"]


def supersampled_calibration(calibration: Calibration, factor: int) -> Calibration:
    """The calibration of the same camera with ``factor x factor`` subpixels per pixel.

    ``fx' = S fx``, ``fy' = S fy``, ``cx' = S (cx + 0.5) - 0.5`` (same for ``cy``; pixel
    centres at integer coordinates), the size times ``S``; the skew is scaled too and the
    distortion coefficients are unchanged (they act in normalized coordinates). The
    projector and the pose are unchanged.
    """
    if not isinstance(calibration, Calibration):
        raise TypeError(f"calibration: expected a Calibration, got {type(calibration).__name__}")
    if not (isinstance(factor, (int, np.integer)) and 1 <= factor <= 8):
        raise ValueError(f"factor: expected an integer 1..8, got {factor!r}")
    s = int(factor)
    k = np.array(calibration.camera_matrix, dtype=np.float64)
    k[0, 0] *= s
    k[0, 1] *= s
    k[1, 1] *= s
    k[0, 2] = s * (k[0, 2] + 0.5) - 0.5
    k[1, 2] = s * (k[1, 2] + 0.5) - 0.5
    w, h = calibration.camera_size
    return calibration.replace(camera_matrix=k, camera_size=(w * s, h * s))


@dataclass(frozen=True)
class AreaRenderedSet:
    """One phase-shift set of integrating pixels, with its truth.

    Attributes
    ----------
    images : (N, H, W) uint8, in projection order
    truth : GroundTruth at the pixel centres (module docstring); ``images`` / ``noise_std``
        those of the integrated pixels
    triangle : (H, W) int32, the mesh triangle at each pixel's centre; -1 where none
    barycentric : (H, W, 3) float32, the centre point's weights on that triangle's vertices
    subpixel_projector_uv : (S*S, H, W, 2) float32, projector (u, v) of each subpixel's surface point
        (subpixel ``a * S + b`` is row ``a``, column ``b`` of the block); NaN where it sees nothing
    subpixel_lit : (S*S, H, W) bool, the subpixel's point is lit by the projector
    factor : int, S
    """

    images: np.ndarray
    truth: GroundTruth
    triangle: np.ndarray
    barycentric: np.ndarray
    subpixel_projector_uv: np.ndarray
    subpixel_lit: np.ndarray
    factor: int


class AreaRenderer:
    """Renders what a camera of integrating pixels sees (module docstring).

    Parameters
    ----------
    calibration : Calibration of the rig (the camera's own pixels)
    settings : RenderSettings
    factor : S, subpixels per pixel along each axis (odd: the centre subpixel is the pixel centre)

    Attributes
    ----------
    fine : the Renderer of the supersampled camera (its geometry cache serves a static scene's
        exposures)

    Examples
    --------
    >>> from rig.sim.calibration import simulated_calibration
    >>> from rig.sim.scenes import plane_scene
    >>> from rig.patterns import PatternSpec, fringe_patterns
    >>> r = AreaRenderer(simulated_calibration())                                      # doctest: +SKIP
    >>> s = r.render_set(plane_scene(), fringe_patterns(PatternSpec()), [0, 0.01, 0.02], rng=0)  # doctest: +SKIP
    >>> s.images.shape                                                                  # doctest: +SKIP
    (3, 480, 640)
    """

    def __init__(self, calibration: Calibration, settings: RenderSettings | None = None, factor: int = 3):
        if not (isinstance(factor, (int, np.integer)) and factor >= 1 and factor % 2 == 1):
            raise ValueError(f"factor: expected an odd number of subpixels per pixel (1, 3, 5, 7), got {factor!r}")
        self.calibration = calibration
        self.factor = int(factor)
        self.fine = Renderer(supersampled_calibration(calibration, self.factor), settings)
        self.settings = self.fine.settings

    @property
    def image_shape(self) -> tuple[int, int]:
        """(H, W) of the camera images."""
        w, h = self.calibration.camera_size
        return (h, w)

    def geometry(self, mesh: Mesh) -> PixelGeometry:
        """The subpixels' :class:`~rig.sim.render.PixelGeometry` ((H*S, W*S) arrays; cached for the last mesh)."""
        return self.fine.geometry(mesh)

    def emitted(self, patterns: np.ndarray) -> np.ndarray:
        """(N, Hp, Wp) float32, the projector's light for ``patterns`` (:meth:`Renderer.emitted`)."""
        return self.fine.emitted(patterns)

    def bin(self, fine: np.ndarray) -> np.ndarray:
        """(..., H, W) float32: the mean of each ``S x S`` block of (..., H*S, W*S) subpixel values."""
        s = self.factor
        h, w = self.image_shape
        fine = np.asarray(fine, dtype=np.float32)
        if fine.shape[-2:] != (h * s, w * s):
            raise ValueError(f"fine: expected (..., {h * s}, {w * s}) subpixel values, got {fine.shape}")
        lead = fine.shape[:-2]
        return fine.reshape(lead + (h, s, w, s)).mean(axis=(-3, -1), dtype=np.float32)

    def radiance(self, geometry: PixelGeometry, emitted: np.ndarray, exposure_us: float | None = None,
                 gain: float = 1.0) -> np.ndarray:
        """(N, H, W) float32, DN: noiseless integrated images (the subpixels' radiance, block-averaged)."""
        return self.bin(self.fine.radiance(geometry, emitted, exposure_us, gain))

    def full_white(self, geometry: PixelGeometry, exposure_us: float | None = None, gain: float = 1.0) -> np.ndarray:
        """(H, W) float32, DN: the noiseless integrated image under a full-white projector image."""
        pw, ph = self.calibration.projector_size
        white = self.fine.emitted(np.full((1, ph, pw), 255, np.uint8))
        return self.radiance(geometry, white, exposure_us, gain)[0]

    def expose(self, signal: np.ndarray, rng=None, gain: float = 1.0) -> np.ndarray:
        """uint8 images of integrated noiseless ``signal`` (DN): read and shot noise, rounding, clipping."""
        return self.fine.expose(signal, rng, gain)

    def noise_std(self, signal: np.ndarray, gain: float = 1.0) -> np.ndarray:
        """Noise standard deviation (DN) of integrated pixels of noiseless ``signal``, quantization included."""
        return self.fine.noise_std(signal, gain)

    def centre_values(self, fine: np.ndarray) -> np.ndarray:
        """(H, W, ...) the centre subpixel of each block of (H*S, W*S, ...) values."""
        s = self.factor
        return fine[s // 2::s, s // 2::s]

    def subpixel_values(self, fine: np.ndarray) -> np.ndarray:
        """(S*S, H, W, ...) from (H*S, W*S, ...) subpixel values."""
        s = self.factor
        h, w = self.image_shape
        rest = fine.shape[2:]
        blocks = fine.reshape((h, s, w, s) + rest)
        order = (1, 3, 0, 2) + tuple(range(4, 4 + len(rest)))
        return np.ascontiguousarray(blocks.transpose(order).reshape((s * s, h, w) + rest))

    def render_set(self, scene: Scene, patterns: np.ndarray, times, exposure_us: float | None = None,
                   gain: float = 1.0, rng=None, reference_index: int | None = None) -> AreaRenderedSet:
        """Capture one phase-shift set with integrating pixels (arguments of :meth:`Renderer.render_set`).

        Returns
        -------
        AreaRenderedSet: images (N, H, W) uint8, the truth at pixel centres and the subpixels' truth.
        """
        patterns, times, reference_index = checked_set(patterns, times, reference_index)
        n = len(patterns)
        rng = np.random.default_rng(rng)
        emitted = self.emitted(patterns)
        meshes = [scene.mesh_at(float(t)) for t in times]
        static = all(m is meshes[0] for m in meshes)
        h, w = self.image_shape
        images = np.empty((n, h, w), np.float32)
        if static:
            ref = self.geometry(meshes[0])
            images[:] = self.radiance(ref, emitted, exposure_us, gain)
        else:
            ref = None
            for k, m in enumerate(meshes):
                g = self.geometry(m)
                images[k] = self.radiance(g, emitted[k:k + 1], exposure_us, gain)[0]
                if k == reference_index:
                    ref = g
        captured = self.expose(images, rng, gain)
        truth = GroundTruth(
            xyz=self.centre_values(ref.xyz).astype(np.float32),
            projector_uv=self.centre_values(ref.projector_uv).astype(np.float32),
            seen=self.centre_values(ref.seen).copy(),
            lit=self.centre_values(ref.lit).copy(),
            images=images,
            noise_std=self.noise_std(images, gain),
            times=times.copy(),
            reference_index=int(reference_index),
            static=bool(static),
        )
        return AreaRenderedSet(images=captured, truth=truth,
                               triangle=self.centre_values(ref.triangle).copy(),
                               barycentric=self.centre_values(ref.barycentric).astype(np.float32),
                               subpixel_projector_uv=self.subpixel_values(ref.projector_uv.astype(np.float32)),
                               subpixel_lit=self.subpixel_values(ref.lit), factor=self.factor)


class ExposureGain(NamedTuple):
    """What auto exposure chose.

    Attributes
    ----------
    gain : float, the camera gain (within the range)
    exposure_scale : float in (0, 1], the exposure time as a fraction of the one the level was measured
        at: 1 unless even the lowest gain is too bright, when the exposure is shortened instead (a
        frame at video rate can't be exposed longer than the reference 8 ms)
    level_dn : float, DN, the percentile of the full-white image at gain 1 (what was measured)
    clipped : bool, the target is out of reach: the region is darker than the highest gain can lift
    """

    gain: float
    exposure_scale: float
    level_dn: float
    clipped: bool


def exposure_gain(full_white: np.ndarray, mask: np.ndarray, *, target_dn: float = 220.0, percentile: float = 99.0,
                  gain_range: tuple[float, float] = (0.5, 8.0)) -> ExposureGain:
    """The camera gain (and, below the lowest gain, a shorter exposure) that brings the brightest of
    ``mask`` to ``target_dn``.

    Parameters
    ----------
    full_white : (H, W) float, DN, the noiseless image under a full-white projector at gain 1
    mask : (H, W) bool, the pixels to expose for (the lit skin of the face, say)
    target_dn : float, DN, the level the ``percentile`` of those pixels should reach
    percentile : float in (0, 100]
    gain_range : (low, high), the camera's gains

    Returns
    -------
    ExposureGain; with an empty mask or a black region, the top of the range, ``clipped`` True.
    """
    full_white = np.asarray(full_white, dtype=np.float64)
    mask = np.asarray(mask, dtype=bool)
    if full_white.ndim != 2 or mask.shape != full_white.shape:
        raise ValueError(f"full_white, mask: expected two (H, W) arrays of one shape, got {full_white.shape} "
                         f"and {mask.shape}")
    low, high = (float(g) for g in gain_range)
    if not (0 < low <= high):
        raise ValueError(f"gain_range: expected 0 < low <= high, got {gain_range}")
    if not (0 < percentile <= 100 and target_dn > 0):
        raise ValueError(f"percentile, target_dn: expected (0, 100] and > 0, got {percentile}, {target_dn}")
    values = full_white[mask]
    if values.size == 0 or not np.max(values) > 0:
        return ExposureGain(high, 1.0, 0.0, True)
    level = float(np.percentile(values, percentile))
    wanted = target_dn / level
    gain = float(np.clip(wanted, low, high))
    return ExposureGain(gain, min(1.0, wanted / low), level, bool(wanted > high))
