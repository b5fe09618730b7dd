"""Recording, replay and import of the raw fringe stream (HDF5; layout in :mod:`rig.record.recording`)."""

from rig.record.recording import (
    FORMAT,
    FORMAT_VERSION,
    Recorder,
    Recording,
    RecordingError,
    RecordingFormatError,
    calibration_from_text,
    calibration_text,
    clear_write_flag,
)

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "Recorder",
    "Recording",
    "RecordingError",
    "RecordingFormatError",
    "calibration_text",
    "calibration_from_text",
    "clear_write_flag",
]
