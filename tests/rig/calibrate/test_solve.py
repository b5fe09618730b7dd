"""``rig calibrate`` on the simulated rig, against its known calibration (issue 5's figures).

Twelve poses of the ChArUco target (``conftest.simulated``, seeded): the intrinsics of both
devices within 0.3 %, the stereo pose within 0.1 degree and 0.5 mm, reprojection errors below
0.2 px, and a plane decoded with the new calibration flat to 0.1 mm RMS.
"""

import json
import math

import cv2
import numpy as np
import pytest

from rig.calibrate.capture import PoseCapture, PoseStatus, measure_pose
from rig.calibrate.refine import fronto_parallel_corners
from rig.calibrate.solve import MIN_POSES, calibrate, save_result
from rig.calibration import CalibrationError, load_calibration
from rig.decode import Decoder
from rig.patterns import PatternSpec, fringe_patterns
from rig.sim.render import Renderer
from rig.sim.scenes import plane_scene


def _intrinsics(k):
    return {"fx": k[0, 0], "fy": k[1, 1], "cx": k[0, 2], "cy": k[1, 2]}


@pytest.mark.parametrize("device", ["camera", "projector"])
def test_focal_lengths_and_principal_points_are_within_0_3_percent(result, simulated, device):
    got = _intrinsics(getattr(result.calibration, f"{device}_matrix"))
    want = _intrinsics(getattr(simulated.calibration, f"{device}_matrix"))
    rel = {k: abs(got[k] / want[k] - 1) for k in got}
    assert max(rel.values()) < 0.003, rel


def test_the_stereo_pose_is_within_0_1_degree_and_0_5_mm(result, simulated):
    c, t = result.calibration, simulated.calibration
    angle = math.degrees(np.linalg.norm(cv2.Rodrigues(c.R @ t.R.T)[0]))
    assert angle < 0.1
    assert np.linalg.norm(c.T - t.T) < 0.5
    assert np.linalg.norm(c.projector_center - t.projector_center) < 0.5


def test_reprojection_errors_are_below_0_2_px_overall_and_per_pose(result):
    assert result.camera_rms_px < 0.2 and result.projector_rms_px < 0.2 and result.stereo_rms_px < 0.2
    assert result.n_poses_used == len(result.poses) == 12
    for p in result.poses:
        assert p.status is PoseStatus.ok and p.camera_rms_px < 0.2 and p.projector_rms_px < 0.2, p


def test_board_poses_are_recovered(result, simulated):
    """The board's corners placed by the estimated poses agree with the true corners in 3D."""
    obj = simulated.target.object_points()
    for est, true in zip(result.board_to_camera, simulated.board_to_camera):
        a = obj @ est[:3, :3].T + est[:3, 3]
        b = obj @ true[:3, :3].T + true[:3, 3]
        assert np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))) < 0.5


def test_the_fronto_parallel_refinement_beats_the_corners_found_in_the_image(measurements, simulated):
    """Known answer (true camera model and poses): the refined corners are at least twice as close."""
    cal = simulated.calibration
    direct, refined = [], []
    for m, pose in zip(measurements, simulated.board_to_camera):
        xyz = m.object_points @ pose[:3, :3].T + pose[:3, 3]
        truth = cal.project_to_camera(xyz)
        again = fronto_parallel_corners(m.coordinates.texture, simulated.target, m.ids, pose, cal.camera_matrix,
                                        cal.camera_distortion)
        ok = np.isfinite(again).all(axis=1)
        assert ok.mean() > 0.95
        direct.append(m.camera_points[ok] - truth[ok])
        refined.append(again[ok] - truth[ok])
    d, r = (np.sqrt(np.mean(np.concatenate(e) ** 2)) for e in (direct, refined))
    assert r < 0.5 * d and r < 0.01, (d, r)


@pytest.fixture(scope="module")
def plane_scans(result, simulated):
    """A tilted plane captured by the true rig, decoded with the new calibration (and a wrong one)."""
    spec = PatternSpec()
    shot = Renderer(simulated.calibration).render_set(plane_scene(tilt_deg=(20.0, 10.0)), fringe_patterns(spec),
                                                      [0.0, 1 / 120, 2 / 120], rng=11)
    return {name: Decoder(cal, spec).decode(shot.images) for name, cal in
            (("calibrated", result.calibration),
             ("no camera distortion", simulated.calibration.replace(camera_distortion=np.zeros(5))))}, shot


def _flatness(scan, block=8):
    """RMS distance from the best-fit plane of the points averaged over block x block pixels (blocks
    with every pixel measured). The averaging removes the per-pixel phase noise (~0.14 mm here, with
    the true calibration too), not the smooth shape errors a wrong calibration makes."""
    h, w = (s // block * block for s in scan.mask.shape)
    mask = scan.mask[:h, :w].reshape(h // block, block, w // block, block)
    xyz = scan.xyz[:h, :w].astype(np.float64).reshape(h // block, block, w // block, block, 3)
    full = mask.all(axis=(1, 3))
    pts = xyz.mean(axis=(1, 3))[full]
    centred = pts - pts.mean(axis=0)
    normal = np.linalg.svd(centred, full_matrices=False)[2][2]
    return float(np.sqrt(np.mean((centred @ normal) ** 2)))


def test_a_plane_measured_with_the_new_calibration_is_flat_to_0_1_mm(plane_scans):
    scans, shot = plane_scans
    assert scans["calibrated"].status.ok
    assert scans["calibrated"].mask.sum() >= 0.95 * shot.truth.lit.sum()
    assert _flatness(scans["calibrated"]) < 0.1
    # the test can fail: a calibration without the camera's lens distortion bends the plane
    assert _flatness(scans["no camera distortion"]) > 0.3
    # and the points are where the plane is: within 0.5 mm RMS of the true surface (the error the
    # issue's stereo tolerance of 0.5 mm allows; with the per-pixel noise, ~0.14 mm, included)
    m = scans["calibrated"].mask
    err = np.linalg.norm(scans["calibrated"].xyz[m].astype(np.float64) - shot.truth.xyz[m], axis=1)
    assert np.sqrt(np.mean(err ** 2)) < 0.5


# ---- the file and the report


def test_the_file_loads_as_the_calibration_and_carries_the_report(result, tmp_path):
    path, report = tmp_path / "cal.yaml", tmp_path / "cal.json"
    save_result(result, path, report)
    loaded = load_calibration(path)
    for name in ("camera_matrix", "camera_distortion", "projector_matrix", "projector_distortion", "R", "T"):
        np.testing.assert_allclose(getattr(loaded, name), getattr(result.calibration, name), rtol=1e-12, atol=1e-12)
    assert loaded.camera_size == (640, 480) and loaded.projector_size == (912, 1140)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    try:
        assert fs.getNode("stereo_rms_px").real() == pytest.approx(result.stereo_rms_px)
        poses = fs.getNode("poses")
        assert poses.size() == 12
        first = poses.at(0)
        assert first.getNode("name").string() == "pose_00" and first.getNode("status").string() == "ok"
        assert first.getNode("projector_rms_px").real() == pytest.approx(result.poses[0].projector_rms_px)
    finally:
        fs.release()
    data = json.loads(report.read_text())
    assert data["n_poses_used"] == 12 and len(data["poses"]) == 12
    assert data["poses"][3]["camera_rms_px"] == pytest.approx(result.poses[3].camera_rms_px)


# ---- bad poses and bad input


@pytest.fixture(scope="module")
def with_bad_poses(simulated, measurements):
    """The twelve poses plus one without horizontal fringes and one without the board."""
    c = simulated.captures[2]
    n = len(c.images) // 2
    no_rows = c.images.copy()
    no_rows[n:] = np.mean(no_rows[n:], axis=0).astype(np.uint8)
    dark = np.full_like(c.images, 3)
    extra = [measure_pose(PoseCapture(name, images), simulated.target, simulated.patterns)
             for name, images in (("no_rows", no_rows), ("dark", dark))]
    return measurements[:5] + extra + measurements[5:]


def test_bad_poses_are_reported_by_name_with_the_reason_and_left_out(with_bad_poses, simulated, result):
    w, h = simulated.calibration.camera_size
    res = calibrate(with_bad_poses, (w, h), simulated.calibration.projector_size, simulated.target)
    by_name = {p.name: p for p in res.poses}
    assert by_name["no_rows"].status is PoseStatus.phase_invalid and "valid phase" in by_name["no_rows"].reason
    assert by_name["dark"].status is PoseStatus.target_not_found and by_name["dark"].reason
    assert math.isnan(by_name["dark"].camera_rms_px) and by_name["dark"].n_features == 0
    assert res.n_poses_used == 12
    np.testing.assert_allclose(res.calibration.camera_matrix, result.calibration.camera_matrix, rtol=1e-9)


def test_excluding_a_pose_reports_it_and_unknown_names_are_refused(measurements, simulated):
    w, h = simulated.calibration.camera_size
    res = calibrate(measurements[:4], (w, h), simulated.calibration.projector_size, simulated.target,
                    exclude=["pose_01"], refine_corners=0)
    assert [p.status for p in res.poses] == [PoseStatus.ok, PoseStatus.excluded, PoseStatus.ok, PoseStatus.ok]
    with pytest.raises(CalibrationError, match="exclude: no pose is named pose_99"):
        calibrate(measurements[:4], (w, h), (912, 1140), exclude=["pose_99"])


def test_too_few_usable_poses_raise_listing_every_pose(with_bad_poses, simulated):
    w, h = simulated.calibration.camera_size
    few = with_bad_poses[4:7]  # one good, two bad
    with pytest.raises(CalibrationError, match=f"1 usable poses, at least {MIN_POSES} needed") as info:
        calibrate(few, (w, h), (912, 1140))
    assert "no_rows: phase invalid under the target" in str(info.value)
    assert "dark: target not found" in str(info.value)


def test_measurements_of_another_camera_size_are_refused(measurements):
    with pytest.raises(CalibrationError, match="pose pose_00: images of 640x480, the camera is 800x600"):
        calibrate(measurements, (800, 600), (912, 1140))
    with pytest.raises(CalibrationError, match="measurements\\[1\\]: expected a PoseMeasurement"):
        calibrate([measurements[0], "pose"], (640, 480), (912, 1140))
    with pytest.raises(CalibrationError, match="camera_size"):
        calibrate(measurements, (640,), (912, 1140))
    with pytest.raises(CalibrationError, match="refine_corners"):
        calibrate(measurements, (640, 480), (912, 1140), refine_corners=-1)
