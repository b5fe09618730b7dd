"""The simulated source's subject: built from its description, and the truth a session of it is measured against.

A session on the simulated rig (or a configuration's simulated backends, or a recording of either)
names its subject by a small JSON-able description (:data:`rig.sim.sequence.SUBJECT_DEFAULTS`:
``{"kind": "smile", "n_frames": 120, "seed": 0, ...}``), which the decoder process gets and the
recording keeps. :class:`SimulatedSubject` is the one place runtime code turns it into the subject:
the scene the simulated camera renders, the first frame's landmarks where the scan has points, and
the skin markers' true positions at the sets' times.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from rig.sim.sequence import SequenceScene, subject_scene
from rig.sim.subject import landmarks_on_scan

__all__ = ["SimulatedSubject"]


class SimulatedSubject:
    """The simulated subject of a description (the defaults: a smile under head motion).

    Parameters
    ----------
    description : mapping with any of :data:`rig.sim.sequence.SUBJECT_DEFAULTS`, or None

    Raises
    ------
    ValueError
        A key that isn't one of the description's.
    """

    def __init__(self, description: Mapping | None = None):
        self.scene: SequenceScene = subject_scene(dict(description or {}))

    @property
    def description(self) -> dict:
        """The completed description (the defaults filled in), JSON-able."""
        return self.scene.description

    @property
    def marker_names(self) -> tuple:
        """The skin markers' names, in the order of :meth:`markers_at`."""
        return self.scene.marker_names

    def landmarks_on_scan(self, t: float, xyz: np.ndarray, max_distance_mm: float = 2.0) -> dict[int, list[float]]:
        """The true iBUG-68 landmarks at time ``t`` (s) that the scan has a point at, camera frame, mm.

        Parameters
        ----------
        t : float, s, rig-clock time (a set's mid-exposure time)
        xyz : (H, W, 3) or (N, 3) float, mm, the scan, NaN where invalid
        max_distance_mm : float, mm, a landmark farther from every scan point is left out
        """
        return landmarks_on_scan(self.scene.landmarks_at(t), xyz, max_distance_mm)

    def markers_at(self, times) -> np.ndarray:
        """(T, M, 3) float64, mm, camera frame: the true skin markers at each of ``times`` (s)."""
        rows = [self.scene.markers_at(float(t)) for t in times]
        return np.stack(rows) if rows else np.zeros((0, len(self.marker_names), 3))
