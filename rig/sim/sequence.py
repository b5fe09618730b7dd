"""A simulated subject for the live rig: a synthetic expression sequence played in time.

:class:`SequenceScene` is a :class:`rig.sim.scenes.Scene` whose ``mesh_at(t)``
follows a :class:`rig.sim.subject.SyntheticSequence` (a smile, by default)
at ``frame_rate`` sequence frames per second: at time ``t`` the subject is
between frames ``floor(f)`` and ``floor(f) + 1`` of the sequence, ``f = (t - start_time) * frame_rate``,
its vertices linearly interpolated (so within a phase-shift set the face
moves, as a real one does). The true marker positions and landmarks at any
time come the same way (markers are barycentric points of the mesh, so they
interpolate exactly with it), for marker-error evaluation of a live session
(:mod:`tracker.evaluate`). Past the last frame the subject holds still.

:func:`subject_scene` builds one from a small JSON-able description
(``{"kind": "smile", "n_frames": 40, "seed": 0, "frame_rate": 40.0, ...}``),
which is how the decoder process gets it and how a recording remembers it.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from typing import Mapping

import numpy as np

from rig.sim.scenes import Mesh
from rig.sim.subject import make_sequence

__all__ = ["SequenceScene", "subject_scene", "SUBJECT_DEFAULTS"]

#: defaults of a subject description (see :func:`subject_scene`)
SUBJECT_DEFAULTS = {"kind": "smile", "n_frames": 120, "seed": 0, "frame_rate": 40.0, "period_frames": 40,
                    "start_time": 0.0, "head_motion": True, "resolution_mm": 1.0}


class SequenceScene:
    """A synthetic sequence played at ``frame_rate`` frames per second (a Scene).

    Parameters
    ----------
    sequence : rig.sim.subject.SyntheticSequence
    frame_rate : float, sequence frames per second (40: one frame per 3D frame of a 120 Hz, 3-step rig)
    start_time : float, s, rig-clock time of the sequence's frame 0
    description : optional mapping kept as :attr:`description` (what :func:`subject_scene` was given)
    """

    def __init__(self, sequence, frame_rate: float = 40.0, start_time: float = 0.0, description: Mapping | None = None):
        if not hasattr(sequence, "vertices") or not hasattr(sequence, "n_frames"):
            raise TypeError(f"sequence: expected a SyntheticSequence, got {type(sequence).__name__}")
        if not (frame_rate > 0 and math.isfinite(frame_rate)):
            raise ValueError(f"frame_rate: expected a positive rate in frames/s, got {frame_rate}")
        self.sequence = sequence
        self.frame_rate = float(frame_rate)
        self.start_time = float(start_time)
        self.description = dict(description or {})
        self._faces = np.asarray(sequence.face.faces)
        self._albedo = np.asarray(sequence.skin_albedo)
        self._cache: OrderedDict[int, np.ndarray] = OrderedDict()
        self._mesh_t: float | None = None
        self._mesh: Mesh | None = None

    def _frame_vertices(self, k: int) -> np.ndarray:
        v = self._cache.get(k)
        if v is None:
            v = self.sequence.vertices(k)
            self._cache[k] = v
            while len(self._cache) > 4:
                self._cache.popitem(last=False)
        return v

    def _position(self, t: float) -> tuple[int, int, float]:
        f = (float(t) - self.start_time) * self.frame_rate
        last = self.sequence.n_frames - 1
        f = min(max(f, 0.0), float(last))
        k0 = int(math.floor(f))
        k1 = min(k0 + 1, last)
        return k0, k1, f - k0

    def frame_at(self, t: float) -> float:
        """The (fractional) sequence frame shown at time ``t``."""
        k0, _, w = self._position(t)
        return k0 + w

    def vertices_at(self, t: float) -> np.ndarray:
        """(V, 3) float64, mm, camera frame: the subject at time ``t``."""
        k0, k1, w = self._position(t)
        v0 = self._frame_vertices(k0)
        if w == 0.0 or k1 == k0:
            return v0
        return (1.0 - w) * v0 + w * self._frame_vertices(k1)

    def mesh_at(self, t: float) -> Mesh:
        if self._mesh_t != t:
            self._mesh = Mesh(self.vertices_at(t), self._faces, self._albedo)
            self._mesh_t = t
        return self._mesh

    def markers_at(self, t: float) -> np.ndarray:
        """(M, 3) float64, mm: the true skin markers (``sequence.marker_names``) at time ``t``."""
        return self.sequence.marker_points.positions(self.vertices_at(t), self._faces)

    def landmarks_at(self, t: float) -> dict[int, list[float]]:
        """True iBUG-68 landmarks (18..68) at time ``t``, camera frame, mm."""
        pts = self.sequence.face.landmark_array(self.vertices_at(t))
        ids = self.sequence.face.landmark_ids
        return {int(n): [float(c) for c in pts[ids.index(n)]] for n in range(18, 69) if n in ids}

    @property
    def marker_names(self) -> tuple:
        return tuple(self.sequence.marker_names)


def subject_scene(description: Mapping | None = None) -> SequenceScene:
    """A :class:`SequenceScene` from a JSON-able description.

    Parameters
    ----------
    description : mapping with any of :data:`SUBJECT_DEFAULTS`: ``kind`` (an expression of
        :data:`rig.sim.subject.EXPRESSION_KINDS`), ``n_frames``, ``seed`` (the subject and its
        head path), ``frame_rate`` (frames/s), ``period_frames`` (of the expression),
        ``start_time`` (s), ``head_motion``, ``resolution_mm``.

    Returns
    -------
    SequenceScene (its ``description`` holds the completed description)
    """
    d = dict(SUBJECT_DEFAULTS)
    given = dict(description or {})
    unknown = set(given) - set(d)
    if unknown:
        raise ValueError(f"description: unknown keys {sorted(unknown)}, expected some of {sorted(d)}")
    d.update(given)
    seq = make_sequence(str(d["kind"]), int(d["n_frames"]), rng=int(d["seed"]), period_frames=int(d["period_frames"]),
                        head_motion=bool(d["head_motion"]), resolution_mm=float(d["resolution_mm"]))
    return SequenceScene(seq, frame_rate=float(d["frame_rate"]), start_time=float(d["start_time"]), description=d)
