"""The calibration of the simulated rig.

A 640x480 camera with a 16 mm-class lens sees about 0.5 mm per pixel at the
working distance of 800 mm (a field of 320 x 240 mm, a face about 250 mm
across). A DLPC350 projector (912x1140 diamond array) sits 200 mm to the
camera's right, turned towards the face (a triangulation angle of about
14 degrees). The DLPC350's rows are half the pitch of its columns, hence
``fy = 2 fx`` in its matrix.
"""

from __future__ import annotations

import numpy as np

from rig.calibration import Calibration, look_at

WORKING_DISTANCE_MM = 800.0
BASELINE_MM = 200.0


def simulated_calibration(working_distance: float = WORKING_DISTANCE_MM,
                          baseline: float = BASELINE_MM) -> Calibration:
    """The default calibration of the simulated rig (mm, camera frame)."""
    camera_matrix = np.array([[1600.0, 0.0, 322.5], [0.0, 1600.0, 237.0], [0.0, 0.0, 1.0]])
    camera_distortion = np.array([-0.12, 0.15, 5e-4, -3e-4, 0.0])
    projector_matrix = np.array([[1800.0, 0.0, 455.5], [0.0, 3600.0, 569.5], [0.0, 0.0, 1.0]])
    projector_distortion = np.array([-0.02, 0.0, 0.0, 0.0, 0.0])
    r, t = look_at(eye=(baseline, 0.0, 0.0), target=(0.0, 0.0, working_distance))
    return Calibration(
        camera_matrix=camera_matrix, camera_distortion=camera_distortion, camera_size=(640, 480),
        projector_matrix=projector_matrix, projector_distortion=projector_distortion, projector_size=(912, 1140),
        R=r, T=t,
    )
