"""The decoder's working frame: the camera image turned so that its epipolar lines run along the rows.

The unwrapping's ordering test, the projector shadows between components and the
marker's footprint all look along image rows, which are the epipolar lines of a rig
whose projector sits beside the camera. A rig whose projector sits above or below it
(horizontal fringes) has its epipolar lines along the columns. The decoder then works
on the images turned by a quarter turn, with the calibration of the camera turned the
same way about its optical axis (a proper rotation of the camera frame), and turns its
organized outputs back. Nothing else changes: the turned camera is a camera like any
other.

A quarter turn counter-clockwise (``np.rot90``) takes the pixel ``(x, y)`` of a
``W x H`` image to ``(x', y') = (y, W - 1 - x)``, and the camera frame by
``X' = Q X`` with ``Q = [[0, 1, 0], [-1, 0, 0], [0, 0, 1]]``: ``fx' = fy``,
``cx' = cy``, ``fy' = fx``, ``cy' = W - 1 - cx``, the distortion
``(k1, k2, p1, p2, k3) -> (k1, k2, -p2, p1, k3)``, the pose ``R' = R Q^T`` and an
imported world frame ``world_to_camera' = Q world_to_camera``.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from rig.calibration import Calibration
from rig.decode.errors import DecodeError

__all__ = ["QUARTER_TURN", "epipolar_turns", "turned_calibration", "turn", "turn_back", "turn_back_points"]

#: The camera frame's rotation of a quarter turn of the image: ``X' = QUARTER_TURN @ X``
QUARTER_TURN = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def epipolar_turns(calibration: Calibration) -> int:
    """0 when the rig's epipolar lines run closer to the image rows than to its columns (the projector
    beside the camera), 1 when closer to the columns (above or below it): the quarter turns of the
    decoder's working frame."""
    centre = np.asarray(calibration.projector_center, dtype=np.float64).reshape(3)
    return 0 if abs(centre[0]) >= abs(centre[1]) else 1


def turned_calibration(calibration: Calibration, turns: int) -> Calibration:
    """The calibration of the camera turned by ``turns`` (0 or 1) quarter turns about its optical axis.

    Raises
    ------
    DecodeError
        A camera matrix with skew (an upper-triangular matrix can't hold it turned).
    """
    if turns == 0:
        return calibration
    if turns != 1:
        raise DecodeError(f"turns: expected 0 or 1 quarter turns, got {turns}")
    k = calibration.camera_matrix
    if k[0, 1] != 0.0:
        raise DecodeError(f"calibration: the camera matrix has skew {k[0, 1]:g}; a rig whose projector sits above or "
                          "below the camera needs a camera matrix without skew")
    w, h = calibration.camera_size
    k1, k2, p1, p2, k3 = np.asarray(calibration.camera_distortion, dtype=np.float64).reshape(5)
    matrix = np.array([[k[1, 1], 0.0, k[1, 2]], [0.0, k[0, 0], (w - 1) - k[0, 2]], [0.0, 0.0, 1.0]])
    world = calibration.world_to_camera
    if world is not None:
        turn4 = np.eye(4)
        turn4[:3, :3] = QUARTER_TURN
        world = turn4 @ world
    return dataclasses.replace(calibration, camera_matrix=matrix, camera_distortion=np.array([k1, k2, -p2, p1, k3]),
                               camera_size=(h, w), R=calibration.R @ QUARTER_TURN.T, world_to_camera=world)


def turn(images: np.ndarray, turns: int) -> np.ndarray:
    """(N, H, W) images (or one (H, W) image) in the working frame, C-contiguous."""
    if turns == 0:
        return images
    return np.ascontiguousarray(np.rot90(images, turns, axes=(-2, -1)))


def turn_back(array: np.ndarray, turns: int) -> np.ndarray:
    """An organized (H', W', ...) array of the working frame in the camera's own, C-contiguous."""
    if turns == 0:
        return array
    return np.ascontiguousarray(np.rot90(array, -turns, axes=(0, 1)))


def turn_back_points(xyz: np.ndarray, turns: int) -> np.ndarray:
    """(H', W', 3) points of the working frame's camera in the camera's own frame and image layout."""
    if turns == 0:
        return xyz
    return turn_back(xyz @ QUARTER_TURN.astype(xyz.dtype), turns)
