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
from rig.record.repair import repair_recording
from rig.record.importers import import_bsc_hand, import_image_folder
from rig.record.replay import replay_frames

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
    "repair_recording",
    "replay_frames",
    "import_image_folder",
    "import_bsc_hand",
]
