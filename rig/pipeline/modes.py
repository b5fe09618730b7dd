"""Where a session's frames come from.

A ``str`` enum: its values are the strings the JSON configurations, the command's flags,
the decoder process's configuration and the results files carry.
"""

from __future__ import annotations

import enum

__all__ = ["SourceMode"]


class SourceMode(enum.StrEnum):
    """The decoder process's source of camera frames."""

    #: the simulated rig looking at the simulated subject (the value, "live", is what status and results files carry)
    simulated = "live"
    #: the devices of a rig configuration (real, emulated, or its simulated backends)
    hardware = "hardware"
    #: the frames of a recording
    replay = "replay"
