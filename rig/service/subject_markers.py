"""The simulated subject of a recording, and its skin markers added to the results of tracking it.

The service's runs (a live session, a replay, a batch) add them, so that the dashboard can show the
markers' error against their true paths.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

__all__ = ["subject_of_recording", "add_subject_markers"]


def subject_of_recording(path: Path) -> dict | None:
    """The simulated subject a recording was made of (its ``rig_settings`` attribute), or None."""
    import h5py

    try:
        with h5py.File(path, "r", locking=False) as f:
            text = f.attrs.get("rig_settings")
    except OSError:
        return None
    if isinstance(text, bytes):
        text = text.decode()
    try:
        settings = json.loads(text) if isinstance(text, str) else {}
    except ValueError:
        return None
    subject = settings.get("subject") if isinstance(settings, dict) else None
    return dict(subject) if isinstance(subject, dict) and settings.get("source", "simulated") == "simulated" else None


def add_subject_markers(results_path: str | Path, subject: dict) -> int:
    """Add the simulated subject's skin markers to a results file; returns the frames marked.

    The markers are attached to the tracked mesh in its first good frame (the closest point on its
    triangles to each true marker, as :mod:`tracker.evaluate` does) and carried by those
    barycentric coordinates to every frame: ``/markers`` (T, M, 3) float32 mm, NaN for failed
    frames; ``/marker_truth`` (T, M, 3) float32, the subject's true markers at each set's time
    (``/set_time``); attribute ``marker_names`` (JSON list).
    """
    import h5py

    from rig.pipeline.simulated import SimulatedSubject
    from tracker.evaluate import attach_markers, marker_positions

    with h5py.File(results_path, "a") as f:
        if "vertices" not in f or "faces" not in f or f["vertices"].shape[0] == 0:
            return 0
        vertices = f["vertices"][()]
        faces = f["faces"][()].astype(np.int64)
        times = f["set_time"][()] if "set_time" in f else None
        if times is None:
            return 0
        truth_of = SimulatedSubject(subject)
        truth = truth_of.markers_at(times).astype(np.float32)
        good = np.flatnonzero(np.isfinite(vertices).all(axis=(1, 2)))
        if good.size == 0:
            return 0
        attachment = attach_markers(vertices[good[0]].astype(np.float64), faces, truth[good[0]].astype(np.float64))
        tracked = np.full(truth.shape, np.nan, np.float32)
        for k in good:
            tracked[k] = marker_positions(vertices[k], faces, attachment)
        for name, data in (("markers", tracked), ("marker_truth", truth)):
            if name in f:
                del f[name]
            f.create_dataset(name, data=data)
        f.attrs["marker_names"] = json.dumps(list(truth_of.marker_names))
        return int(len(times))
