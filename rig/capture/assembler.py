"""Grouping camera frames into phase-shift sets by trigger index, never by arrival order.

The projector sends one trigger pulse per pattern and the camera counts the
pulses it received since it started (:attr:`rig.devices.Frame.trigger_index`,
dropped ones included). With the camera armed before the projector starts,
frame ``t`` shows pattern ``p = t % n_patterns``, so the trigger index alone
says which set a frame belongs to and which phase shift it carries:

``"set"`` mode
    one set per pattern cycle: set ``s`` is the frames ``s*n .. s*n + n - 1``
    (one 3D frame per set, at ``rate / n``).
``"sliding"`` mode
    every frame ``t`` ends a window of the ``window`` frames ``t - window + 1 .. t``
    (one 3D frame per camera frame); the window may be shorter than the cycle
    (three frames of a looping four-step sequence, as in the bsc-hand captures).

A set's images are put in projection order (sorted by pattern index), each
with its phase shift, so a decoder built for the pattern specification takes
them as they are when the window covers the whole cycle.

Frames may arrive out of order by fewer than ``max_pending`` trigger indices:
a missing index is given up (counted as dropped) once a frame ``max_pending``
indices later has arrived, and every set that needed it is dropped
(``incomplete_sets``). A frame that comes after it was given up is ``late``
and discarded; a second frame with a trigger index already received is a
duplicate and discarded (the first one counts). Sets come out in increasing
index, each exactly once, and a set never holds a frame of another cycle or
window, or two frames of one pattern.
"""

from __future__ import annotations

import enum
from dataclasses import asdict, dataclass
from typing import Sequence

import numpy as np

from rig.devices import Frame

__all__ = ["PhaseSet", "CaptureStats", "SetAssembler", "AssemblerMode", "frames_for_sets"]


class AssemblerMode(str, enum.Enum):
    """How frames are grouped into sets (the value is the name configurations and flags use)."""

    set = "set"  #: one set per pattern cycle
    sliding = "sliding"  #: a set for every frame: the last ``window`` frames


@dataclass(frozen=True, eq=False)
class PhaseSet:
    """The camera images of one phase-shift set, in projection order.

    Attributes
    ----------
    index : int; ``trigger_index // n_patterns`` in "set" mode, the newest frame's
        trigger index in "sliding" mode.
    images : (N, H, W) uint8 (the camera's dtype), read-only, sorted by pattern index.
    trigger_indices : (N,) int64, the frames' trigger indices, same order.
    timestamps : (N,) float64, s, exposure starts (device clock), same order.
    shifts : (N,) float64, rad, the phase shift of each image (facetrack's convention
        ``I = A + B cos(Phi + delta)``), same order.
    time : float, s, the mean of ``timestamps``.
    pattern_indices : (N,) int64, pattern of each image (``trigger_index % n_patterns``).
    """

    index: int
    images: np.ndarray
    trigger_indices: np.ndarray
    timestamps: np.ndarray
    shifts: np.ndarray
    time: float
    pattern_indices: np.ndarray

    @property
    def n_images(self) -> int:
        return int(self.images.shape[0])

    @property
    def newest_timestamp(self) -> float:
        """s, the exposure start of the last frame taken (the set is complete after its exposure)."""
        return float(self.timestamps.max())


@dataclass
class CaptureStats:
    """Counters of a frame stream (mutable; :meth:`as_dict` for status reports).

    Attributes
    ----------
    frames : frames accepted (duplicates and late frames not counted).
    sets : sets emitted.
    dropped : trigger indices given up (never arrived within the reordering window,
        late frames included).
    duplicated : frames with a trigger index already received (discarded).
    out_of_order : accepted frames that came after a frame with a higher trigger index.
    late : frames that came after their trigger index was given up (discarded;
        their index is also in ``dropped``).
    incomplete_sets : sets dropped because a frame was missing.
    pattern_mismatch : frames whose reported ``pattern_index`` contradicts their trigger
        index (the camera's count and the projector's sequence are out of step);
        discarded, and their index counts as dropped.
    """

    frames: int = 0
    sets: int = 0
    dropped: int = 0
    duplicated: int = 0
    out_of_order: int = 0
    late: int = 0
    incomplete_sets: int = 0
    pattern_mismatch: int = 0

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


def _positive_int(name: str, value, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name}: expected an integer >= {minimum}, got {value!r}")
    return int(value)


class SetAssembler:
    """Group frames into phase-shift sets by trigger index (pure: no devices, no clock).

    Parameters
    ----------
    n_patterns : int >= 3, patterns in the projector's cycle.
    shifts : (n_patterns,) float, rad, the phase shift of each pattern (``PatternSpec.shifts``).
    mode : AssemblerMode or its name: "set" (one set per cycle) or "sliding" (a set for every frame,
        of the last ``window``).
    window : int, frames per set (default ``n_patterns``); "sliding" only, 3 <= window <= n_patterns.
    max_pending : int >= 1, reordering tolerance: a missing trigger index is given up once a
        frame ``max_pending`` indices later has arrived.
    first_index : int or None; the first trigger index of the stream (0 for a camera counted from
        its start); None takes the first frame's. Frames before it are late.
    check_pattern_index : bool; discard frames whose ``pattern_index`` (when the backend knows it,
        >= 0) isn't ``trigger_index % n_patterns``.

    Examples
    --------
    >>> import numpy as np
    >>> from rig.devices import Frame
    >>> a = SetAssembler(3, (-2.0944, 0.0, 2.0944))
    >>> frames = [Frame(np.zeros((2, 2), np.uint8), t, t / 120, 8000.0) for t in (1, 0, 2, 3)]
    >>> [s.trigger_indices.tolist() for f in frames for s in a.push(f)]
    [[0, 1, 2]]
    >>> a.stats.out_of_order
    1
    """

    def __init__(self, n_patterns: int, shifts: Sequence[float], mode: AssemblerMode | str = AssemblerMode.set, *,
                 window: int | None = None, max_pending: int = 4, first_index: int | None = 0,
                 check_pattern_index: bool = True):
        n = _positive_int("n_patterns", n_patterns, 3)
        s = np.asarray(shifts, dtype=np.float64)
        if s.shape != (n,) or not np.all(np.isfinite(s)):
            raise ValueError(f"shifts: expected {n} finite phase shifts (rad), one per pattern, got {np.asarray(shifts).tolist()}")
        try:
            mode = AssemblerMode(mode)
        except ValueError:
            raise ValueError(f"mode: expected 'set' or 'sliding', got {mode!r}") from None
        if window is None:
            window = n
        window = _positive_int("window", window, 3)
        if window > n:
            raise ValueError(f"window: expected at most n_patterns ({n}) frames, got {window}")
        if mode is AssemblerMode.set and window != n:
            raise ValueError(f"window: 'set' mode takes whole cycles of {n} frames, got window {window}; "
                             "use mode='sliding' for shorter windows")
        self.n_patterns = n
        self.shifts = s
        self.shifts.setflags(write=False)
        self.mode = mode
        self.window = window
        self.max_pending = _positive_int("max_pending", max_pending, 1)
        if first_index is not None:
            first_index = _positive_int("first_index", first_index, 0)
        self.check_pattern_index = bool(check_pattern_index)
        self.stats = CaptureStats()
        self._first = first_index
        self._frames: dict[int, Frame] = {}
        self._seen: set[int] = set()
        self._history = max(64, 4 * (self.max_pending + window))
        self._shape: tuple[tuple[int, ...], np.dtype] | None = None
        self._high = -1
        self._decided = 0
        self._next_group = 0
        if first_index is not None:
            self._start(first_index)

    # -- groups: a "set" group g is frames g*n .. g*n+n-1; a "sliding" group g is frames g-w+1 .. g

    def _start(self, first: int) -> None:
        self._first = first
        self._decided = first
        self._high = first - 1
        self._next_group = first // self.n_patterns if self.mode is AssemblerMode.set else first + self.window - 1

    def _group_range(self, g: int) -> tuple[int, int]:
        if self.mode is AssemblerMode.set:
            return g * self.n_patterns, (g + 1) * self.n_patterns
        return g - self.window + 1, g + 1

    def _groups_below(self, limit: int) -> int:
        """First group that has an index >= limit (all groups before it lie below ``limit``)."""
        return limit // self.n_patterns if self.mode is AssemblerMode.set else limit

    @property
    def pending(self) -> int:
        """Frames held, waiting for the rest of their set."""
        return len(self._frames)

    def push(self, frame: Frame) -> list[PhaseSet]:
        """Take one frame; return the sets it completed (possibly none), in increasing index.

        Raises
        ------
        TypeError, ValueError
            ``frame`` isn't a Frame, has a negative trigger index, or an image of another shape or
            dtype than the first frame's.
        """
        if not isinstance(frame, Frame):
            raise TypeError(f"frame: expected a rig.devices.Frame, got {type(frame).__name__}")
        t = frame.trigger_index
        if isinstance(t, bool) or not isinstance(t, (int, np.integer)) or t < 0:
            raise ValueError(f"frame.trigger_index: expected an integer >= 0, got {t!r}")
        t = int(t)
        image = frame.image
        if not isinstance(image, np.ndarray) or image.ndim != 2:
            raise ValueError(f"frame.image: expected a (H, W) array, got "
                             f"{getattr(image, 'shape', type(image).__name__)}")
        if self._shape is None:
            self._shape = (image.shape, image.dtype)
        elif (image.shape, image.dtype) != self._shape:
            raise ValueError(f"frame.image: expected {self._shape[0]} {self._shape[1]} like the first frame, "
                             f"got {image.shape} {image.dtype} (trigger index {t})")
        if self._first is None:
            self._start(t)
        st = self.stats
        if t in self._seen:
            st.duplicated += 1
            return []
        if t < self._decided:
            st.late += 1
            return []
        if self.check_pattern_index and frame.pattern_index >= 0 and frame.pattern_index != t % self.n_patterns:
            st.pattern_mismatch += 1
            return []
        st.frames += 1
        if t < self._high:
            st.out_of_order += 1
        self._seen.add(t)
        self._frames[t] = frame
        self._high = max(self._high, t)
        self._decide(self._high - self.max_pending + 1)
        return self._emit()

    def finish(self) -> list[PhaseSet]:
        """End of the stream: give up every missing index up to the newest frame and emit what completes.

        A last set that the stream ended in the middle of is neither emitted nor counted.
        """
        if self._first is None:
            return []
        self._decide(self._high + 1)
        return self._emit()

    def _decide(self, limit: int) -> None:
        """Every index below ``limit`` is now received or lost (lost ones counted as dropped)."""
        if limit <= self._decided:
            return
        received = sum(1 for i in self._seen if self._decided <= i < limit)
        self.stats.dropped += (limit - self._decided) - received
        self._decided = limit
        if len(self._seen) > 2 * self._history:
            floor = self._decided - self._history
            self._seen = {i for i in self._seen if i >= floor}

    def _emit(self) -> list[PhaseSet]:
        out: list[PhaseSet] = []
        frames = self._frames
        while True:
            g = self._next_group
            lo, hi = self._group_range(g)
            if all(i in frames for i in range(lo, hi)):
                out.append(self._make_set(g, lo, hi))
                self._next_group = g + 1
                continue
            if lo < self._first or any(i < self._decided and i not in frames for i in range(lo, hi)):
                # this group can't complete; skip every later one that lies wholly below what's decided
                # and holds no frame, at once (a long gap costs no loop per group)
                oldest = min(frames) if frames else self._decided
                skip_to = max(g + 1, self._groups_below(min(oldest, self._decided)))
                self.stats.incomplete_sets += skip_to - g
                self._next_group = skip_to
                continue
            break
        lo, _ = self._group_range(self._next_group)
        for i in [i for i in frames if i < lo]:
            del frames[i]
        self.stats.sets += len(out)
        return out

    def _make_set(self, g: int, lo: int, hi: int) -> PhaseSet:
        n = self.n_patterns
        order = sorted(range(lo, hi), key=lambda i: i % n)
        frames = [self._frames[i] for i in order]
        images = np.stack([f.image for f in frames])
        patterns = np.array([i % n for i in order], dtype=np.int64)
        timestamps = np.array([f.timestamp for f in frames], dtype=np.float64)
        arrays = dict(images=images, trigger_indices=np.array(order, dtype=np.int64), timestamps=timestamps,
                      shifts=self.shifts[patterns].copy(), pattern_indices=patterns)
        for a in arrays.values():
            a.setflags(write=False)
        return PhaseSet(index=g, time=float(timestamps.mean()), **arrays)


def frames_for_sets(n_sets: int | None, n_patterns: int, mode: AssemblerMode | str) -> int | None:
    """Camera frames that give ``n_sets`` sets (None for None): ``n_sets * n_patterns`` in "set" mode,
    ``n_sets + n_patterns - 1`` in "sliding" mode, where every frame after the first cycle ends a set."""
    if n_sets is None:
        return None
    return n_sets * n_patterns if mode == AssemblerMode.set else n_sets + n_patterns - 1
