"""The errors of recordings (:mod:`rig.record.recording`)."""

__all__ = ["RecordingError", "RecordingFormatError"]


class RecordingError(RuntimeError):
    """A recording that can't be written or read; the message names the file."""


class RecordingFormatError(RecordingError, ValueError):
    """A file that isn't a facetrack recording, or of a version this code doesn't read."""
