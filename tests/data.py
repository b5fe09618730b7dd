"""The real data the tests read from ``$FACETRACK_DATA`` (``../shared/data``), or a skip that says why not."""

from __future__ import annotations

import os
from pathlib import Path

import pytest


def data_path(*required: str) -> Path:
    """The data folder ``$FACETRACK_DATA``, holding each of ``required`` (paths relative to it, a folder's
    ending in ``/``); skips the test, naming what is missing, without them."""
    root = os.environ.get("FACETRACK_DATA")
    if not root:
        pytest.skip("FACETRACK_DATA is not set: no real captured data")
    base = Path(root)
    missing = [r for r in required if not ((base / r).is_dir() if r.endswith("/") else (base / r).is_file())]
    if missing:
        pytest.skip(f"FACETRACK_DATA={root} has no {' and no '.join(missing)}")
    return base


def ict_head_path() -> Path:
    """The ICT-FaceKit head model, ``$FACETRACK_DATA/ict-facekit/ict_head.npz``; skips the test without it."""
    return data_path("ict-facekit/ict_head.npz") / "ict-facekit" / "ict_head.npz"
