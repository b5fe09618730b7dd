"""Offline replay: a recording's frames fed down the same path as live capture.

:func:`replay_frames` yields the recorded :class:`rig.devices.Frame` objects
(same images, trigger indices, timestamps and pattern indices as the camera
delivered), as fast as they can be read or paced at the recorded timing, so a
:class:`rig.capture.SetAssembler` and a decoder give the same scans as they
did live.
"""

from __future__ import annotations

import math
import os
from typing import Iterator

from rig.devices import Frame
from rig.record.recording import Recording
from rig.sim.clock import Clock, RealTimeClock

__all__ = ["replay_frames"]


def replay_frames(recording: Recording | str | os.PathLike, realtime: bool = False, clock: Clock | None = None, *,
                  start: int = 0, stop: int | None = None, speed: float = 1.0) -> Iterator[Frame]:
    """The frames of a recording, in file order.

    A truncated recording is refused here, at the call, not at the first frame: its missing frames
    would otherwise be lost without a word (``rig recording repair`` rewrites it with its whole frames).

    Parameters
    ----------
    recording : an open Recording, or the path of one (opened and closed here).
    realtime : False: as fast as possible; True: frame ``i`` is yielded no earlier than
        ``(timestamp[i] - timestamp[start]) / speed`` after the first one, on ``clock``.
    clock : Clock for the pacing (default a RealTimeClock; a SimulatedClock in tests).
    start, stop : rows of the file to replay (``stop`` exclusive, default the end).
    speed : float > 0, playback speed of the realtime mode (2 = twice as fast).

    Yields
    ------
    Frame, with the recorded image (read-only), trigger index, timestamp, exposure and pattern index.

    Raises
    ------
    RecordingError
        The recording can't be opened, or is truncated (:meth:`Recording.require_whole`).
    """
    if not (speed > 0 and math.isfinite(speed)):
        raise ValueError(f"speed: expected a positive finite factor, got {speed}")
    if clock is not None and not isinstance(clock, Clock):
        raise TypeError(f"clock: expected a Clock (now(), sleep()), got {type(clock).__name__}")
    if not isinstance(recording, Recording):
        opened = Recording.open(recording)
        try:
            opened.require_whole()
        except BaseException:
            opened.close()
            raise
        return _closing(opened, _frames(opened, realtime, clock, start, stop, speed))
    recording.require_whole()
    return _frames(recording, realtime, clock, start, stop, speed)


def _closing(recording: Recording, frames: Iterator[Frame]) -> Iterator[Frame]:
    with recording:
        yield from frames


def _frames(recording: Recording, realtime: bool, clock: Clock | None, start: int, stop: int | None,
            speed: float) -> Iterator[Frame]:
    if not realtime:
        yield from recording.iter_frames(start, stop)
        return
    clock = RealTimeClock() if clock is None else clock
    origin = None
    for frame in recording.iter_frames(start, stop):
        if origin is None:
            origin = (clock.now(), frame.timestamp)
        due = origin[0] + (frame.timestamp - origin[1]) / speed
        wait = due - clock.now()
        if wait > 0:
            clock.sleep(wait)
        yield frame
