"""Calibration captures: the fringe sequence, projector coordinates from temporal unwrapping,
the corners' projector pixels, the per-pose statuses and the capture folders."""

import cv2
import numpy as np
import pytest

from rig.calibrate.capture import (CalibrationPatterns, CaptureError, PoseCapture, PoseStatus,
                                   calibration_pattern_images, load_captures, load_patterns, map_to_projector,
                                   measure_pose, projector_coordinates, save_captures, sequence)
from rig.calibrate.target import ChArUcoTarget
from rig.patterns import Orientation
from rig.sim.calibration import simulated_calibration
from rig.sim.render import Renderer
from rig.sim.scenes import plane_scene, rigid_transform
from rig.sim.target import simulate_captures


def test_the_sequence_is_vertical_then_horizontal_finest_first():
    p = CalibrationPatterns()
    specs = sequence(p)
    assert [(s.orientation, s.pitch) for s in specs] == (
        [(Orientation.vertical, q) for q in p.pitches] + [(Orientation.horizontal, q) for q in p.pitches])
    assert all(s.marker is None for s in specs)
    images = calibration_pattern_images(p)
    assert images.shape == (p.n_images, 1140, 912) == (24, 1140, 912)
    # image 4 (vertical, pitch 96, shift 0) is brightest where 2 pi u / 96 = 0 mod 2 pi
    assert images[4, 0, 96] == 255 and images[4, 0, 48] == 0
    # image 13 (horizontal, pitch 24, shift 0) varies along rows only
    assert images[13, 24, 0] == 255 and images[13, 12, 0] == 0 and np.all(images[13] == images[13, :, :1])


@pytest.mark.parametrize("fields, words", [
    ({"pitches": (24.0, 96.0, 384.0, 1000.0)}, "coarsest pitch must exceed"),
    ({"pitches": (24.0, 200.0, 1536.0)}, "at most 6 times"),
    ({"pitches": (96.0, 24.0, 1536.0)}, "increasing"),
    ({"shifts": (0.0, 0.0, 0.0)}, "shifts"),
])
def test_bad_calibration_patterns_are_refused(fields, words):
    with pytest.raises(ValueError, match=words):
        CalibrationPatterns(**fields)


def test_pattern_files_load(tmp_path):
    path = tmp_path / "p.yaml"
    path.write_text("pitches: [18, 72, 288, 1296]\n")
    assert load_patterns(path).pitches == (18.0, 72.0, 288.0, 1296.0)
    path.write_text("pitches: [18, 72]\n")
    with pytest.raises(CaptureError, match="calibration patterns .*coarsest pitch"):
        load_patterns(path)


@pytest.fixture(scope="module")
def renderer():
    return Renderer(simulated_calibration())


@pytest.fixture(scope="module")
def plane_shot(renderer):
    """The calibration sequence on a tilted, textured plate that fills the view."""
    images = calibration_pattern_images(CalibrationPatterns())
    scene = plane_scene(tilt_deg=(15.0, -20.0), texture="noise", rng=3)
    return renderer.render_set(scene, images, np.zeros(len(images)), exposure_us=6000.0, rng=4)


def test_projector_coordinates_match_the_truth_pixel_by_pixel(plane_shot):
    """Temporal unwrapping: no wrong fringe order anywhere, per-pixel noise at the phase floor."""
    pc = projector_coordinates(plane_shot.images, CalibrationPatterns())
    truth = plane_shot.truth.projector_uv.astype(np.float64)
    inner = plane_shot.truth.lit & (truth[..., 0] > 2) & (truth[..., 0] < 909) & (truth[..., 1] > 2) & (
        truth[..., 1] < 1137)
    valid = np.isfinite(pc.u) & np.isfinite(pc.v)
    assert valid[inner].mean() > 0.999
    assert not valid[~plane_shot.truth.lit].any()
    err_u, err_v = (pc.u - truth[..., 0])[valid], (pc.v - truth[..., 1])[valid]
    assert np.abs(err_u).max() < 2.0 and np.abs(err_v).max() < 2.0  # a wrong order would be 24 px off
    assert np.sqrt(np.mean(err_u ** 2)) < 0.25 and np.sqrt(np.mean(err_v ** 2)) < 0.25


def test_the_local_fit_brings_a_point_s_projector_pixel_within_0_03_px(plane_shot):
    pc = projector_coordinates(plane_shot.images, CalibrationPatterns())
    rng = np.random.default_rng(5)
    pts = np.stack([rng.uniform(40, 600, 200), rng.uniform(40, 440, 200)], axis=1)
    uv = map_to_projector(pc, pts)
    # the truth at sub-pixel points: bilinear interpolation of the exact per-pixel truth (a plane: smooth)
    truth = plane_shot.truth.projector_uv.astype(np.float32)
    tu = cv2.remap(truth[..., 0], pts[:, 0].astype(np.float32)[None], pts[:, 1].astype(np.float32)[None],
                   cv2.INTER_LINEAR)[0]
    tv = cv2.remap(truth[..., 1], pts[:, 0].astype(np.float32)[None], pts[:, 1].astype(np.float32)[None],
                   cv2.INTER_LINEAR)[0]
    err = uv - np.stack([tu, tv], axis=1)
    assert np.isfinite(uv).all()
    assert np.sqrt(np.mean(err ** 2, axis=0)).max() < 0.03


def test_wrong_image_counts_raise_naming_the_sequence():
    with pytest.raises(CaptureError, match="24 images"):
        projector_coordinates(np.zeros((18, 48, 64), np.uint8), CalibrationPatterns())
    with pytest.raises(CaptureError, match="patterns"):
        projector_coordinates(np.zeros((24, 48, 64), np.uint8), "default")


# ---- per-pose statuses


@pytest.fixture(scope="module")
def one_pose(renderer):
    return simulate_captures(1, renderer=renderer, rng=7)


def test_a_good_pose_gives_camera_and_projector_points_near_the_truth(one_pose):
    m = measure_pose(one_pose.captures[0], one_pose.target, one_pose.patterns)
    assert m.status is PoseStatus.ok and m.reason == ""
    assert len(m.ids) >= 0.9 * one_pose.target.n_corners
    pose = one_pose.board_to_camera[0]
    xyz = m.object_points @ pose[:3, :3].T + pose[:3, 3]
    cal = one_pose.calibration
    cam_err = m.camera_points - cal.project_to_camera(xyz)
    prj_err = m.projector_points - cal.project_to_projector(xyz)
    assert np.sqrt(np.mean(cam_err ** 2)) < 0.05
    assert np.sqrt(np.mean(prj_err ** 2)) < 0.1


def test_a_capture_without_the_board_says_target_not_found(renderer):
    images = calibration_pattern_images(CalibrationPatterns())
    shot = renderer.render_set(plane_scene(), images, np.zeros(len(images)), exposure_us=6000.0, rng=0)
    m = measure_pose(PoseCapture("wall", shot.images), ChArUcoTarget(), CalibrationPatterns())
    assert m.status is PoseStatus.target_not_found and not m.ok
    assert "marker" in m.reason and len(m.ids) == 0


def test_a_board_mostly_out_of_view_says_too_few_features(renderer):
    target = ChArUcoTarget()
    w, h = target.size_mm
    # the board's centre 230 mm to the right at 800 mm: only its left edge is in view
    pose = rigid_transform(None, (230.0 - w / 2, -h / 2, 800.0))
    sim = simulate_captures(1, poses=pose[None], renderer=renderer, rng=8)
    m = measure_pose(sim.captures[0], target, sim.patterns)
    assert m.status is PoseStatus.too_few_features, (m.status, m.reason, m.n_detected)
    assert 0 < m.n_detected < 12 and "12 needed" in m.reason


def test_a_pose_without_horizontal_fringes_says_phase_invalid(one_pose):
    """The horizontal sets replaced by a uniform grey (as if the projector skipped them)."""
    images = one_pose.captures[0].images.copy()
    n = len(images) // 2
    images[n:] = np.mean(images[n:], axis=0).astype(np.uint8)
    m = measure_pose(PoseCapture("no-rows", images), one_pose.target, one_pose.patterns)
    assert m.status is PoseStatus.phase_invalid
    assert m.n_detected >= 12 and "0 with a valid phase" in m.reason


# ---- folders


def test_captures_round_trip_through_a_folder(tmp_path, one_pose):
    save_captures(one_pose.captures, tmp_path)
    back = load_captures(tmp_path, one_pose.patterns)
    assert [c.name for c in back] == [c.name for c in one_pose.captures]
    np.testing.assert_array_equal(back[0].images, one_pose.captures[0].images)


def test_bad_capture_folders_say_what_is_wrong(tmp_path):
    p = CalibrationPatterns()
    with pytest.raises(CaptureError, match="no such folder"):
        load_captures(tmp_path / "nope", p)
    with pytest.raises(CaptureError, match="one sub-folder of images per target pose"):
        load_captures(tmp_path, p)
    pose = tmp_path / "pose_a"
    pose.mkdir()
    for k in range(3):
        cv2.imwrite(str(pose / f"{k:02d}.png"), np.zeros((48, 64), np.uint8))
    with pytest.raises(CaptureError, match="expected 24 images .* got 3"):
        load_captures(tmp_path, p)
    for k in range(3, 24):
        cv2.imwrite(str(pose / f"{k:02d}.png"), np.zeros((48, 64) if k != 9 else (48, 65), np.uint8))
    with pytest.raises(CaptureError, match="09.png: expected 64x48"):
        load_captures(tmp_path, p)
    colour = np.zeros((48, 64, 3), np.uint8)
    colour[..., 2] = 200  # gray saved as three equal channels would be read as gray
    cv2.imwrite(str(pose / "09.png"), colour)
    with pytest.raises(CaptureError, match="09.png: expected a grayscale camera image, got 3 channels"):
        load_captures(tmp_path, p)
    (pose / "09.png").write_bytes(b"not a png")
    with pytest.raises(CaptureError, match="not an image"):
        load_captures(tmp_path, p)


def test_bad_pose_captures_and_settings_raise_naming_the_argument():
    with pytest.raises(CaptureError, match="images: expected \\(n_images, H, W\\)"):
        PoseCapture("p", np.zeros((480, 640), np.uint8))
    with pytest.raises(CaptureError, match="name"):
        PoseCapture("", np.zeros((24, 48, 64), np.uint8))
    with pytest.raises(CaptureError, match="min_modulation"):
        projector_coordinates(np.zeros((24, 48, 64), np.uint8), CalibrationPatterns(), min_modulation=-1.0)
    capture = PoseCapture("p", np.zeros((24, 48, 64), np.uint8))
    with pytest.raises(CaptureError, match="min_features"):
        measure_pose(capture, ChArUcoTarget(), CalibrationPatterns(), min_features=2)
