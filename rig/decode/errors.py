"""Errors of the decoder."""

from __future__ import annotations

__all__ = ["DecodeError", "MarkerNotFoundError"]


class DecodeError(ValueError):
    """Camera images (or decoder settings) that can't give a scan: the message says why."""


class MarkerNotFoundError(DecodeError):
    """The absolute-phase marker was not found, so no absolute phase (and no point cloud) exists."""
