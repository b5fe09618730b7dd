"""The decoder: camera images of one phase-shift set -> :class:`rig.scan.Scan`.

:class:`Decoder` precomputes everything that depends only on the calibration
and the pattern specification (the pseudo-inverse of the shift matrix, the
per-pixel depth-versus-phase curves with the projector's lens distortion, the
marker's epipolar curve, the ordering sign of the rig). :meth:`Decoder.decode`
then runs, on one core:

1. the fringe kernel: wrapped phase, ``A``, ``B``, texture, usable pixels
   (:mod:`rig.decode.fringe`);
2. the unwrapping into components (:mod:`rig.decode.unwrap`);
3. the marker search, which anchors one component
   (:mod:`rig.decode.marker`; when the main cross is not seen whole, on a
   silhouette at some distances, the largest component on which a further cross
   is seen whole, :func:`~rig.decode.marker.find_further_marker`); the fringe
   orders of the others from the projector shadows and albedo edges between
   them and an anchored one, and the pixels left out inside the anchored surface
   (:mod:`rig.decode.components`); components that can't be anchored are
   dropped, with the number of pixels lost in the status;
4. one fused kernel: absolute phase, projector coordinate, depth and the
   organized point cloud (:mod:`rig.decode.triangulate`);
5. the texture on the marker's crosses, made what it would have been without
   them, from each point's projector pixel (:mod:`rig.decode.texture`).

A rig whose projector sits above or below the camera (horizontal fringes) has its
epipolar lines along the image columns; the decoder then works on the images turned
by a quarter turn, with the calibration turned alike (:mod:`rig.decode.frame`), so
that the steps above look along the epipolar lines, and turns the scan back.

Content problems (all-dark or saturated images, no marker) give a Scan whose
status says so (``status.ok`` False, no points) unless ``strict=True``, where
they raise :class:`~rig.decode.errors.DecodeError`. Malformed input (wrong
number of images, shapes, dtypes, a calibration of another camera size)
always raises.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from typing import NamedTuple

import numba
import numpy as np

from rig.calibration import Calibration, CalibrationError
from rig.decode._kernels import store_fence, stream_copy, stream_fill
from rig.decode._workspace import Workspace
from rig.decode.components import AnchorSettings, ComponentAnchors, anchor_components, fill_holes, merge_anchored
from rig.decode.errors import DecodeError, MarkerNotFoundError
from rig.decode.frame import epipolar_turns, turn, turn_back, turn_back_points, turned_calibration
from rig.decode.fringe import _padded_fringes, as_image_stack, default_saturation_level, shift_pseudo_inverse
from rig.decode.geometric import geometric_constraint
from rig.decode.lut import _correct_kernel, fit_table_scale, phase_error_table_of, texture_gain_table
from rig.decode.marker import MarkerResult, anchor_with_crosses, find_further_marker, find_marker, marker_search
from rig.decode.triangulate import ordering_sign, phase_to_depth_table
from rig.decode.texture import correct_texture_in_place, cross_texture_model
from rig.decode.unwrap import UnwrapSettings, _check_settings, _unwrap_regions
from rig.decode.smooth import smooth_phase
from rig.decode.verify import Verification, cross_lookup, verify_anchors
from rig.patterns import PatternSpec
from rig.scan import Scan, ScanStatus

__all__ = ["Decoder", "CalibrationMismatchError", "FACE_UNWRAP"]


class CalibrationMismatchError(DecodeError, CalibrationError):
    """Images that do not come from the calibrated camera (another size)."""


#: Unwrapping settings of the decoder for faces: shading steps above 20 % (and 8 DN) cut, which
#: separates the neck behind the jaw line (a discontinuity whose phase jump is often close to a
#: whole fringe, invisible in the phase) while keeping most of the eyes, lips and nostrils; a larger
#: step lets the neck join the face with a wrong order. The stricter defaults of UnwrapSettings()
#: (12 %, 4 DN, 2 px dropped around phase cuts) suit real data with mixed pixels at silhouettes, at
#: the cost of more of the face.
FACE_UNWRAP = UnwrapSettings(texture_step=0.2, texture_min_dn=8.0, cut_drop_radius=1)


#: The unwrapping settings a component whose crosses contradict each other is unwrapped again with, in turn
#: (each over the decoder's own): the reliability measure, the shading step, the cut margin and the largest
#: step crossed stricter, until the pieces part the confirmed crosses from the absent ones
#: (:func:`rig.decode.verify.verify_anchors`).
STRICTER_UNWRAP = (dict(max_curvature=0.8), dict(max_curvature=0.8, texture_step=0.12, cut_margin=4),
                   dict(max_curvature=0.6, texture_step=0.12, cut_margin=4, max_jump=1.5),
                   dict(max_curvature=0.6, texture_step=0.1, cut_margin=6, max_jump=1.5))


#: ``shift`` of a component that :func:`_cloud_kernel` does not fold into the triangulated one.
_NO_SHIFT = np.int32(-(2 ** 31))


@numba.njit(inline="always", fastmath=True, cache=True, nogil=True)
def _table_depth(tab, j, phase, c_scale, one):
    """``(t, z)``: the curve parameter and the depth of absolute ``phase`` at column ``j`` of the
    phase-to-depth table's row ``tab`` (``one``: 1 in the table's precision)."""
    t = (phase * c_scale - tab[j, 5]) * tab[j, 6]
    return t, (one + tab[j, 4] * t) / (tab[j, 0] + t * (tab[j, 1] + t * (tab[j, 2] + t * tab[j, 3])))


@numba.njit(fastmath=True, cache=True, nogil=True)
def _retriangulate_kernel(absolute, smoothed, mask, table, pitch, xyz):
    """The emitted points moved to their ``smoothed`` phase (``absolute`` and ``xyz`` in place); a
    point whose smoothed phase leaves its pixel's curve keeps its own."""
    h, w = mask.shape
    c_scale = np.float32(pitch / (2 * math.pi))
    one = np.float32(1.0)
    zero = np.float32(0.0)
    for i in range(h):
        tab = table[i]
        for j in range(w):
            if not mask[i, j] or tab[j, 6] == zero:
                continue
            phase = np.float32(smoothed[i, j])
            t, z = _table_depth(tab, j, phase, c_scale, one)
            if abs(t) <= one and z > zero:
                xyz[i, j, 0] = z * tab[j, 7]
                xyz[i, j, 1] = z * tab[j, 8]
                xyz[i, j, 2] = z
                absolute[i, j] = phase


@numba.njit(fastmath=True, cache=True, nogil=True)
def _cloud_kernel(phi_pad, mod_pad, comp_pad, ord_pad, component, offset, shift, table, pitch, row_lo, row_hi,
                  xyz, absolute, wrapped, quality, mask):
    """Absolute phase, depth and xyz of the anchored component; NaN / 0 elsewhere.

    ``comp_pad`` / ``ord_pad``: final component and fringe order of each (padded) pixel. ``shift``
    (int32, indexed by component): a component c with ``shift[c] != _NO_SHIFT`` is triangulated as
    part of ``component``, its orders ``ord + shift[c]`` in that frame (the fold of
    :func:`rig.decode.components.merge_anchored`, without a pass to relabel it). The outputs
    (C-contiguous) are first filled whole, one at a time, by streaming stores (NaN, 0, the wrapped
    phase: :mod:`rig.decode._kernels`), then the points written over the row spans. Returns
    (n_points, n_other): points made, unwrapped pixels of the other components."""
    h, w = wrapped.shape
    nan = np.float32(np.nan)
    two_pi = np.float32(2 * math.pi)
    c_scale = np.float32(pitch / (2 * math.pi))
    one = np.float32(1.0)
    zero = np.float32(0.0)
    u1 = np.uint64(1)
    n_shift = shift.size
    xyz_flat = xyz.reshape(-1)
    stream_fill(xyz_flat, 0, xyz_flat.size, nan)
    absolute_flat = absolute.reshape(-1)
    stream_fill(absolute_flat, 0, absolute_flat.size, nan)
    quality_flat = quality.reshape(-1)
    stream_fill(quality_flat, 0, quality_flat.size, zero)
    mask_flat = mask.reshape(-1).view(np.uint8)
    stream_fill(mask_flat, 0, mask_flat.size, np.uint8(0))
    wrapped_flat = wrapped.reshape(-1)
    phi_flat = phi_pad.reshape(-1)
    wp = phi_pad.shape[1]
    for i in range(h):
        stream_copy(wrapped_flat, w * i, phi_flat, wp * (i + 1) + 1, w)
    store_fence()
    n = 0
    n_other = 0
    for i in range(h):
        i1 = i + 1
        phr = phi_pad[i1]
        xr = xyz[i].ravel()
        ar = absolute[i]
        qr = quality[i]
        mr = mask[i]
        ja = np.uint64(max(row_lo[i1] - 1, 0))
        jb = np.uint64(max(min(row_hi[i1], w), 0))
        cr = comp_pad[i1]
        orr = ord_pad[i1]
        mdr = mod_pad[i1]
        tab = table[i]
        for j in range(ja, jb):  # unsigned: no negative-index checks
            c = cr[j + u1]
            if c <= 0:
                continue
            k = offset
            if c != component:
                if c >= n_shift or shift[c] == _NO_SHIFT:
                    n_other += 1
                    continue
                k += shift[c]
            cs = tab[j, 6]
            if cs == zero:  # no parallax at this pixel (its curve is all zeros: 1 / 0 would raise)
                continue
            phase = phr[j + u1] + two_pi * np.float32(orr[j + u1] + k)
            t, z = _table_depth(tab, j, phase, c_scale, one)
            if abs(t) <= one and z > zero:
                xr[3 * j] = z * tab[j, 7]
                xr[3 * j + 1] = z * tab[j, 8]
                xr[3 * j + 2] = z
                ar[j] = phase
                qr[j] = mdr[j + u1]
                mr[j] = True
                n += 1
    return n, n_other


def _fold_shifts(anchors: ComponentAnchors, target: int) -> np.ndarray:
    """(n_components + 1,) int32: the order shift of every anchored component into the frame of
    ``target`` (``_NO_SHIFT`` for the others and the target), as
    :func:`rig.decode.components.merge_anchored` (``only_via=None``) applies them."""
    shift = np.where(anchors.anchored, anchors.offsets - anchors.offsets[target], _NO_SHIFT).astype(np.int32)
    shift[target] = _NO_SHIFT
    return shift


class _Anchoring(NamedTuple):
    """What :meth:`Decoder._anchor` gives the triangulation: the marker (not found when the crosses
    contradict it), its component, the anchored components, the further crosses' anchoring, the
    shifts of the components folded into the marker's, and the contradicted components."""

    found: MarkerResult
    component: int
    n_anchored: int
    crosses: object  # rig.decode.marker.CrossAnchoring or None
    shift: np.ndarray | None
    contradicted: tuple


def _alone(component: int, offset: int) -> ComponentAnchors:
    """ComponentAnchors of the marker's component alone (the only one unwrapped)."""
    n = component + 1
    offsets = np.zeros(n, np.int32)
    offsets[component] = offset
    anchored = np.zeros(n, bool)
    anchored[component] = True
    return ComponentAnchors(offsets=offsets, anchored=anchored, n_anchored=1, votes=np.zeros(n, np.int64),
                            dissent=np.zeros(n), residual=np.zeros(n), via=np.full(n, -1, np.int8))


def vote_offsets(labels: np.ndarray, difference: np.ndarray, voters: np.ndarray, n_components: int,
                 min_share: float, min_votes) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per unwrapped component, the most common ``difference`` (an order offset) among its ``voters``.

    Parameters
    ----------
    labels : (H, W) int, component of each pixel (0: none); difference : (H, W) int; voters : (H, W) bool
    n_components : int; min_share : float, share of the votes the top offset needs
    min_votes : float or (n_components + 1,) array, votes a component needs

    Returns
    -------
    (offset, decided, votes), all (n_components + 1,), index 0 unused.
    """
    offset = np.zeros(n_components + 1, np.int64)
    decided = np.zeros(n_components + 1, bool)
    votes = np.zeros(n_components + 1, np.int64)
    vote = voters & (labels > 0)
    if n_components == 0 or not vote.any():
        return offset, decided, votes
    lab = labels[vote].astype(np.int64)
    diff = difference[vote].astype(np.int64)
    lo = int(diff.min())
    span = int(diff.max()) - lo + 1
    counts = np.bincount(lab * span + (diff - lo), minlength=(n_components + 1) * span).reshape(-1, span)
    best = counts.argmax(axis=1)
    votes = counts.sum(axis=1)
    top = counts[np.arange(n_components + 1), best]
    decided = (votes > 0) & (top >= min_share * votes) & (votes >= min_votes)
    decided[0] = False
    return best + lo, decided, votes


def _vote_offsets(labels: np.ndarray, difference: np.ndarray, voters: np.ndarray, n_components: int,
                  min_share: float = 0.6) -> tuple[np.ndarray, np.ndarray]:
    """Per component, the most common ``difference`` (geometric order - unwrapped order) among its
    ``voters``; anchored when it has at least ``min_share`` of the votes and half the component votes.
    Returns (offset, anchored), both (n_components + 1,), index 0 unused."""
    sizes = np.bincount(labels[labels > 0].astype(np.int64), minlength=n_components + 1)
    offset, anchored, _ = vote_offsets(labels, difference, voters, n_components, min_share, 0.5 * sizes)
    return offset, anchored


class CloudArrays(NamedTuple):
    """The point cloud of one set (:meth:`Decoder._triangulate`): the scan's five organized outputs.

    Attributes
    ----------
    xyz : (H, W, 3) float32, mm, camera frame; NaN where no point
    absolute_phase : (H, W) float32, rad; NaN where no point
    wrapped_phase : (H, W) float32, rad
    quality : (H, W) float32, DN, the modulation B of each point; 0 where no point
    mask : (H, W) bool, where a point was made
    n_points : int, points made
    n_other : int, unwrapped pixels of the components that were not triangulated
    """

    xyz: np.ndarray
    absolute_phase: np.ndarray
    wrapped_phase: np.ndarray
    quality: np.ndarray
    mask: np.ndarray
    n_points: int
    n_other: int


class Decoder:
    """Decode phase-shift sets of one calibrated rig into scans.

    Parameters
    ----------
    calibration : Calibration of the rig
    spec : PatternSpec the images were captured with (default: ``PatternSpec()``)
    depth_range : (z_min, z_max), mm, camera z; points outside are invalid and the
        marker is searched only there
    min_modulation : float, DN; pixels with a smaller fringe modulation ``B`` are not used
    saturation_level : float or None, DN at which the camera clips (default by dtype:
        255 for uint8, 65535 for uint16, none for floats); saturated pixels are not used
    unwrap : UnwrapSettings of the unwrapping (default :data:`FACE_UNWRAP`; the decoder passes the
        average intensity, so the texture test is on)
    strict : bool; True raises DecodeError (MarkerNotFoundError for the marker) where
        False returns a flagged Scan without points (all-dark or saturated images, no marker)
    anchor : AnchorSettings or None; the fringe orders of the components the marker doesn't reach,
        from the shadows and gaps between them and an anchored one (:mod:`rig.decode.components`);
        None leaves those components out
    absolute_phase : "marker" (default), "geometric" or "geometric-unwrapped": the fringe orders
        from the marker; pixel by pixel from the depth range (:mod:`rig.decode.geometric`, An, Hyun &
        Zhang 2016; the range must be less than one fringe deep along the rays; no unwrapping, no
        marker needed; points outside the range are dropped); or the unwrapped components, each
        anchored by the order most of its pixels get from the range (at least 60 % of its pixels
        inside the range agree), so a surface that sticks out of the range keeps its other points
    depth_frame : "camera" (default) or "world"; with "geometric", the frame of ``depth_range``
        ("world": the calibration's ``world_to_camera`` frame, e.g. an imported data set's)
    phase_correction : "auto" (default), "off", "table" or "fitted": the calibration's phase-error
        table (:mod:`rig.decode.lut`) applied as built ("table"), with its amplitude fitted on each
        set ("fitted", for scenes at another focus than the board), or not at all; "auto" is
        "table" when the calibration has one and "off" otherwise. With ``projector_gamma`` in the
        calibration (and a table in use) the texture is corrected for the gamma too.
    verify : bool; with the marker, check every anchored component against the crosses its fringe
        order puts on it (:mod:`rig.decode.verify`): a component a cross contradicts is cut down to
        the parts the crosses confirm, or left out (default True)
    phase_smoothing_px : float >= 0; the camera's noise averaged out of the absolute phase by a
        local plane fit in a Gaussian window of this sigma (:mod:`rig.decode.smooth`; default 1.25 px,
        chosen on the seed-1 robustness cases where 1, 1.25 and 1.5 px gave a median face depth RMS of
        0.180, 0.174 and 0.176 mm against 0.330 without; detail under about 6 px flattened); 0 keeps
        each pixel's own phase

    Raises
    ------
    DecodeError
        The specification has no marker, the depth range is invalid, or no pixel of the
        calibration can be triangulated (fringes parallel to the baseline).

    Notes
    -----
    A decoder keeps its scratch arrays between sets (fresh multi-megabyte arrays cost page
    faults on every set), so its decodes run one at a time (a lock); decode in parallel with
    one decoder per thread. Building one takes about 1.5 s (the depth curves of every pixel).

    Examples
    --------
    >>> from rig.sim.calibration import simulated_calibration
    >>> decoder = Decoder(simulated_calibration())          # doctest: +SKIP
    >>> scan = decoder.decode(images)                        # doctest: +SKIP
    >>> scan.status.ok, scan.xyz.shape                       # doctest: +SKIP
    (True, (480, 640, 3))
    """

    def __init__(self, calibration: Calibration, spec: PatternSpec | None = None, *,
                 depth_range: tuple[float, float] = (400.0, 1600.0), min_modulation: float = 8.0,
                 saturation_level: float | None = None, unwrap: UnwrapSettings = FACE_UNWRAP,
                 strict: bool = False, anchor: AnchorSettings | None = AnchorSettings(),
                 absolute_phase: str = "marker", depth_frame: str = "camera",
                 phase_correction: str = "auto", verify: bool = True, phase_smoothing_px: float = 1.25):
        if not isinstance(calibration, Calibration):
            raise DecodeError(f"calibration: expected a Calibration, got {type(calibration).__name__}")
        spec = PatternSpec() if spec is None else spec
        if not isinstance(spec, PatternSpec):
            raise DecodeError(f"spec: expected a PatternSpec, got {type(spec).__name__}")
        if not (min_modulation > 0 and math.isfinite(min_modulation)):
            raise DecodeError(f"min_modulation: expected a positive value (DN), got {min_modulation}")
        if saturation_level is not None and not saturation_level > 0:
            raise DecodeError(f"saturation_level: expected a positive value (DN) or None, got {saturation_level}")
        _check_settings(unwrap)
        if not (phase_smoothing_px >= 0 and math.isfinite(phase_smoothing_px)):
            raise DecodeError(f"phase_smoothing_px: expected a sigma >= 0 in pixels (0: off), got {phase_smoothing_px!r}")
        self.phase_smoothing_px = float(phase_smoothing_px)
        self.calibration = calibration
        # the working frame: epipolar lines along the rows (a projector above the camera: a quarter turn)
        self._turns = epipolar_turns(calibration)
        self.working_calibration = calibration = turned_calibration(calibration, self._turns)
        self.spec = spec
        self.min_modulation = float(min_modulation)
        self.saturation_level = saturation_level
        self.unwrap_settings = unwrap
        self.strict = bool(strict)
        if anchor is not None and not isinstance(anchor, AnchorSettings):
            raise DecodeError(f"anchor: expected AnchorSettings or None, got {type(anchor).__name__}")
        self.anchor_settings = anchor
        # shadows fall away from the projector along the rows (image +x: the projector on the right)
        self.shadow_side = int(np.sign(calibration.projector_center[0]))
        self.pseudo_inverse = shift_pseudo_inverse(spec.shifts)
        self._init_phase_correction(phase_correction)
        if absolute_phase not in ("marker", "geometric", "geometric-unwrapped"):
            raise DecodeError(f"absolute_phase: expected 'marker', 'geometric' or 'geometric-unwrapped', got "
                              f"{absolute_phase!r}")
        self.absolute_phase = absolute_phase
        self.geometric = None
        if absolute_phase != "marker":
            self.geometric = geometric_constraint(calibration, spec, depth_range, depth_frame)
            self.phase_to_depth = phase_to_depth_table(calibration, spec, self.geometric.camera_depth_range)
            self.marker = None
        else:
            if depth_frame != "camera":
                raise DecodeError(f"depth_frame: expected 'camera' with the marker, got {depth_frame!r}")
            self.phase_to_depth = phase_to_depth_table(calibration, spec, depth_range)
            self.marker = marker_search(calibration, spec, self.phase_to_depth.depth_range,
                                        phase_corrected=self.phase_error_table is not None)
        self.depth_range = self.phase_to_depth.depth_range
        self.ordering = ordering_sign(calibration, spec, self.depth_range)
        self._table = np.ascontiguousarray(self.phase_to_depth.table)
        self._cross_texture = cross_texture_model(calibration, spec, self.depth_range, calibration.projector_gamma)
        self.verify = bool(verify) and self.marker is not None
        self._lookup = cross_lookup(self.marker, calibration.projector_size) if self.verify else None
        self._split_workspace = None
        w, h = calibration.camera_size
        self._shape = (h, w)  # of the working frame
        self._workspace = Workspace(h, w)
        self._lock = threading.Lock()

    def _init_phase_correction(self, mode: str) -> None:
        if mode not in ("auto", "off", "table", "fitted"):
            raise DecodeError(f"phase_correction: expected 'auto', 'off', 'table' or 'fitted', got {mode!r}")
        table = phase_error_table_of(self.calibration)
        if mode == "auto":
            mode = "off" if table is None else "table"
        if mode != "off":
            if table is None:
                raise DecodeError(f"phase_correction: {mode!r} needs a phase-error table (phase_lut) in the "
                                  "calibration, this one has none")
            if not table.matches(self.spec.shifts):
                raise DecodeError(f"phase_correction: the calibration's phase_lut was built for the shifts "
                                  f"{np.round(table.shifts, 4).tolist()} rad, the specification has "
                                  f"{np.round(self.spec.shifts, 4).tolist()}")
        self.phase_correction = mode
        self.phase_error_table = table if mode != "off" else None
        gamma = self.calibration.projector_gamma
        self._texture_gain = None if (self.phase_error_table is None or gamma is None) else \
            texture_gain_table(gamma, self.spec)

    def _correct(self, f):
        """The phase-error table on the fringe kernel's phase (in place, in the workspace), and
        the texture for the projector's gamma."""
        if self.phase_error_table is None:
            return f
        if self.phase_correction == "fitted":
            scale = fit_table_scale(f.phi_pad[1:-1, 1:-1], f.valid_pad[1:-1, 1:-1].view(bool),
                                    self.phase_error_table)
        else:
            scale = np.ones((1, 1), np.float32)
        texture = f.texture
        gain = np.zeros(0, np.float64) if self._texture_gain is None else self._texture_gain
        ws = self._workspace
        _correct_kernel(f.phi_pad, f.avg_pad, f.mod_pad, ws.row_lo, ws.row_hi, self.phase_error_table.error,
                        np.ascontiguousarray(scale, np.float32), gain, texture)
        return f

    def _triangulate(self, f, comp_pad: np.ndarray, ord_pad: np.ndarray, component: int = 1, offset: int = 0,
                     out: CloudArrays | None = None, shift: np.ndarray | None = None) -> CloudArrays:
        """Absolute phase, depth and xyz of the pixels of ``component`` in ``comp_pad`` ((H+2, W+2)
        int32, padded like the workspace), fringe order ``ord_pad + offset``, from the fringe kernel's
        padded arrays ``f`` (and the workspace's row spans). ``shift``: None, or the (n_components + 1,)
        int32 order shifts of the components folded into ``component``
        (:func:`_fold_shifts`). The five outputs are allocated, or ``out``'s arrays are written again
        (a second pass over the same set)."""
        if shift is None:
            shift = np.full(1, _NO_SHIFT, np.int32)
        if out is None:
            h, w = self._shape
            arrays = (np.empty((h, w, 3), np.float32), np.empty((h, w), np.float32), np.empty((h, w), np.float32),
                      np.empty((h, w), np.float32), np.empty((h, w), np.bool_))
        else:
            arrays = out[:5]
        ws = self._workspace
        n_points, n_other = _cloud_kernel(f.phi_pad, f.mod_pad, comp_pad, ord_pad, int(component), int(offset),
                                          shift, self._table, float(self.spec.pitch), ws.row_lo, ws.row_hi, *arrays)
        return CloudArrays(*arrays, int(n_points), int(n_other))

    def _smooth(self, xyz: np.ndarray, absolute: np.ndarray, mask: np.ndarray) -> None:
        """The emitted points moved to their smoothed phase (:mod:`rig.decode.smooth`), in place."""
        if self.phase_smoothing_px > 0 and mask.any():
            smoothed = smooth_phase(absolute, mask, self.phase_smoothing_px)
            _retriangulate_kernel(absolute, smoothed, mask, self._table, float(self.spec.pitch), xyz)

    def _uncross(self, f, xyz: np.ndarray, absolute: np.ndarray) -> np.ndarray:
        """The fringe kernel's texture (in place) with the marker's crosses taken out at the
        triangulated pixels (:mod:`rig.decode.texture`)."""
        correct_texture_in_place(f.texture, f.avg_pad, f.mod_pad, f.phi_pad, xyz, absolute, self._cross_texture)
        return f.texture

    def _verify_anchors(self, f, reg, anchors: ComponentAnchors, gamma: float) -> Verification:
        """The anchored components checked against the crosses their orders put on them, those a cross
        contradicts cut down or left out (:func:`rig.decode.verify.verify_anchors`)."""
        return verify_anchors(self.marker, self._table, f.phi_pad, f.mod_pad, f.avg_pad, self._workspace.valid_pad,
                              reg.lab_pad, reg.ord_pad, anchors, gamma, self._lookup, self._reunwrap)

    def _reunwrap(self, mask_pad: np.ndarray, level: int):
        """The pixels ``mask_pad`` ((H+2, W+2) bool) unwrapped alone with the ``level``-th of
        :data:`STRICTER_UNWRAP`, in a workspace of their own: (labels, orders) padded, or None past the last."""
        if level >= len(STRICTER_UNWRAP):
            return None
        if self._split_workspace is None:
            self._split_workspace = Workspace(*self._shape)
        ws, own = self._workspace, self._split_workspace
        own.phi_pad[...] = ws.phi_pad
        np.logical_and(mask_pad, ws.valid_pad, out=own.valid_pad, casting="unsafe")
        current = self.unwrap_settings
        stricter = {k: min(v, getattr(current, k)) if k != "cut_margin" else max(v, current.cut_margin)
                    for k, v in STRICTER_UNWRAP[level].items()}
        reg = _unwrap_regions(own, ws.avg_pad, None, self.ordering, current._replace(**stricter))
        return reg.lab_pad, reg.ord_pad

    def _camera_xy(self, x: float, y: float) -> tuple[float, float]:
        """A pixel (x, y) of the working frame in the camera image."""
        return (x, y) if self._turns == 0 else (self.image_shape[1] - 1 - y, x)

    def _contradiction_warning(self, c) -> str:
        x, y = self._camera_xy(*c.centre)
        where = f"the component of {c.pixels} px around pixel ({x:.0f}, {y:.0f})"
        if c.absent == 0 and c.confirmed == 0:
            return (f"{where}: the further cross that gave its fringe order is not seen whole where that order "
                    "puts it: its order is uncertain and it is left out")
        if c.left_out == 0:
            return (f"{where}: {c.absent} crosses of the marker are absent where its fringe order puts them, "
                    f"on one smooth surface with {c.confirmed} confirmed (no stricter unwrapping parts them): kept")
        if c.left_out == c.pixels:
            why = (f"{c.absent} crosses of the marker are absent where its fringe order puts them"
                   + (f" ({c.confirmed} confirmed elsewhere on it, and no stricter unwrapping parts them)"
                      if c.confirmed else ", none confirmed"))
            return f"{where}: {why}: its fringe order is uncertain and it is left out"
        return (f"{where}: {c.absent} crosses of the marker are absent where its fringe order puts them and "
                f"{c.confirmed} confirmed: the {c.left_out} px off the confirmed part are left out")

    @property
    def image_shape(self) -> tuple[int, int]:
        """(H, W) of the camera images this decoder takes."""
        w, h = self.calibration.camera_size
        return (h, w)

    def _fail(self, status: ScanStatus, texture: np.ndarray, wrapped: np.ndarray, error: type[DecodeError],
              message: str) -> Scan:
        if self.strict:
            raise error(message)
        h, w = self._shape
        return Scan(xyz=np.full((h, w, 3), np.nan, np.float32), texture=texture,
                    quality=np.zeros((h, w), np.float32), mask=np.zeros((h, w), bool), wrapped_phase=wrapped,
                    absolute_phase=np.full((h, w), np.nan, np.float32), status=status)

    def decode(self, images) -> Scan:
        """Decode the camera images of one set, in projection order.

        Parameters
        ----------
        images : (N, H, W) array or sequence of N (H, W) arrays of one dtype (uint8, uint16,
            float32 or float64), DN; N = the number of phase shifts of the specification,
            (H, W) = the calibrated camera's image size

        Returns
        -------
        Scan (see :class:`rig.scan.Scan`); check ``scan.status.ok``.

        Raises
        ------
        DecodeError
            Wrong number of images, mismatched shapes or dtypes, an unsupported dtype;
            CalibrationMismatchError for images of another size than the calibration's;
            with ``strict``: all-dark or saturated images, no marker.
        """
        stack = as_image_stack(images, n_images=self.spec.n_patterns)
        h, w = self.image_shape
        if stack.shape[1:] != (h, w):
            raise CalibrationMismatchError(
                f"images: the calibration is for a {w}x{h} camera, got images of {stack.shape[2]}x{stack.shape[1]}")
        sat = default_saturation_level(stack.dtype) if self.saturation_level is None else float(self.saturation_level)
        with self._lock:
            return self._to_camera(self._decode(turn(stack, self._turns), sat))

    def decode_timed(self, images) -> tuple[Scan, dict[str, float]]:
        """:meth:`decode`, and the seconds spent in each stage (for benchmarks)."""
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        stack = as_image_stack(images, n_images=self.spec.n_patterns)
        h, w = self.image_shape
        if stack.shape[1:] != (h, w):
            raise CalibrationMismatchError(
                f"images: the calibration is for a {w}x{h} camera, got images of {stack.shape[2]}x{stack.shape[1]}")
        sat = default_saturation_level(stack.dtype) if self.saturation_level is None else float(self.saturation_level)
        timings["validate"] = time.perf_counter() - t0
        with self._lock:
            return self._to_camera(self._decode(turn(stack, self._turns), sat, timings)), timings

    def _to_camera(self, scan: Scan) -> Scan:
        """A scan of the working frame in the camera's own (the identity for a projector beside it)."""
        if self._turns == 0:
            return scan
        status = scan.status
        if status.marker_pixel is not None and np.all(np.isfinite(status.marker_pixel)):
            x, y = status.marker_pixel  # (x', y') = (y, W - 1 - x)
            status = dataclasses.replace(status, marker_pixel=(self.image_shape[1] - 1 - y, x))
        t = self._turns
        return Scan(xyz=turn_back_points(scan.xyz, t), texture=turn_back(scan.texture, t),
                    quality=turn_back(scan.quality, t), mask=turn_back(scan.mask, t),
                    wrapped_phase=turn_back(scan.wrapped_phase, t), absolute_phase=turn_back(scan.absolute_phase, t),
                    status=status)

    def _decode(self, stack: np.ndarray, sat: float, timings: dict[str, float] | None = None) -> Scan:
        h, w = self._shape
        clock = time.perf_counter
        t0 = clock()
        f = self._correct(_padded_fringes(stack, self.pseudo_inverse, self.min_modulation, sat, self._workspace))
        t1 = clock()
        warnings: list[str] = []
        n_pix = h * w
        if f.n_saturated:
            warnings.append(f"{f.n_saturated} pixels ({100 * f.n_saturated / n_pix:.1f}%) reach the saturation "
                            f"level {sat:g} DN in some image and are left out: lower the exposure")
        if f.n_valid < self.unwrap_settings.min_component:
            wrapped = f.phi_pad[1:-1, 1:-1].copy()
            if f.n_saturated > 0.2 * n_pix:
                msg = (f"images: saturated: {100 * f.n_saturated / n_pix:.0f}% of the pixels reach {sat:g} DN and "
                       f"only {f.n_valid} pixels have usable fringes")
            else:
                msg = (f"images: no usable fringes: {f.n_valid} pixels have a modulation B >= {self.min_modulation:g} DN "
                       f"(largest B {float(f.mod_pad.max()):.1f} DN, brightest pixel {float(stack.max()):g} DN): "
                       "all-dark images, or the projector off")
            status = ScanStatus(ok=False, n_usable=f.n_valid, n_saturated=f.n_saturated, warnings=tuple(warnings + [msg]))
            return self._fail(status, f.texture, wrapped, DecodeError, msg)
        if self.absolute_phase == "geometric":
            return self._decode_geometric(f, warnings, timings, t0, t1)
        reg = _unwrap_regions(self._workspace, self._workspace.avg_pad, None, self.ordering, self.unwrap_settings,
                              spans_ready=True)
        t2 = clock()
        if self.geometric is not None:
            return self._decode_geometric(f, warnings, timings, t0, t1, reg)
        found = find_marker(self.marker, self.phase_to_depth, f.phi_pad, f.mod_pad, f.avg_pad, reg.lab_pad,
                            reg.ord_pad, reg.comp_of, reg.total_off, f.valid_pad) if reg.n_components else \
            MarkerResult.not_found("nothing could be unwrapped")
        if not found.found and reg.n_components and self.anchor_settings is not None and self.marker.extra:
            # the main cross not seen whole (on a silhouette at some distances): a further cross's
            # component is the target, the others are linked to it as to the main cross's
            further = find_further_marker(self.marker, self.phase_to_depth, f.phi_pad, f.mod_pad, f.avg_pad,
                                          self._workspace.valid_pad, reg.lab_pad, reg.ord_pad, reg.n_components,
                                          reg.sizes)
            if further.found:
                warnings.append(f"the marker's main cross is not seen whole ({found.reason}); the absolute phase "
                                "comes from a further cross at ({:.1f}, {:.1f})".format(*self._camera_xy(*further.pixel)))
                found = further
        t3 = clock()
        found, component, n_anchored, crosses, shift, contradicted = self._anchor(f, reg, found)
        t4 = clock()
        cloud = self._triangulate(f, reg.lab_pad, reg.ord_pad, component, found.fringe_offset, shift=shift)
        xyz, absolute, wrapped, quality, mask, n_points, n_other = cloud
        self._smooth(xyz, absolute, mask)
        t5 = clock()
        texture = self._uncross(f, xyz, absolute)
        if timings is not None:
            timings.update(fringe=t1 - t0, unwrap=t2 - t1, marker=t3 - t2, anchor=t4 - t3, triangulate=t5 - t4,
                           texture=clock() - t5)
        dropped_components = max(reg.n_components - n_anchored, 0)
        pixels_dropped = n_other
        if found.found:
            if dropped_components:
                warnings.append(f"{dropped_components} unwrapped components ({pixels_dropped} px) can't be anchored "
                                "by the marker or to an anchored component and are left out")
            warnings.extend(self._contradiction_warning(c) for c in contradicted)
            if crosses is not None and crosses.n_conflicts:
                warnings.append(f"{crosses.n_conflicts} further marker crosses disagree with the fringe order the "
                                "links (or another cross) give their component: neither is trusted")
        else:
            warnings.append(found.reason)
        status = ScanStatus(ok=found.found and n_points > 0, marker_found=found.found, marker_pixel=found.pixel,
                            marker_score=found.score, fringe_offset=found.fringe_offset, n_points=n_points,
                            n_usable=f.n_valid, n_saturated=f.n_saturated, n_components=reg.n_components,
                            n_components_dropped=dropped_components, pixels_dropped=pixels_dropped,
                            n_rejected=reg.n_rejected,
                            n_marker_anchored=0 if crosses is None else crosses.n_marker_anchored,
                            n_contradicted=len(contradicted),
                            pixels_contradicted=sum(c.left_out for c in contradicted), warnings=tuple(warnings))
        if not found.found:
            return self._fail(status, texture, wrapped, MarkerNotFoundError, f"images: {found.reason}")
        return Scan(xyz=xyz, texture=texture, quality=quality, mask=mask, wrapped_phase=wrapped,
                    absolute_phase=absolute, status=status)

    def _anchor(self, f, reg, found: MarkerResult) -> _Anchoring:
        """The marker's component and the others anchored to it (links, further crosses), checked
        against the crosses (:meth:`_verify_anchors`), merged and their holes filled."""
        component = found.component if found.found else 0
        if not found.found or self.anchor_settings is None:
            return _Anchoring(found, component, 1 if found.found else 0, None, None, ())
        ws = self._workspace
        crosses = None
        if reg.n_components > 1:
            anchors = anchor_components(f.phi_pad, f.mod_pad, f.avg_pad, ws.valid_pad, reg.lab_pad, reg.ord_pad,
                                        reg.n_components, component, found.fringe_offset, self.ordering,
                                        self.shadow_side, self.anchor_settings, row_lo=reg.row_lo, row_hi=reg.row_hi)
            # the further crosses anchor the components they fall on (checked against the links)
            crosses = anchor_with_crosses(self.marker, self.phase_to_depth, f.phi_pad, f.mod_pad, f.avg_pad,
                                          ws.valid_pad, reg.lab_pad, reg.ord_pad, reg.n_components, anchors,
                                          component, found.gamma, self.ordering, self.shadow_side,
                                          self.anchor_settings, row_lo=reg.row_lo, row_hi=reg.row_hi)
            anchors = crosses.anchors
        else:
            anchors = _alone(component, found.fringe_offset)
        contradicted, refused = (), None
        if self.verify:
            check = self._verify_anchors(f, reg, anchors, found.gamma)
            anchors, contradicted, refused = check.anchors, check.contradicted, check.refused
            ws.qbin_pad[check.cut_pad] = 255  # no hole of a cut part: its order is what was refused
            if not anchors.anchored[component]:
                confirmed = int(check.evidence.confirmed[component])
                found = MarkerResult.not_found(
                    f"the marker's fringe order is contradicted: {int(check.evidence.absent[component])} crosses "
                    "are absent where it puts them on the marker's surface, " +
                    (f"{confirmed} confirmed, and no stricter unwrapping parts them" if confirmed else "none confirmed"))
                return _Anchoring(found, 0, 0, crosses, None, contradicted)
        self._fill(f, reg, anchors, component, refused)
        # the other surfaces (behind a shadow, via 1, or with a cross of their own) are folded into the
        # marker's component by the cloud kernel
        shift = _fold_shifts(anchors, component) if anchors.n_anchored > 1 else None
        return _Anchoring(found, component, anchors.n_anchored, crosses, shift, contradicted)

    def _fill(self, f, reg, anchors: ComponentAnchors, component: int, refused: np.ndarray | None) -> None:
        """The islands of the marker's surface merged into it, then every anchored component's holes filled."""
        ws = self._workspace
        anchored = anchors.anchored.copy()
        # islands of the marker's surface join it before the holes are filled (a hole between them is
        # inside one surface); components behind a shadow stay apart until after
        if reg.n_components > 1:
            merge_anchored(reg.lab_pad, reg.ord_pad, anchors, component, reg.row_lo, reg.row_hi, only_via=0)
            anchored[anchors.via == 0] = False
        near = ws.near_pad if self.unwrap_settings.cut_drop_radius > 0 else ws.drop_pad
        fill_holes(f.phi_pad, f.avg_pad, ws.qbin_pad, ws.valid_pad, ws.kr_pad, ws.kd_pad, near, reg.lab_pad,
                   reg.ord_pad, anchored, self.ordering, self.unwrap_settings.max_jump,
                   min_dn=self.anchor_settings.shadow_min_dn, component_sizes=reg.sizes,
                   scratch=(ws.nxt, ws.rest, ws.c_p), row_lo=reg.row_lo, row_hi=reg.row_hi,
                   offsets=anchors.offsets if reg.n_components > 1 else None, refused=refused)

    def _decode_geometric(self, f, warnings: list[str], timings, t0: float, t1: float, reg=None) -> Scan:
        """Fringe orders from the depth range's minimum phase map: pixel by pixel (``reg`` None, no
        unwrapping), or one per unwrapped component of ``reg``, by the vote of its pixels."""
        h, w = self._shape
        clock = time.perf_counter
        g = self.geometric
        ws = self._workspace
        phi = f.phi_pad[1:-1, 1:-1]
        usable = f.valid_pad[1:-1, 1:-1].view(bool) & g.usable
        with np.errstate(invalid="ignore"):
            k = np.rint((g.centre_phase - phi) * np.float32(1 / (2 * math.pi)))
            k = np.where(usable, k, 0).astype(np.int32)
            phase = phi + np.float32(2 * math.pi) * k
            inside = usable & (phase >= g.minimum_phase - g.margin) & (phase <= g.maximum_phase + g.margin)
        n_components = dropped_components = pixels_dropped = 0
        if reg is None:
            lab_pad, ord_pad = ws.lab_pad, ws.ord_pad
            lab_pad.fill(0)
            ord_pad.fill(0)
            lab_pad[1:-1, 1:-1] = usable
            ord_pad[1:-1, 1:-1] = k
        else:
            labels = reg.lab_pad[1:-1, 1:-1]
            orders = reg.ord_pad[1:-1, 1:-1]
            n_components = reg.n_components
            offset, anchored = _vote_offsets(labels, k - orders, inside, n_components)
            keep = (labels > 0) & anchored[np.maximum(labels, 0)]
            lab_pad = np.zeros((h + 2, w + 2), np.int32)
            ord_pad = np.zeros((h + 2, w + 2), np.int32)
            lab_pad[1:-1, 1:-1] = keep
            ord_pad[1:-1, 1:-1] = np.where(keep, orders + offset[np.maximum(labels, 0)], 0)
            dropped_components = int(n_components - anchored[1:].sum())
            pixels_dropped = int(((labels > 0) & ~keep).sum())
            if dropped_components:
                warnings.append(f"{dropped_components} unwrapped components ({pixels_dropped} px) have no clear "
                                f"fringe order from the depth range {g.slab.depth_range} mm and are left out")
        t2 = clock()
        xyz, absolute, wrapped, quality, mask, n_points, _ = self._triangulate(f, lab_pad, ord_pad)
        # pixel by pixel, points outside the depth range: their order can't be right (or they are not in
        # the volume); a component's points outside it are kept (its order is the one of its other points)
        with np.errstate(invalid="ignore"):
            outside = mask & ~((absolute >= g.minimum_phase - g.margin) & (absolute <= g.maximum_phase + g.margin))
        if reg is not None:
            outside[...] = False
        n_outside = int(outside.sum())
        if n_outside:
            xyz[outside] = np.nan
            absolute[outside] = np.nan
            quality[outside] = 0
            mask[outside] = False
            n_points -= n_outside
            warnings.append(f"{n_outside} pixels ({100 * n_outside / max(int(usable.sum()), 1):.1f}% of the usable) "
                            f"decode outside the depth range {g.slab.depth_range} mm ({g.slab.frame} frame) and are "
                            "left out")
        n_unusable = int((f.valid_pad[1:-1, 1:-1].view(bool) & ~g.usable).sum())
        if n_unusable:
            warnings.append(f"{n_unusable} usable pixels see more than one fringe of the depth range along their "
                            "ray and are left out")
        self._smooth(xyz, absolute, mask)
        t3 = clock()
        texture = self._uncross(f, xyz, absolute)
        if timings is not None:
            timings.update(fringe=t1 - t0, unwrap=t2 - t1, marker=0.0, triangulate=t3 - t2, texture=clock() - t3)
        status = ScanStatus(ok=n_points > 0, marker_found=False, n_points=int(n_points), n_usable=f.n_valid,
                            n_saturated=f.n_saturated, n_components=n_components,
                            n_components_dropped=dropped_components, pixels_dropped=pixels_dropped,
                            n_rejected=0 if reg is None else reg.n_rejected, warnings=tuple(warnings))
        if n_points == 0:
            return self._fail(status, texture, wrapped, DecodeError,
                              f"images: no pixel decodes inside the depth range {g.slab.depth_range} mm")
        return Scan(xyz=xyz, texture=texture, quality=quality, mask=mask, wrapped_phase=wrapped,
                    absolute_phase=absolute, status=status)
