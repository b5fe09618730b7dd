"""The real data the tests read from ``$FACETRACK_DATA`` (``../shared/data``), or a skip that says why not."""

from __future__ import annotations

import os
from pathlib import Path

import pytest


def ict_head_path() -> Path:
    """The ICT-FaceKit head model, ``$FACETRACK_DATA/ict-facekit/ict_head.npz``; skips the test without it."""
    root = os.environ.get("FACETRACK_DATA")
    if not root:
        pytest.skip("FACETRACK_DATA is not set: no ICT-FaceKit head model")
    path = Path(root) / "ict-facekit" / "ict_head.npz"
    if not path.is_file():
        pytest.skip(f"FACETRACK_DATA={root} has no ict-facekit/ict_head.npz")
    return path
