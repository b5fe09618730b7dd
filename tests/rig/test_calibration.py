"""The calibration file of shared/DESIGN.md and the projection-matrix import."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from rig.calibration import (
    Calibration,
    CalibrationError,
    from_projection_matrices,
    load_calibration,
    look_at,
    save_calibration,
)
from rig.sim.calibration import simulated_calibration
from tests.data import data_path


def test_round_trip_keeps_every_key(tmp_path):
    cal = simulated_calibration()
    path = tmp_path / "cal.yaml"
    save_calibration(cal, path)
    back = load_calibration(path)
    for name in ("camera_matrix", "camera_distortion", "projector_matrix", "projector_distortion", "R", "T"):
        np.testing.assert_allclose(getattr(back, name), getattr(cal, name), rtol=0, atol=1e-12, err_msg=name)
    assert back.camera_size == (640, 480)
    assert back.projector_size == (912, 1140)


def test_file_is_plain_opencv_filestorage_with_the_design_shapes(tmp_path):
    path = tmp_path / "cal.yaml"
    save_calibration(simulated_calibration(), path)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    shapes = {key: fs.getNode(key).mat().shape for key in
              ("camera_matrix", "camera_distortion", "camera_size", "projector_matrix",
               "projector_distortion", "projector_size", "R", "T")}
    size = fs.getNode("camera_size").mat()
    fs.release()
    assert shapes == {"camera_matrix": (3, 3), "camera_distortion": (1, 5), "camera_size": (1, 2),
                      "projector_matrix": (3, 3), "projector_distortion": (1, 5), "projector_size": (1, 2),
                      "R": (3, 3), "T": (3, 1)}
    assert size.dtype.kind == "i" and size.tolist() == [[640, 480]]


def _write_yaml(path: Path, cal: Calibration, size_as_sequence: bool = False, drop: str | None = None,
                override: dict | None = None) -> Path:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    values = {
        "camera_matrix": cal.camera_matrix, "camera_distortion": cal.camera_distortion.reshape(1, 5),
        "camera_size": np.array([cal.camera_size], np.int32), "projector_matrix": cal.projector_matrix,
        "projector_distortion": cal.projector_distortion.reshape(1, 5),
        "projector_size": np.array([cal.projector_size], np.int32), "R": cal.R, "T": cal.T.reshape(3, 1),
    }
    values.update(override or {})
    for key, value in values.items():
        if key == drop:
            continue
        if size_as_sequence and key.endswith("_size"):
            fs.startWriteStruct(key, cv2.FileNode_SEQ)
            for v in np.ravel(value):
                fs.write("", int(v))
            fs.endWriteStruct()
        else:
            fs.write(key, value)
    fs.release()
    return path


def test_sizes_written_as_plain_sequences_are_read(tmp_path):
    cal = simulated_calibration()
    back = load_calibration(_write_yaml(tmp_path / "c.yaml", cal, size_as_sequence=True))
    assert back.camera_size == (640, 480) and back.projector_size == (912, 1140)


def test_missing_key_is_named(tmp_path):
    path = _write_yaml(tmp_path / "c.yaml", simulated_calibration(), drop="projector_distortion")
    with pytest.raises(CalibrationError, match="missing keys projector_distortion"):
        load_calibration(path)


@pytest.mark.parametrize(
    "override, message",
    [
        ({"camera_matrix": np.eye(2)}, r"camera_matrix: expected shape \(3, 3\)"),
        ({"R": np.diag([1.0, 1.0, -1.0])}, "R: expected a rotation matrix"),
        ({"T": np.zeros((4, 1))}, r"T: expected shape \(3,\)"),
        ({"projector_matrix": np.diag([-100.0, 100.0, 1.0])}, "projector_matrix: expected"),
        ({"camera_size": np.array([[640, 0]], np.int32)}, "camera_size: expected two positive integers"),
    ],
)
def test_bad_values_are_named(tmp_path, override, message):
    path = _write_yaml(tmp_path / "c.yaml", simulated_calibration(), override=override)
    with pytest.raises(CalibrationError, match=message):
        load_calibration(path)


def test_not_a_calibration_file(tmp_path):
    with pytest.raises(CalibrationError, match="no such file"):
        load_calibration(tmp_path / "absent.yaml")
    junk = tmp_path / "junk.yaml"
    junk.write_text("this: [is not\n  closed")
    with pytest.raises(CalibrationError, match="junk.yaml"):
        load_calibration(junk)


def test_check_image_size_names_both_sizes():
    with pytest.raises(CalibrationError, match="640x480 camera, got images of 1280x1024"):
        simulated_calibration().check_image_size((1024, 1280))


def test_projection_matrices_import_reprojects_like_the_matrices():
    rng = np.random.default_rng(0)
    truth = simulated_calibration()
    # A world frame rotated and shifted away from the camera frame.
    r_wc, t_wc = look_at(eye=(30.0, -40.0, -100.0), target=(0.0, 10.0, 700.0))
    p_cam = truth.camera_matrix @ np.hstack([r_wc, t_wc[:, None]])
    p_proj = truth.projector_matrix @ np.hstack([truth.R @ r_wc, (truth.R @ t_wc + truth.T)[:, None]])
    cal = from_projection_matrices(3.0 * p_cam, -0.5 * -p_proj, truth.camera_size, truth.projector_size)
    np.testing.assert_allclose(cal.camera_matrix, truth.camera_matrix, atol=1e-6)
    np.testing.assert_allclose(cal.projector_matrix, truth.projector_matrix, atol=1e-6)
    np.testing.assert_allclose(cal.R, truth.R, atol=1e-9)
    np.testing.assert_allclose(cal.T, truth.T, atol=1e-6)
    world = rng.uniform([-100, -100, 600], [100, 100, 900], size=(20, 3))
    world_h = np.hstack([world, np.ones((20, 1))])
    cam = (cal.world_to_camera @ world_h.T).T[:, :3]
    for p, projected in ((p_cam, cal.project_to_camera(cam)), (p_proj, cal.project_to_projector(cam))):
        x = world_h @ p.T
        np.testing.assert_allclose(projected, x[:, :2] / x[:, 2:], atol=1e-6)


def test_singular_projection_matrix_is_refused():
    with pytest.raises(CalibrationError, match="camera_projection: the left 3x3 block is singular"):
        from_projection_matrices(np.zeros((3, 4)), np.eye(3, 4), (640, 480), (912, 1140))


@pytest.mark.realdata
def test_bsc_hand_projection_matrices_import():
    path = data_path() / "bsc-hand" / "projection_matrices.json"
    matrices = json.loads(path.read_text())
    cal = from_projection_matrices(matrices["camera1"], matrices["projector"], (640, 480), (1280, 800))
    p_cam, p_proj = (np.asarray(matrices[k]) for k in ("camera1", "projector"))
    world = np.array([[0.0, 0.0, -50.0, 1.0], [30.0, -20.0, 0.0, 1.0], [-40.0, 25.0, -100.0, 1.0]])
    cam = (cal.world_to_camera @ world.T).T[:, :3]
    for p, projected in ((p_cam, cal.project_to_camera(cam)), (p_proj, cal.project_to_projector(cam))):
        x = world @ p.T
        np.testing.assert_allclose(projected, x[:, :2] / x[:, 2:], atol=1e-6)
    # The points of the authors' working volume lie in front of both devices.
    assert np.all(cam[:, 2] > 0)
    assert np.all((cam @ cal.R.T + cal.T)[:, 2] > 0)
