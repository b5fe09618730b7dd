"""The capture loop: projector and camera driven together, frames grouped into phase-shift sets.

- :mod:`rig.capture.assembler`: :class:`SetAssembler` groups frames by trigger index
  ("set" and "sliding" modes) into :class:`PhaseSet` objects and counts drops,
  duplicates and reordering in :class:`CaptureStats`;
- :mod:`rig.capture.loop`: :class:`CaptureLoop` configures, starts and stops the
  devices and reads frames through an assembler, bringing back a projector that stopped
  answering (:class:`Outage`).
"""

from rig.capture.assembler import AssemblerMode, CaptureStats, PhaseSet, SetAssembler, frames_for_sets
from rig.capture.loop import CaptureLoop, CaptureStep, Outage

__all__ = ["PhaseSet", "CaptureStats", "SetAssembler", "AssemblerMode", "frames_for_sets", "CaptureLoop",
           "CaptureStep", "Outage"]
