"""Clocks for the simulated rig: simulated time for tests, real time for live use.

A clock tells the time in seconds and sleeps. The simulated devices only
ever look at time through their clock, so with :class:`SimulatedClock` a
test runs as fast as the rendering allows and gives the same timestamps on
every run. :class:`ClockKind` names the two in configurations and on the
command line, and :func:`make_clock` makes one from its name.
"""

from __future__ import annotations

import enum
import math
import time
from typing import Protocol, runtime_checkable

__all__ = ["Clock", "ClockKind", "SimulatedClock", "RealTimeClock", "make_clock"]


@runtime_checkable
class Clock(Protocol):
    def now(self) -> float:
        """Seconds since the clock's origin."""
        ...

    def sleep(self, seconds: float) -> None:
        """Wait ``seconds`` (>= 0)."""
        ...

    @property
    def is_simulated(self) -> bool:
        """True when nothing happens between calls unless the program does it (no other threads' time)."""
        ...


def _check_seconds(seconds: float) -> float:
    seconds = float(seconds)
    if not (seconds >= 0 and math.isfinite(seconds)):
        raise ValueError(f"seconds: expected a finite duration >= 0, got {seconds}")
    return seconds


class SimulatedClock:
    """Manual time: :meth:`sleep` (or :meth:`advance`) moves it forward at once.

    Parameters
    ----------
    start : float, s, the initial time.
    """

    def __init__(self, start: float = 0.0):
        self._t = float(start)

    @property
    def is_simulated(self) -> bool:
        return True

    def now(self) -> float:
        return self._t

    def sleep(self, seconds: float) -> None:
        self._t += _check_seconds(seconds)

    def advance(self, seconds: float) -> None:
        """Same as :meth:`sleep`."""
        self.sleep(seconds)


class RealTimeClock:
    """Wall-clock time (``time.monotonic``) from the moment the clock is made."""

    def __init__(self):
        self._origin = time.monotonic()

    @property
    def is_simulated(self) -> bool:
        return False

    def now(self) -> float:
        return time.monotonic() - self._origin

    def sleep(self, seconds: float) -> None:
        time.sleep(_check_seconds(seconds))


class ClockKind(enum.StrEnum):
    """Which clock the simulated rig runs on (its value is the name configurations and flags use)."""

    simulated = "simulated"  #: :class:`SimulatedClock`: as fast as rendering goes, the same timestamps every run
    realtime = "realtime"  #: :class:`RealTimeClock`: paced as the real rig (the projector's period)


def make_clock(clock: Clock | ClockKind | str | None = None) -> Clock:
    """A clock from its kind (``"simulated"``, ``"realtime"``); a Clock passes through, None is a new SimulatedClock.

    Raises
    ------
    ValueError
        ``clock`` names no :class:`ClockKind`.
    """
    if clock is None:
        return SimulatedClock()
    if isinstance(clock, Clock):
        return clock
    try:
        kind = ClockKind(clock)
    except ValueError:
        raise ValueError(f"clock: expected a Clock or one of {[k.value for k in ClockKind]}, got {clock!r}") from None
    return RealTimeClock() if kind is ClockKind.realtime else SimulatedClock()
