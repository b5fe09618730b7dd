"""Folders of camera images imported as recordings; the bsc-hand captures (real data)."""

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from rig.capture import SetAssembler
from rig.decode.fringe import analyze_fringes
from rig.patterns import PatternSpec
from rig.record import Recording, RecordingError
from rig.record.importers import bsc_hand_spec, import_bsc_hand, import_image_folder
from rig.record.replay import replay_frames
from rig.sim.calibration import simulated_calibration
from tests.data import data_path


@pytest.fixture(scope="module")
def calibration():
    return simulated_calibration()


def write_images(folder: Path, images, names):
    folder.mkdir()
    for image, name in zip(images, names):
        assert cv2.imwrite(str(folder / name), image)


def test_a_folder_imports_in_natural_name_order_with_its_calibration_and_spec(tmp_path, calibration):
    rng = np.random.default_rng(31)
    images = rng.integers(0, 256, (11, 480, 640), dtype=np.uint8)
    names = [f"img{k}.png" for k in range(11)]  # img10.png sorts after img9.png
    write_images(tmp_path / "frames", images, names)
    (tmp_path / "frames" / "notes.txt").write_text("not an image")
    spec = PatternSpec(pitch=20.0)
    out = import_image_folder(tmp_path / "frames", calibration, spec, tmp_path / "rec.h5", frame_rate_hz=50.0,
                              first_pattern=1)
    with Recording.open(out) as r:
        assert r.complete and r.n_frames == 11 and r.spec == spec
        np.testing.assert_array_equal(r.trigger_indices, np.arange(1, 12))
        np.testing.assert_array_equal(r.pattern_indices, np.arange(1, 12) % 3)
        np.testing.assert_allclose(r.timestamps, np.arange(11) / 50.0)
        assert np.all(np.isnan(r.host_times))
        for k in range(11):
            np.testing.assert_array_equal(r.frames[k], images[k])
        assert r.settings["files"] == names and r.settings["first_pattern"] == 1
    # the first image shows pattern 1: the first whole set is images 2, 3, 4 (trigger indices 3, 4, 5)
    assembler = SetAssembler(3, spec.shifts)
    sets = [s for f in replay_frames(out) for s in assembler.push(f)]
    assert [s.index for s in sets] == [1, 2, 3]
    np.testing.assert_array_equal(sets[0].images, images[2:5])


def test_bad_folders_give_clear_errors_and_no_file(tmp_path, calibration):
    spec = PatternSpec()
    with pytest.raises(RecordingError, match="nowhere: no such folder"):
        import_image_folder(tmp_path / "nowhere", calibration, spec, tmp_path / "a.h5")
    (tmp_path / "empty").mkdir()
    with pytest.raises(RecordingError, match=r"empty: no files match '\*.png'"):
        import_image_folder(tmp_path / "empty", calibration, spec, tmp_path / "a.h5")
    write_images(tmp_path / "small", [np.zeros((240, 320), np.uint8)], ["0.png"])
    with pytest.raises(RecordingError, match="the calibration is for a 640x480 camera, got 320x240"):
        import_image_folder(tmp_path / "small", calibration, spec, tmp_path / "a.h5")
    write_images(tmp_path / "mixed", [np.zeros((480, 640), np.uint8)] * 3 + [np.zeros((480, 641), np.uint8)],
                 ["0.png", "1.png", "2.png", "3.png"])
    with pytest.raises(RecordingError, match=r"3.png: expected 640x480 uint8 like 0.png, got 641x480 uint8"):
        import_image_folder(tmp_path / "mixed", calibration, spec, tmp_path / "a.h5")
    colour = np.zeros((480, 640, 3), np.uint8)
    colour[..., 2] = 9
    write_images(tmp_path / "colour", [colour], ["0.png"])
    with pytest.raises(RecordingError, match="expected a grayscale camera image, got 3 channels"):
        import_image_folder(tmp_path / "colour", calibration, spec, tmp_path / "a.h5")
    assert not (tmp_path / "a.h5").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".partial")]


# -- bsc-hand (shared/data/bsc-hand, README there)

@pytest.fixture(scope="module")
def bsc_hand() -> Path:
    return data_path("bsc-hand/camera1/") / "bsc-hand"


@pytest.fixture(scope="module")
def bsc_recording(bsc_hand, tmp_path_factory):
    return import_bsc_hand(bsc_hand, tmp_path_factory.mktemp("bsc") / "bsc-hand.h5")


def _wrap(x):
    return np.angle(np.exp(1j * x))


def _authors_phase(frames: np.ndarray, i: int) -> np.ndarray:
    """The authors' phase of the window of frames i..i+3 (data README), independent of facetrack."""
    i0, i1, i2, i3 = frames[i:i + 4].astype(np.float64)
    return np.pi + np.arctan2(-(i1 - i3), -(i0 - i2)) + (i % 4) * np.pi / 2


@pytest.mark.realdata
def test_bsc_hand_imports_every_frame_with_its_rig(bsc_hand, bsc_recording):
    with Recording.open(bsc_recording) as r:
        assert r.complete and r.n_frames == 100 and r.image_shape == (480, 640)
        np.testing.assert_array_equal(r.trigger_indices, np.arange(100))
        np.testing.assert_array_equal(r.pattern_indices, np.arange(100) % 4)
        for n in (0, 37, 99):
            png = cv2.imread(str(bsc_hand / "camera1" / f"{n:04d}.png"), cv2.IMREAD_GRAYSCALE)
            np.testing.assert_array_equal(r.frames[n], png)
        assert r.spec == bsc_hand_spec() and r.spec.n_patterns == 4 and r.spec.marker is None
        np.testing.assert_allclose(r.spec.shifts, [0.0, -math.pi / 2, -math.pi, -3 * math.pi / 2])
        assert r.spec.n_periods == pytest.approx(28.5)
        assert r.calibration.camera_size == (640, 480) and r.calibration.projector_size == (1280, 800)
        # the calibration reproduces the authors' projection matrices (world frame kept in world_to_camera),
        # the camera's in OpenCV's 0-based pixels (the authors' are MATLAB's, 1-based)
        m = json.loads((bsc_hand / "projection_matrices.json").read_text())
        world = np.array([[10.0, -5.0, -60.0, 1.0], [-30.0, 20.0, 0.0, 1.0]])
        cam = (r.calibration.world_to_camera @ world.T).T[:, :3]
        for key, projected in (("camera1", r.calibration.project_to_camera(cam)),
                               ("projector", r.calibration.project_to_projector(cam))):
            x = world @ np.asarray(m[key]).T
            one_based = 1.0 if key == "camera1" else 0.0
            np.testing.assert_allclose(projected, x[:, :2] / x[:, 2:] - one_based, atol=1e-6)
        assert r.settings["window"] == 3 and r.settings["depth_range_world_mm"] == [-110.0, 20.0]


@pytest.mark.realdata
def test_any_three_consecutive_bsc_hand_frames_decode_with_the_known_shifts(bsc_hand, bsc_recording):
    frames = np.stack([cv2.imread(str(bsc_hand / "camera1" / f"{n:04d}.png"), cv2.IMREAD_GRAYSCALE)
                       for n in range(100)])
    spec = bsc_hand_spec()
    assembler = SetAssembler(4, spec.shifts, "sliding", window=3)
    sets = {s.index: s for f in replay_frames(bsc_recording) for s in assembler.push(f)}
    assert sorted(sets) == list(range(2, 100)) and assembler.stats.dropped == 0
    for end in (14, 15, 16, 17, 50, 97):  # every phase of the 4-step cycle
        s = sets[end]
        assert sorted(s.trigger_indices.tolist()) == [end - 2, end - 1, end]
        fringes = analyze_fringes(s.images, s.shifts, min_modulation=10)
        lit = fringes.valid
        assert lit.mean() > 0.4  # the hand and the background board carry fringes
        authors = _authors_phase(frames, end - 2)
        # the hand moves between frames, and the 3- and 4-frame estimators weigh them differently:
        # they differ by motion error (known: 0.07-0.15 rad median); a wrong sign would give ~pi
        assert np.median(np.abs(_wrap(fringes.wrapped_phase - authors))[lit]) < 0.2
        flipped = analyze_fringes(s.images, -s.shifts, min_modulation=10)
        assert np.median(np.abs(_wrap(flipped.wrapped_phase - authors))[lit]) > 1.0
        # modulation: the 3-frame B agrees with the authors' 4-frame 0.5 |(I0 - I2, I1 - I3)|
        i0, i1, i2, i3 = frames[end - 2:end + 2].astype(np.float64)
        b4 = 0.5 * np.hypot(i0 - i2, i1 - i3)
        ratio = np.median(fringes.modulation[lit] / np.maximum(b4[lit], 1e-6))
        assert 0.8 < ratio < 1.25
        assert np.median(fringes.modulation[lit]) > 20


@pytest.mark.realdata
def test_bsc_hand_phase_grows_with_the_projector_column_at_the_spec_pitch(bsc_hand, bsc_recording):
    """Along a camera row the wrapped phase advances as 2 pi / pitch * du/dx, du/dx from the projection matrices."""
    m = json.loads((bsc_hand / "projection_matrices.json").read_text())
    pc, pp = np.asarray(m["camera1"]), np.asarray(m["projector"])
    with Recording.open(bsc_recording) as r:
        images = r.frames[12:15]
    spec = bsc_hand_spec()
    fringes = analyze_fringes(images, [spec.shifts[t % 4] for t in range(12, 15)], min_modulation=10)
    step = _wrap(np.diff(fringes.wrapped_phase.astype(np.float64), axis=1))
    both = fringes.valid[:, 1:] & fringes.valid[:, :-1]
    measured = np.median(step[both])
    # du/dx of the camera pixels of the hand, back-projected onto world planes in the authors' depth range
    ys, xs = np.nonzero(fringes.valid)
    pick = np.random.default_rng(0).choice(len(xs), 100, replace=False)
    du = []
    for z in (-110.0, -45.0, 20.0):
        for x, y in zip(xs[pick], ys[pick]):
            u = []
            for xx in (x, x + 1.0):
                a = np.array([pc[0] - xx * pc[2], pc[1] - y * pc[2]])
                xy = np.linalg.solve(a[:, :2], -(a[:, 2] * z + a[:, 3]))
                p = pp @ np.array([xy[0], xy[1], z, 1.0])
                u.append(p[0] / p[2])
            du.append(u[1] - u[0])
    predicted = 2 * np.pi / spec.pitch * np.median(du)
    assert predicted < 0 and measured < 0  # this projector's columns run against the camera's x
    assert 0.75 < measured / predicted < 1.25  # the surface's slope makes up the rest (known: 0.107 vs 0.118)
