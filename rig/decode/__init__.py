"""Decoding phase-shifted fringe images into organized point clouds.

- :mod:`rig.decode.fringe`: wrapped phase, average intensity, modulation, texture
- :mod:`rig.decode.unwrap`: spatial phase unwrapping into components
- :mod:`rig.decode.marker`: the absolute-phase marker
- :mod:`rig.decode.components`: fringe orders of the components the marker doesn't reach
  (projector shadows and enclosed islands)
- :mod:`rig.decode.verify`: every anchored component's fringe order checked against the crosses it
  puts on it
- :mod:`rig.decode.frame`: the working frame (a projector above the camera: a quarter turn)
- :mod:`rig.decode.geometric`: absolute phase without a marker, from a known depth range
  (the geometric constraint of An, Hyun & Zhang 2016)
- :mod:`rig.decode.temporal`: marker-less sequences: fringe orders carried from frame to frame
- :mod:`rig.decode.lut`: the phase-error look-up table and the projector's gamma (Zhang & Yau 2007)
- :mod:`rig.decode.triangulate`: camera rays against the projector's surfaces of equal phase
- :mod:`rig.decode.smooth`: the camera's noise averaged out of the absolute phase (a local plane fit)
- :mod:`rig.decode.texture`: the texture inside the marker's crosses, as without them
- :mod:`rig.decode.decoder`: :class:`Decoder`, all of it for one calibrated rig
"""

from rig.decode.components import AnchorSettings
from rig.decode.decoder import FACE_UNWRAP, CalibrationMismatchError, Decoder
from rig.decode.errors import DecodeError, MarkerNotFoundError
from rig.decode.fringe import FringeAnalysis, analyze_fringes
from rig.decode.geometric import DepthSlab, GeometricConstraint, depth_slab, geometric_constraint
from rig.decode.lut import PhaseErrorCalibration, PhaseErrorTable, calibrate_phase_error
from rig.decode.marker import MarkerResult
from rig.decode.temporal import SequenceDecoder, TrackReport
from rig.decode.triangulate import PhaseToDepth, phase_to_depth_table, triangulate
from rig.decode.unwrap import UnwrapResult, UnwrapSettings, unwrap_phase

__all__ = [
    "Decoder",
    "FACE_UNWRAP",
    "DecodeError",
    "MarkerNotFoundError",
    "CalibrationMismatchError",
    "FringeAnalysis",
    "analyze_fringes",
    "UnwrapResult",
    "UnwrapSettings",
    "unwrap_phase",
    "MarkerResult",
    "SequenceDecoder",
    "TrackReport",
    "AnchorSettings",
    "DepthSlab",
    "depth_slab",
    "GeometricConstraint",
    "geometric_constraint",
    "PhaseErrorTable",
    "PhaseErrorCalibration",
    "calibrate_phase_error",
    "PhaseToDepth",
    "phase_to_depth_table",
    "triangulate",
]
