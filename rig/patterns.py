"""Phase-shifted sinusoidal fringe patterns and the absolute-phase marker.

A set of N >= 3 patterns (three by default) is projected in order. Pattern
``k`` at projector pixel ``(u, v)`` is::

    I_k = offset + modulation * m(u, v) * cos(Phi + delta_k)

with the absolute phase ``Phi = 2 pi * u / pitch`` for vertical fringes
(``2 pi * v / pitch`` for horizontal ones; pixel centres at integer
coordinates), the phase shifts ``delta_k`` of the specification, and
``m = 1`` except inside the marker, where ``m = marker.contrast``.

The marker (after Zhang & Huang's real-time system, which anchors the absolute
phase with a small cross) is a cross centred on a known projector pixel. It
lowers the fringe modulation but not the average intensity, so:

* the wrapped phase inside it stays unbiased (only its noise grows by
  ``1 / contrast``, over a few hundred pixels);
* the data modulation ``B / A`` drops by exactly ``contrast`` whatever the
  surface albedo and camera exposure, so it is found by a ratio test against
  its neighbourhood, searched along the epipolar line of its centre.

Further crosses of the same shape (``marker.extra_centers``; by default a
lattice of 32 over the whole projector frame, no two on one row or column, see
:func:`default_extra_centers`) give their absolute phase to the surfaces the
main one misses, and check the fringe order of every surface they fall on: the
decoder anchors the unwrapped component each one is found on
(:mod:`rig.decode.marker`) and tests every anchored one for the crosses its
order puts on it (:mod:`rig.decode.verify`). A specification whose marker
leaves ``extra_centers`` out gets the default lattice; ``extra_centers: []``
projects the main cross alone.

The specification is a JSON or YAML file whose keys are the fields of
:class:`PatternSpec` (all optional), for example::

    {"pitch": 24, "shifts": [-2.0944, 0.0, 2.0944], "orientation": "vertical",
     "width": 912, "height": 1140, "bit_depth": 8,
     "marker": {"center": [456, 570], "arm_length": 33, "arm_width": 5, "contrast": 0.5,
                "extra_centers": [[86, 33], [218, 67], [350, 100]]}}

``shifts`` are radians. ``marker: null`` projects no marker.

References
----------
S. Zhang, P. S. Huang, *High-resolution, real-time 3D shape acquisition*, IEEE
CVPR Workshops 2004 (three-step phase shifting, the marker).
"""

from __future__ import annotations

import enum
import math
from pathlib import Path
from typing import Annotated

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from rig.settings_file import read_mapping, validation_problems

__all__ = [
    "Orientation",
    "MarkerSpec",
    "PatternSpec",
    "PatternSpecError",
    "load_spec",
    "default_extra_centers",
    "fringe_patterns",
    "marker_mask",
    "pack_dlpc350",
    "unpack_dlpc350",
]


class PatternSpecError(ValueError):
    """A pattern specification that can't be used."""


class Orientation(str, enum.Enum):
    """Direction of the fringe lines on the projector."""

    vertical = "vertical"  #: vertical lines: the phase varies along projector columns (u)
    horizontal = "horizontal"  #: horizontal lines: the phase varies along projector rows (v)


class MarkerSpec(BaseModel):
    """A cross of lowered fringe modulation that anchors the absolute phase."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    center: tuple[float, float] = Field((456.0, 570.0), description=(
        "projector pixel (u, v) of the cross centre; in a PatternSpec it defaults to the projector's centre"))
    arm_length: Annotated[int, Field(ge=5, le=201, description="length of each bar, projector pixels (odd)")] = 33
    arm_width: Annotated[int, Field(ge=1, le=51, description="width of each bar, projector pixels (odd)")] = 5
    contrast: Annotated[float, Field(gt=0.1, lt=0.95, description="modulation inside the marker / outside")] = 0.5
    extra_centers: tuple[tuple[float, float], ...] | None = Field(None, description=(
        "projector pixels (u, v) of further crosses of the same shape, each anchoring the surface it falls "
        "on; in a PatternSpec None (the default) gives the default layout (default_extra_centers: a "
        "lattice over the whole projector frame), () the main cross alone"))


class PatternSpec(BaseModel):
    """One phase-shift set: geometry and levels of the projected fringes."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    width: Annotated[int, Field(gt=0, le=8192, description="projector width, pixels")] = 912
    height: Annotated[int, Field(gt=0, le=8192, description="projector height, pixels")] = 1140
    pitch: Annotated[float, Field(ge=3.0, description="fringe period, projector pixels")] = 24.0
    shifts: tuple[float, ...] = Field(
        (-2 * math.pi / 3, 0.0, 2 * math.pi / 3), description="phase shift of each pattern, radians, in order"
    )
    orientation: Orientation = Orientation.vertical
    bit_depth: Annotated[int, Field(ge=1, le=8, description="bits per pattern on the projector")] = 8
    offset: Annotated[float, Field(ge=0.0, le=1.0, description="average level, fraction of full scale")] = 0.5
    modulation: Annotated[float, Field(gt=0.0, le=0.5, description="fringe amplitude, fraction of full scale")] = 0.5
    marker: MarkerSpec | None = Field(default_factory=MarkerSpec)

    @model_validator(mode="before")
    @classmethod
    def _centre_marker(cls, data):
        """A marker without a centre sits at the projector's centre pixel; one without
        ``extra_centers`` gets the default layout of further crosses (:func:`default_extra_centers`)."""
        if not isinstance(data, dict):
            return data
        width = data.get("width", cls.model_fields["width"].default)
        height = data.get("height", cls.model_fields["height"].default)
        if not (isinstance(width, int) and isinstance(height, int)):
            return data
        marker = data.get("marker", {})
        if isinstance(marker, dict) and "center" not in marker:
            marker = {**marker, "center": (float(width // 2), float(height // 2))}
        if isinstance(marker, dict) and marker.get("extra_centers") is None:
            try:
                layout = default_extra_centers(marker["center"], marker.get("arm_length", 33), width, height,
                                               data.get("orientation", Orientation.vertical))
            except (TypeError, ValueError):
                layout = ()  # a malformed marker or orientation: its own field's validation says what is wrong
            marker = {**marker, "extra_centers": layout}
        elif isinstance(marker, MarkerSpec) and marker.extra_centers is None:
            try:
                layout = default_extra_centers(marker.center, marker.arm_length, width, height,
                                               data.get("orientation", Orientation.vertical))
            except ValueError:
                layout = ()  # a bad orientation: its own field's validation says so
            marker = marker.model_copy(update={"extra_centers": layout})
        if "marker" in data or marker != {}:
            data = {**data, "marker": marker}
        return data

    @model_validator(mode="after")
    def _check(self) -> "PatternSpec":
        if len(self.shifts) < 3:
            raise ValueError(f"shifts: expected at least 3 phase shifts, got {len(self.shifts)}")
        if np.linalg.matrix_rank(self.shift_matrix()) < 3:
            raise ValueError(f"shifts: {list(self.shifts)} don't determine the phase (need 3 distinct shifts mod 2 pi)")
        if self.offset - self.modulation < -1e-9 or self.offset + self.modulation > 1 + 1e-9:
            raise ValueError(
                f"offset, modulation: offset +- modulation must stay in [0, 1], got {self.offset} +- {self.modulation}"
            )
        if self.marker is not None:
            u, v = self.marker.center
            if not (0 <= u < self.width and 0 <= v < self.height):
                raise ValueError(f"marker.center: expected inside the {self.width}x{self.height} projector, got {(u, v)}")
            centres = self.marker_centers()
            for i, (u, v) in enumerate(centres[1:]):
                if not (0 <= u < self.width and 0 <= v < self.height):
                    raise ValueError(f"marker.extra_centers[{i}]: expected inside the {self.width}x{self.height} "
                                     f"projector, got {(u, v)}")
            gap = _MIN_CROSS_GAP * self.marker.arm_length
            for i, a in enumerate(centres):
                for j in range(i + 1, len(centres)):
                    b = centres[j]
                    if max(abs(a[0] - b[0]), abs(a[1] - b[1])) < gap:
                        first = "marker.center" if i == 0 else f"marker.extra_centers[{i - 1}]"
                        raise ValueError(f"marker.extra_centers[{j - 1}]: expected at least {gap:g} projector pixels "
                                         f"({_MIN_CROSS_GAP} arm lengths) from every other cross along u or v, got "
                                         f"{b} against {first} {a}")
        return self

    @property
    def n_patterns(self) -> int:
        return len(self.shifts)

    @property
    def n_periods(self) -> float:
        """Number of fringe periods across the projector."""
        extent = self.width if self.orientation is Orientation.vertical else self.height
        return extent / self.pitch

    def shift_matrix(self) -> np.ndarray:
        """(N, 3) float64 ``M`` with ``I = M @ [A, B cos(Phi), B sin(Phi)]``."""
        d = np.asarray(self.shifts, dtype=np.float64)
        return np.stack([np.ones_like(d), np.cos(d), -np.sin(d)], axis=1)

    def absolute_phase(self, coordinate):
        """Absolute phase (rad) of projector coordinate(s) along the fringe direction (pixels)."""
        return 2 * np.pi * np.asarray(coordinate, dtype=np.float64) / self.pitch

    def projector_coordinate(self, absolute_phase):
        """Projector column (vertical fringes) or row (horizontal) of an absolute phase, pixels."""
        return np.asarray(absolute_phase) * (self.pitch / (2 * np.pi))

    def marker_centers(self) -> tuple[tuple[float, float], ...]:
        """Projector pixels (u, v) of every cross: the main one first, then ``marker.extra_centers``
        (empty without a marker)."""
        if self.marker is None:
            return ()
        return (tuple(self.marker.center),) + tuple(tuple(c) for c in (self.marker.extra_centers or ()))

    def marker_absolute_phase(self) -> float:
        """Absolute phase at the marker centre, rad."""
        if self.marker is None:
            raise PatternSpecError("marker: the pattern specification has no marker")
        u, v = self.marker.center
        return float(self.absolute_phase(u if self.orientation is Orientation.vertical else v))


#: crosses stand at least this many arm lengths apart along u or v (the marker search tests each
#: one's footprint and a ring around it, which must not hold another)
_MIN_CROSS_GAP = 2
#: the default further crosses: a lattice of this many places over the projector's frame (one of
#: them, the middle one, is the main cross's), and the step of its permutation (coprime to it)
_LATTICE_SIZE = 33
_LATTICE_STEP = 5


def default_extra_centers(center, arm_length: int, width: int, height: int,
                          orientation: Orientation | str = Orientation.vertical) -> tuple[tuple[float, float], ...]:
    """The default further crosses of a marker centred at ``center`` (u, v), projector pixels.

    A lattice over the whole projector frame, whatever the rig and wherever the subject sits: a
    cross every ``1 / 33`` of the height, its column a permutation of the same ``1 / 33`` steps of
    the width (the ``i``-th row's column is ``(16 + 5 (i - 16)) mod 33`` steps), so that the crosses
    spread evenly in two dimensions and no two share a column or a row. A cross the decoder tests
    at a hypothesis a whole number of fringes off sits a whole number of periods away along the
    fringes' phase, on the same epipolar line: for a projector beside the camera (vertical fringes)
    a row, above or below it (horizontal fringes) a column. Since no two crosses share either, such
    a hypothesis never lands on another cross, and every surface in view larger than about a
    thirtieth of the frame holds one to anchor and check its fringe order (:mod:`rig.decode.verify`).
    The middle place is the main cross's; a place within ``_MIN_CROSS_GAP`` arm lengths of the main
    cross (when it is not at the centre), or whose cross would not fit inside the projector, is left
    out. ``orientation`` is accepted for the specification's validator: the lattice is the same for
    both.
    """
    Orientation(orientation)  # a bad orientation is the specification's error, raised here as there
    u0, v0 = (float(c) for c in center)
    n, k = _LATTICE_SIZE, _LATTICE_STEP
    middle = (n - 1) // 2
    margin = float(arm_length)
    out: list[tuple[float, float]] = []
    for i in range(n):
        if i == middle:
            continue
        s = (middle + (i - middle) * k) % n
        c = (float(round(margin + (width - 1 - 2 * margin) * s / (n - 1))),
             float(round(margin + (height - 1 - 2 * margin) * i / (n - 1))))
        fits = arm_length / 2 <= c[0] <= width - 1 - arm_length / 2 and arm_length / 2 <= c[1] <= height - 1 - arm_length / 2
        apart = all(max(abs(c[0] - o[0]), abs(c[1] - o[1])) >= _MIN_CROSS_GAP * arm_length for o in [(u0, v0), *out])
        if fits and apart:
            out.append(c)
    return tuple(out)


def load_spec(path: str | Path | None) -> PatternSpec:
    """Read a pattern specification (JSON or YAML); ``None`` gives the default."""
    if path is None:
        return PatternSpec()
    data = read_mapping(Path(path), "pattern specification", PatternSpecError)
    try:
        return PatternSpec.model_validate(data)
    except ValidationError as exc:
        raise PatternSpecError(f"pattern specification {path}: {validation_problems(exc)}") from exc


def marker_mask(spec: PatternSpec) -> np.ndarray:
    """(height, width) bool: the projector pixels inside the marker's crosses (all of them)."""
    mask = np.zeros((spec.height, spec.width), dtype=bool)
    if spec.marker is None:
        return mask
    m = spec.marker
    u, v = np.arange(spec.width), np.arange(spec.height)
    half_len, half_w = m.arm_length / 2, m.arm_width / 2
    for cu, cv in spec.marker_centers():
        du = np.abs(u - cu)[None, :]
        dv = np.abs(v - cv)[:, None]
        mask |= (du < half_len) & (dv < half_w)
        mask |= (dv < half_len) & (du < half_w)
    return mask


def fringe_patterns(spec: PatternSpec) -> np.ndarray:
    """The projector images of one set.

    Returns
    -------
    (N, height, width) uint8
        8-bit images in projection order; with ``bit_depth < 8`` the levels are
        quantized to ``2**bit_depth`` steps and scaled back to 0..255.
    """
    coord = np.arange(spec.width if spec.orientation is Orientation.vertical else spec.height)
    phase = spec.absolute_phase(coord)
    amplitude = np.where(marker_mask(spec), spec.modulation * (spec.marker.contrast if spec.marker else 1.0),
                         spec.modulation)
    levels = 2**spec.bit_depth - 1
    out = np.empty((spec.n_patterns, spec.height, spec.width), dtype=np.uint8)
    for k, delta in enumerate(spec.shifts):
        wave = np.cos(phase + delta)
        wave = wave[None, :] if spec.orientation is Orientation.vertical else wave[:, None]
        level = np.clip(np.rint((spec.offset + amplitude * wave) * levels), 0, levels)
        out[k] = np.rint(level * (255 / levels)).astype(np.uint8)
    return out


# The DLPC350 shows a 24-bit frame as bit planes G0-G7, R0-R7, B0-B7: an 8-bit
# pattern sequence takes green, then red, then blue (DLPU010, pattern LUT).
_DLPC350_CHANNEL_ORDER = (1, 0, 2)  # pattern k -> RGB channel index


def pack_dlpc350(patterns) -> np.ndarray:
    """Pack three 8-bit patterns into one 24-bit RGB frame in DLPC350 bit-plane order.

    Parameters
    ----------
    patterns : (3, H, W) uint8, in projection order.

    Returns
    -------
    (H, W, 3) uint8, RGB: green holds pattern 0, red pattern 1, blue pattern 2.
    """
    patterns = np.asarray(patterns)
    if patterns.ndim != 3 or patterns.shape[0] != 3 or patterns.dtype != np.uint8:
        raise ValueError(f"patterns: expected (3, H, W) uint8, got {patterns.shape} {patterns.dtype}")
    frame = np.empty(patterns.shape[1:] + (3,), dtype=np.uint8)
    for k, channel in enumerate(_DLPC350_CHANNEL_ORDER):
        frame[..., channel] = patterns[k]
    return frame


def unpack_dlpc350(frame) -> np.ndarray:
    """Inverse of :func:`pack_dlpc350`: (H, W, 3) RGB uint8 -> (3, H, W) uint8 in projection order."""
    frame = np.asarray(frame)
    if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
        raise ValueError(f"frame: expected (H, W, 3) uint8, got {frame.shape} {frame.dtype}")
    return np.stack([frame[..., c] for c in _DLPC350_CHANNEL_ORDER])
