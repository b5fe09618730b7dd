"""Calibration of the rig after Zhang & Huang (2006): the projector as a second camera.

- :mod:`rig.calibrate.target`: the ChArUco target and its corners in the texture image
- :mod:`rig.calibrate.capture`: the fringe sets per pose, projector coordinates of the corners
- :mod:`rig.calibrate.refine`: corner refinement in a fronto-parallel view of the board
- :mod:`rig.calibrate.solve`: camera, projector and stereo calibration, the file and the report

The ``rig calibrate`` command is :mod:`rig.cli.calibrate`; simulated captures of the target
come from :mod:`rig.sim.target`.

References
----------
S. Zhang, P. S. Huang, *Novel method for structured light system calibration*,
Optical Engineering 45(8), 083601, 2006.
"""

from rig.calibrate.capture import (CalibrationPatterns, CaptureError, PoseCapture, PoseMeasurement, PoseStatus,
                                   calibration_pattern_images, load_captures, load_patterns, measure_pose,
                                   projector_coordinates, save_captures)
from rig.calibrate.solve import CalibrationResult, PoseReport, calibrate, calibrate_captures, save_result
from rig.calibrate.target import ChArUcoTarget, TargetError, detect_target, load_target

__all__ = [
    "ChArUcoTarget",
    "TargetError",
    "load_target",
    "detect_target",
    "CalibrationPatterns",
    "CaptureError",
    "load_patterns",
    "calibration_pattern_images",
    "projector_coordinates",
    "PoseCapture",
    "PoseMeasurement",
    "PoseStatus",
    "measure_pose",
    "load_captures",
    "save_captures",
    "CalibrationResult",
    "PoseReport",
    "calibrate",
    "calibrate_captures",
    "save_result",
]
