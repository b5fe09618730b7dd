"""Registration: rigid ICP, global deformable tracking, B-spline FFD, the per-frame hierarchy.

The numerical core of the tracker; imports nothing from ``rig``.
"""

from tracker.registration.autoinit import AutoInitConfig, FaceDetection, find_face
from tracker.registration.ffd import ControlLattice, LocalResult, control_lattice, lattice_weights, local_registration
from tracker.registration.global_fit import GlobalResult, fit_global
from tracker.registration.hierarchy import (
    FrameResult,
    LandmarkError,
    NoFaceError,
    Tracker,
    TrackerConfig,
    TrackingResult,
    track_sequence,
)
from tracker.registration.rigid import IcpResult, SimilarityTransform, rigid_icp, rotation_from_vector, umeyama
from tracker.registration.surface import (
    Correspondences,
    ScanError,
    ScanSurface,
    closest_points,
    prepare_scan,
)
from tracker.registration.texture import TexturePyramid, TextureTerm, texture_pyramid, vertex_pixels

__all__ = [
    "AutoInitConfig", "FaceDetection", "NoFaceError", "find_face",
    "ControlLattice", "Correspondences", "FrameResult", "GlobalResult", "IcpResult", "LandmarkError",
    "LocalResult", "ScanError", "ScanSurface", "SimilarityTransform", "Tracker", "TrackerConfig",
    "TrackingResult", "closest_points", "control_lattice", "fit_global", "lattice_weights", "local_registration",
    "prepare_scan", "rigid_icp", "rotation_from_vector", "track_sequence", "umeyama",
    "TexturePyramid", "TextureTerm", "texture_pyramid", "vertex_pixels",
]
