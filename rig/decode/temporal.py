"""Fringe orders that follow a moving scene: a temporal tracker for marker-less sequences.

The geometric constraint (:mod:`rig.decode.geometric`) gives each pixel's fringe order from a
depth range less than one fringe deep. A scene that moves in depth by more than that over a
sequence leaves any fixed range. :class:`SequenceDecoder` decodes the first set of a sequence
with the constraint of the wrapped :class:`~rig.decode.decoder.Decoder` (its ``depth_range``),
and every later set against the previous set's result:

- the *prediction* of each pixel's absolute phase is the previous set's absolute phase at that
  pixel; where the previous set has no point, it is the absolute phase the projector throws on
  the depth of the nearest previous point along this pixel's ray;
- the fringe order ``k`` of a pixel with wrapped phase ``phi`` is the one that puts
  ``phi + 2 pi k`` closest to the prediction. A pixel's vote counts only when its phase lands
  within ``pi - margin`` of the prediction: between two orders it is ambiguous and abstains;
- each unwrapped component (the decoder's ``"geometric-unwrapped"`` mode) takes the order its
  pixels decoded in the previous set vote for (at least ``tracked_share`` of them agreeing, and
  ``min_tracked`` of them or a quarter of the component voting). A component whose votes split is
  refused. One with too few such pixels (new, or refused before) is ordered only where the
  declared depth range and the depth of the previous set's nearest points give the same order
  (each by the decoder's rule: 60 % agreeing, half the component voting): either alone can be a
  whole fringe off, the scene having left the range, or a new surface appearing beside one at
  another depth. Otherwise it is refused: no points, rather than points a fringe off;
- the usable pixels the unwrapping left out inside the ordered surface (holes at creases and
  highlights, enclosed by ordered pixels and touching no refused component) are ordered pixel
  by pixel where the previous set's prediction (plus the set's median motion) and the depth of
  this set's nearest point give the same order, both within ``fill_tolerance``.

Between sets 1/100 s apart a hand moves by a few tenths of a radian of phase, far below the
``pi`` at which the nearest order becomes the wrong one; the tracker breaks where a surface
moves by more than half a fringe of depth between two sets. Where the unwrapping joins two
surfaces (mixed pixels at a silhouette), they share the order, as in the decoder.

The state is the last set that gave points. A set that gives none leaves it as it was; after
``max_missed`` of those in a row the tracker starts over from the depth range
(:meth:`SequenceDecoder.reset` does that at once).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage

from rig.decode.decoder import Decoder, vote_offsets
from rig.decode.errors import DecodeError
from rig.decode.fringe import _padded_fringes, as_image_stack, default_saturation_level
from rig.decode.triangulate import _projector_coordinate, camera_ray_grid
from rig.decode.unwrap import _unwrap_regions
from rig.scan import Scan, ScanStatus

__all__ = ["SequenceDecoder", "TrackReport", "SOURCES"]

_TWO_PI = 2 * math.pi
#: Where a set's fringe orders came from: the wrapped decoder's depth range, or the previous set.
SOURCES = ("depth range", "tracked")


@dataclass(frozen=True)
class TrackReport:
    """How the fringe orders of one set were chosen.

    Attributes
    ----------
    index : int, the set's position in the sequence (0 for the first set after a reset)
    source : "depth range" (no previous set: the wrapped decoder's constraint) or "tracked"
    n_tracked : int, components ordered by their pixels decoded in the previous set
    n_from_range : int, components ordered by the depth range and the nearest previous depth (too few
        tracked pixels)
    n_refused : int, components left out: their votes don't agree (ambiguous) or too few voted
    pixels_refused : int, pixels of the refused components
    n_filled : int, pixels outside the ordered components (left out by the unwrapping) whose order
        the previous set and this set's nearest points agree on
    median_change : float, rad, median absolute-phase change against the prediction of the pixels
        decoded in both sets (NaN for a set from the depth range); the scene's motion
    """

    index: int
    source: str
    n_tracked: int
    n_from_range: int
    n_refused: int
    pixels_refused: int
    n_filled: int
    median_change: float


class SequenceDecoder:
    """Decode the sets of one sequence, each set's fringe orders predicted from the previous set's.

    Parameters
    ----------
    decoder : Decoder with ``absolute_phase`` "geometric-unwrapped"; its depth range (less than one
        fringe deep, as the constraint needs) decodes the first set, so it must hold the scene then.
        Sets with other shifts (a sliding window over a longer cycle) are decoded by copies of it
        with those shifts.
    margin : float, rad, in (0, pi/2); a pixel votes when its phase lands within ``pi - margin``
        of the prediction
    fill_radius : float, camera pixels >= 0; hole pixels this far from a point of the set and from one
        of the previous set at most are filled
    tracked_share : float in (0.5, 1]; share of a component's tracked votes its order needs
    min_tracked : int >= 1, pixels; a component needs at least this many tracked votes (or a quarter
        of its pixels, if fewer) to be ordered by them
    max_missed : int >= 1; sets in a row without points after which the tracker starts over
    fill_holes : bool; order the usable pixels the unwrapping left out inside the ordered surface
        (holes at creases and highlights: at least 60 % of their rim ordered, at most 2 % refused)
        pixel by pixel, where two predictions agree: the previous set's
        phase there plus the set's median motion, and the depth of this set's nearest point (within
        ``fill_radius``) along the pixel's ray; both within ``fill_tolerance`` of the phase
    fill_tolerance : float, rad, in (0, pi - margin]; a hole pixel is filled when both predictions are
        this close to its phase (a hole in a smooth surface is within a few millimetres of its rim)

    Raises
    ------
    DecodeError
        ``decoder`` isn't a "geometric-unwrapped" Decoder, or a parameter is out of range.

    Notes
    -----
    Not thread-safe across calls (each call needs the previous one's result); one decode at a time.
    """

    def __init__(self, decoder: Decoder, *, margin: float = 0.3, fill_radius: float = 24.0,
                 tracked_share: float = 0.8, min_tracked: int = 2000, max_missed: int = 3,
                 fill_holes: bool = True, fill_tolerance: float = 1.5):
        if not isinstance(decoder, Decoder):
            raise DecodeError(f"decoder: expected a Decoder, got {type(decoder).__name__}")
        if decoder.absolute_phase != "geometric-unwrapped":
            raise DecodeError(f"decoder: expected a Decoder with absolute_phase 'geometric-unwrapped' (its depth "
                              f"range decodes the first set; its unwrapped components carry the orders), got "
                              f"{decoder.absolute_phase!r}")
        if decoder._turns:
            raise DecodeError("decoder: marker-less sequences need a rig whose projector sits beside the camera (its "
                              "epipolar lines along the image rows); this calibration's projector sits above or below "
                              "it")
        if not (0 < margin < math.pi / 2):
            raise DecodeError(f"margin: expected a value in (0, pi/2) rad, got {margin}")
        if not (fill_radius >= 0 and math.isfinite(fill_radius)):
            raise DecodeError(f"fill_radius: expected a finite radius >= 0 (camera pixels), got {fill_radius}")
        if not (0.5 < tracked_share <= 1):
            raise DecodeError(f"tracked_share: expected a share in (0.5, 1], got {tracked_share}")
        for name, value in (("min_tracked", min_tracked), ("max_missed", max_missed)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise DecodeError(f"{name}: expected an integer >= 1, got {value!r}")
        self.decoder = decoder
        self.margin = float(margin)
        self.fill_radius = float(fill_radius)
        self.tracked_share = float(tracked_share)
        self.min_tracked = int(min_tracked)
        self.max_missed = int(max_missed)
        self.fill_holes = bool(fill_holes)
        if not (0 < fill_tolerance <= math.pi - margin):
            raise DecodeError(f"fill_tolerance: expected a value in (0, pi - margin] rad, got {fill_tolerance}")
        self.fill_tolerance = float(fill_tolerance)
        self._decoders = {self._key(decoder.spec.shifts): decoder}
        self._rays = camera_ray_grid(decoder.calibration)
        self.reset()

    # -- state

    def reset(self) -> None:
        """Forget the previous sets: the next set is decoded from the depth range."""
        self._previous: Scan | None = None
        self._missed = 0
        self._index = 0
        self.last_report: TrackReport | None = None

    @property
    def tracking(self) -> bool:
        """True when the next set's orders will be predicted from a previous set."""
        return self._previous is not None

    @staticmethod
    def _key(shifts) -> tuple[float, ...]:
        return tuple(np.round(np.asarray(shifts, np.float64), 6).tolist())

    def _decoder_for(self, shifts) -> Decoder:
        key = self._key(shifts)
        d = self._decoders.get(key)
        if d is None:
            base = self.decoder
            spec = base.spec.model_copy(update={"shifts": tuple(float(s) for s in shifts)})
            g = base.geometric
            d = Decoder(base.calibration, spec, depth_range=g.slab.depth_range, depth_frame=g.slab.frame,
                        min_modulation=base.min_modulation, saturation_level=base.saturation_level,
                        unwrap=base.unwrap_settings, strict=base.strict, anchor=base.anchor_settings,
                        absolute_phase=base.absolute_phase, phase_correction=base.phase_correction)
            self._decoders[key] = d
        return d

    # -- decoding

    def decode(self, images, shifts=None) -> Scan:
        """Decode the next set of the sequence.

        Parameters
        ----------
        images : (N, H, W) array or sequence of N (H, W) arrays (uint8, uint16, float32 or float64), DN
        shifts : (N,) float, rad, the phase shift of each image (facetrack's convention
            ``I = A + B cos(Phi + delta)``); None: the wrapped decoder's specification

        Returns
        -------
        Scan; ``status.ok`` False (no points) where nothing could be ordered. :attr:`last_report`
        says how the orders were chosen.

        Raises
        ------
        DecodeError
            Malformed images or shifts (see :meth:`Decoder.decode`).
        """
        if shifts is None:
            shifts = self.decoder.spec.shifts
        s = np.asarray(shifts, np.float64)
        if s.ndim != 1 or s.size < 3 or not np.all(np.isfinite(s)):
            raise DecodeError(f"shifts: expected at least 3 finite phase shifts (rad), got "
                              f"{np.asarray(shifts).tolist()}")
        d = self._decoder_for(s)
        if self._previous is None:
            scan = d.decode(images)
            self.last_report = TrackReport(self._index, "depth range", 0, 0, scan.status.n_components_dropped,
                                           scan.status.pixels_dropped, 0, math.nan)
        else:
            scan = self._decode_tracked(d, images)
        self._index += 1
        if scan.status.ok:
            self._previous = scan
            self._missed = 0
        else:
            self._missed += 1
            if self._missed >= self.max_missed:
                self._previous = None
                self._index = 0
        return scan

    def _prediction(self, d: Decoder) -> tuple[np.ndarray, np.ndarray]:
        """(H, W) float64 predicted absolute phase (rad; NaN where none) and (H, W) bool: within
        ``fill_radius`` of a previous point."""
        prev = self._previous
        mask = prev.mask
        distance, (rows, cols) = ndimage.distance_transform_edt(~mask, return_indices=True)
        z = prev.xyz[..., 2].astype(np.float64)[rows, cols]
        coord = _projector_coordinate(d.calibration, d.spec.orientation, self._rays, z)
        predicted = np.where(mask, prev.absolute_phase.astype(np.float64), d.spec.absolute_phase(coord))
        return predicted, distance <= self.fill_radius

    def _phase_at_depth(self, d: Decoder, z: np.ndarray, where: np.ndarray) -> np.ndarray:
        """(n,) float64, rad: the absolute phase the projector throws on camera depth ``z`` (n,) along
        the rays of the pixels ``where`` (H, W) bool."""
        coord = _projector_coordinate(d.calibration, d.spec.orientation, self._rays[where], z)
        return d.spec.absolute_phase(coord)

    @staticmethod
    def _enclosed(candidates: np.ndarray, kept: np.ndarray, refused: np.ndarray, min_kept: float = 0.6,
                  max_refused: float = 0.02) -> np.ndarray:
        """(H, W) bool: the connected regions (8-neighbours) of ``candidates`` that are holes in the
        ordered surface: at least ``min_kept`` of the pixels around each are ``kept`` and at most
        ``max_refused`` are ``refused`` (a gap between a surface and another one left out is no hole)."""
        n, regions = cv2.connectedComponents(candidates.astype(np.uint8), connectivity=8)
        if n <= 1:
            return np.zeros_like(candidates)
        grown = cv2.dilate(regions.astype(np.float32), np.ones((3, 3), np.uint8)).astype(np.int64)
        ring = (regions == 0) & (grown > 0)
        lab = grown[ring]
        total = np.bincount(lab, minlength=n)
        n_kept = np.bincount(lab, weights=kept[ring].astype(np.float64), minlength=n)
        n_refused = np.bincount(lab, weights=refused[ring].astype(np.float64), minlength=n)
        ok = (total > 0) & (n_kept >= min_kept * total) & (n_refused <= max_refused * total)
        ok[0] = False
        return ok[regions]

    def _fill(self, d: Decoder, phi: np.ndarray, candidates: np.ndarray, predicted: np.ndarray,
              motion: float, mask: np.ndarray, xyz: np.ndarray, lab_pad: np.ndarray, ord_pad: np.ndarray) -> int:
        """Order the ``candidates`` (H, W) bool where the temporal and the spatial prediction agree
        (``fill_holes``); writes their label and order into ``lab_pad`` / ``ord_pad``. Returns their number."""
        if not candidates.any():
            return 0
        distance, (rows, cols) = ndimage.distance_transform_edt(~mask, return_indices=True)
        where = candidates & (distance <= self.fill_radius) & np.isfinite(predicted)
        if not where.any():
            return 0
        spatial = self._phase_at_depth(d, xyz[..., 2][rows[where], cols[where]].astype(np.float64), where)
        temporal = predicted[where] + (motion if math.isfinite(motion) else 0.0)
        p = phi[where]
        limit = self.fill_tolerance
        with np.errstate(invalid="ignore"):
            k_s = np.rint((spatial - p) / _TWO_PI)
            k_t = np.rint((temporal - p) / _TWO_PI)
            ok = ((k_s == k_t) & (np.abs(p + _TWO_PI * k_s - spatial) <= limit)
                  & (np.abs(p + _TWO_PI * k_t - temporal) <= limit))
        rows_w, cols_w = np.nonzero(where)
        rows_w, cols_w = rows_w[ok] + 1, cols_w[ok] + 1
        lab_pad[rows_w, cols_w] = 1
        ord_pad[rows_w, cols_w] = k_s[ok].astype(np.int32)
        return int(ok.sum())

    def _decode_tracked(self, d: Decoder, images) -> Scan:
        stack = as_image_stack(images, n_images=d.spec.n_patterns)
        h, w = d.image_shape
        if stack.shape[1:] != (h, w):
            # the decoder's own message and exception type
            return d.decode(stack)
        sat = default_saturation_level(stack.dtype) if d.saturation_level is None else float(d.saturation_level)
        predicted, near = self._prediction(d)
        with d._lock:
            return self._tracked(d, stack, sat, predicted, near)

    def _tracked(self, d: Decoder, stack: np.ndarray, sat: float, predicted: np.ndarray,
                 near: np.ndarray) -> Scan:
        h, w = d.image_shape
        ws = d._workspace
        f = d._correct(_padded_fringes(stack, d.pseudo_inverse, d.min_modulation, sat, ws))
        if f.n_valid < d.unwrap_settings.min_component:
            return d._decode(stack, sat)  # the decoder's "no usable fringes" / "saturated" scan
        warnings: list[str] = []
        if f.n_saturated:
            warnings.append(f"{f.n_saturated} pixels ({100 * f.n_saturated / (h * w):.1f}%) reach the saturation "
                            f"level {sat:g} DN in some image and are left out: lower the exposure")
        phi = f.phi_pad[1:-1, 1:-1].astype(np.float64)
        valid = f.valid_pad[1:-1, 1:-1].view(bool)
        direct = self._previous.mask
        limit = math.pi - self.margin
        g = d.geometric
        with np.errstate(invalid="ignore"):
            k = np.rint((predicted - phi) / _TWO_PI)
            confident = valid & np.isfinite(k) & (np.abs(phi + _TWO_PI * k - predicted) <= limit)
            # the declared depth range, for what has no prediction (as the decoder does it)
            k_range = np.rint((g.centre_phase - phi) / _TWO_PI)
            range_phase = phi + _TWO_PI * k_range
            in_range = (valid & g.usable & np.isfinite(k_range) & (range_phase >= g.minimum_phase - g.margin)
                        & (range_phase <= g.maximum_phase + g.margin))
        k = np.where(confident, k, 0).astype(np.int64)
        k_range = np.where(in_range, k_range, 0).astype(np.int64)
        lab_pad = np.zeros((h + 2, w + 2), np.int32)
        ord_pad = np.zeros((h + 2, w + 2), np.int32)
        n_tracked = n_from_range = n_refused = pixels_refused = n_components = n_rejected = 0
        reg = _unwrap_regions(ws, ws.avg_pad, None, d.ordering, d.unwrap_settings, spans_ready=True)
        n_components, n_rejected = reg.n_components, reg.n_rejected
        labels = reg.lab_pad[1:-1, 1:-1]
        orders = reg.ord_pad[1:-1, 1:-1].astype(np.int64)
        sizes = np.bincount(np.maximum(labels, 0).ravel(), minlength=n_components + 1)
        needed = np.minimum(self.min_tracked, np.ceil(0.25 * sizes))
        # tracked: the pixels decoded in the previous set vote; a component whose votes split is
        # ambiguous and is not handed to the depth range either
        off_t, dec_t, votes_t = vote_offsets(labels, k - orders, confident & direct, n_components,
                                             self.tracked_share, needed)
        contested = (~dec_t) & (votes_t >= needed)
        # no prediction: the declared depth range and the depth of the previous set's nearest points
        # must give the same order (either alone can be a whole fringe off: the scene has moved out of
        # the range, or a new surface appeared beside one at another depth)
        half = np.ceil(0.5 * sizes)
        off_r, dec_r, _ = vote_offsets(labels, k_range - orders, in_range, n_components, 0.6, half)
        off_n, dec_n, _ = vote_offsets(labels, k - orders, confident, n_components, 0.6, half)
        dec_r &= dec_n & (off_r == off_n) & ~dec_t & ~contested
        decided = dec_t | dec_r
        decided[0] = False
        offset = np.where(dec_t, off_t, off_r)
        n_tracked = int(dec_t[1:].sum())
        n_from_range = int(dec_r[1:].sum())
        n_refused = int(n_components - decided[1:].sum())
        keep = (labels > 0) & decided[np.maximum(labels, 0)]
        pixels_refused = int(((labels > 0) & ~keep).sum())
        lab_pad[1:-1, 1:-1] = keep
        ord_pad[1:-1, 1:-1] = np.where(keep, orders + offset[np.maximum(labels, 0)], 0)
        holes = self._enclosed(valid & (labels <= 0), keep, (labels > 0) & ~keep)
        if n_refused:
            warnings.append(f"{n_refused} unwrapped components ({pixels_refused} px) have no clear fringe order: "
                            f"their pixels decoded in the previous set disagree on it, or too few were decoded "
                            f"there and the depth range {g.slab.depth_range} mm doesn't hold them; left out")
        cloud = d._triangulate(f, lab_pad, ord_pad)
        xyz, absolute, wrapped, quality, mask, n_points, _ = cloud
        with np.errstate(invalid="ignore"):
            both = mask & self._previous.mask
            change = absolute[both].astype(np.float64) - self._previous.absolute_phase[both]
        median_change = float(np.median(change)) if change.size else math.nan
        n_filled = 0
        if self.fill_holes and n_points:
            n_filled = self._fill(d, phi, holes & near, predicted, median_change, mask, xyz, lab_pad, ord_pad)
            if n_filled:
                n_points = d._triangulate(f, lab_pad, ord_pad, out=cloud).n_points
        self.last_report = TrackReport(self._index, "tracked", n_tracked, n_from_range, n_refused, pixels_refused,
                                       n_filled, median_change)
        status = ScanStatus(ok=n_points > 0, marker_found=False, n_points=int(n_points), n_usable=f.n_valid,
                            n_saturated=f.n_saturated, n_components=n_components, n_components_dropped=n_refused,
                            pixels_dropped=pixels_refused, n_rejected=n_rejected, warnings=tuple(warnings))
        d._smooth(xyz, absolute, mask)  # as the decoder smooths its own sets
        texture = d._uncross(f, xyz, absolute)
        if n_points == 0:
            return d._fail(status, texture, wrapped, DecodeError,
                           "images: no pixel has a clear fringe order from the previous set")
        return Scan(xyz=xyz, texture=texture, quality=quality, mask=mask, wrapped_phase=wrapped,
                    absolute_phase=absolute, status=status)
