"""The first frame's landmarks file, as ``tracker track --landmarks`` and ``rig serve --landmarks`` take it.

A JSON object: iBUG-68 number (1..68, as a string) -> ``[x, y, z]`` in mm, in the scan's (camera) frame.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

__all__ = ["read_landmarks"]


def read_landmarks(path: str | os.PathLike) -> dict[int, list[float]]:
    """Landmarks from the JSON file ``path``: iBUG number -> [x, y, z] mm.

    Raises
    ------
    ValueError
        A missing or unreadable file, or content that isn't such an object; the message names the
        file and the entry.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError as exc:
        raise ValueError(f"landmarks {path}: no such file") from exc
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"landmarks {path}: can't read it as JSON ({exc})") from exc
    if not isinstance(data, dict):
        raise ValueError(f"landmarks {path}: expected an object iBUG number -> [x, y, z] mm, got {type(data).__name__}")
    out = {}
    for key, value in data.items():
        try:
            number = int(key)
        except ValueError:
            number = None
        if number is None or not 1 <= number <= 68:
            raise ValueError(f"landmarks {path}: expected iBUG numbers 1..68 as keys, got {key!r}")
        try:
            xyz = [float(c) for c in value]
        except (TypeError, ValueError):
            xyz = []
        if len(xyz) != 3 or not all(math.isfinite(c) for c in xyz):
            raise ValueError(f"landmarks {path}: {key}: expected [x, y, z] in mm (3 finite numbers), got {value!r}")
        out[number] = xyz
    return out
