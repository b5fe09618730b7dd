"""The bsc-hand captures (shared/data/bsc-hand, README there) decoded with the geometric constraint.

A hand moving under a looping pi/2 sequence, one camera and the projector, with the authors'
projection matrices (world frame, mm) and depth range z in [-110, 20] mm of that frame. The
folder is imported as a recording, and the sliding-window assembler gives every three
consecutive frames with their known pi/2 shifts.

What the data allow: the authors' range is 4.1-4.3 fringes deep along the camera rays, so the
geometric constraint alone (which needs less than one) can't give the fringe order in it, and the
decoder says so. The authors unwrapped with a second camera, which the data set doesn't carry.
Inside their range, the hand fits in a camera-z slab less than a fringe deep at one of several
depths a whole fringe (about 30 mm) apart: the first frame's hand decodes completely in a slab
starting at camera z 416, 444, 480 or 516 mm, and of these the hand lies inside the authors'
volume (z in [-110, 20] and their plotting window x in [-100, 40], y in [-120, 20], from their
script) only at 416 and 444. Camera 1 alone can't tell those two apart; the tests use the first
(420-443 mm) and check what holds at either: the hand's coverage, its local smoothness in mm, and
no whole-fringe jumps from frame to frame. They do not check the absolute depth.

The whole recording: the hand moves from camera z 420 to 470 mm and back to 430 mm (median)
over the 100 frames, more than a fringe; no fixed slab holds it. The temporal tracker
(rig.decode.temporal.SequenceDecoder) decodes the first window in SLAB and every later one against
the previous window's absolute phase, through all 98 windows.

Skipped, with the reason, when FACETRACK_DATA does not name the data folder.
"""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from rig.capture import SetAssembler
from rig.decode import DecodeError, Decoder, UnwrapSettings
from rig.decode.temporal import SequenceDecoder
from rig.patterns import PatternSpec
from rig.record import Recording
from rig.record.importers import bsc_hand_spec, import_bsc_hand
from tests.data import data_path


pytestmark = pytest.mark.realdata

PROJECTOR_SIZE = (1280, 800)
PERIODS = 28.5  # fringe periods across the projector's 1280 columns (the authors' FSet)
AUTHORS_RANGE = (-110.0, 20.0)  # world z, mm
SLAB = (420.0, 443.0)  # camera z, mm: one fringe-order candidate (module docstring), 0.77-0.87 fringe deep
HAND_MODULATION = 15.0  # DN: the authors' threshold of "too dark" (BcThresh)
#: Unwrapped components anchored by the constraint: the hand sticks out of a one-fringe range by a
#: little in most frames (it moves by about 25 mm in depth over the sequence)
MODE = "geometric-unwrapped"
#: Shading steps of the fingers' sides stay joined up to 30 %; no pixels dropped round phase cuts
UNWRAP = UnwrapSettings(texture_step=0.3, texture_min_dn=8.0, cut_drop_radius=0)
#: The sets n, n + 1, n + 2 for every n here (so that neighbours can be compared): frames 0-43, over
#: which the hand stays within a fringe of depth of SLAB (at frames 43-44 it has moved out and the
#: decoder finds no clear order: no points, rather than wrong ones)
FRAMES = range(0, 42)


@pytest.fixture(scope="module")
def folder() -> Path:
    return data_path("bsc-hand/camera1/", "bsc-hand/projection_matrices.json") / "bsc-hand"


@pytest.fixture(scope="module")
def recording(folder, tmp_path_factory):
    """The folder imported as a recording (rig import --bsc-hand)."""
    path = import_bsc_hand(folder, tmp_path_factory.mktemp("bsc-hand") / "hand.h5")
    with Recording.open(path) as rec:
        yield rec


@pytest.fixture(scope="module")
def frames(recording) -> np.ndarray:
    return recording.frames[:]


@pytest.fixture(scope="module")
def calibration(recording):
    return recording.calibration


def _spec(shifts) -> PatternSpec:
    """The recording's projector, for the three shifts of one window."""
    return bsc_hand_spec().model_copy(update={"shifts": tuple(float(d) for d in shifts)})


@pytest.fixture(scope="module")
def windows(recording) -> dict:
    """Every three consecutive frames, as the sliding-window assembler gives them, by first frame."""
    assembler = SetAssembler(4, recording.spec.shifts, "sliding", window=3)
    sets = {}
    for frame in recording.iter_frames():
        for phase_set in assembler.push(frame):
            sets[int(phase_set.trigger_indices.min())] = phase_set
    return sets


@pytest.fixture(scope="module")
def scans(calibration, windows):
    decoders = {}
    out = {}
    for n in FRAMES:
        window = windows[n]
        key = tuple(np.round(window.shifts, 6))
        if key not in decoders:
            decoders[key] = Decoder(calibration, _spec(window.shifts), absolute_phase=MODE, depth_range=SLAB,
                                    min_modulation=HAND_MODULATION, unwrap=UNWRAP)
        out[n] = decoders[key].decode(window.images)
    return out


def test_the_import_keeps_every_frame_and_the_authors_rig(folder, recording, windows):
    assert recording.n_frames == 100 and recording.complete
    np.testing.assert_array_equal(recording.frames[7], cv2.imread(str(folder / "camera1" / "0007.png"),
                                                                  cv2.IMREAD_GRAYSCALE))
    matrices = json.loads((folder / "projection_matrices.json").read_text())
    for name, size in (("camera1", (640, 480)), ("projector", PROJECTOR_SIZE)):
        p = np.asarray(matrices[name], dtype=np.float64)
        world = np.array([[0.0, 0.0, -50.0, 1.0], [30.0, -40.0, 0.0, 1.0]])
        expected = world @ p.T
        expected = expected[:, :2] / expected[:, 2:] - (1.0 if name == "camera1" else 0.0)  # 1-based camera pixels
        xyz_cam = world @ recording.calibration.world_to_camera.T
        got = (recording.calibration.project_to_camera(xyz_cam[:, :3]) if name == "camera1"
               else recording.calibration.project_to_projector(xyz_cam[:, :3]))
        np.testing.assert_allclose(got, expected, atol=1e-6)
    assert sorted(windows) == list(range(98))  # every window of three consecutive frames


def test_the_authors_range_is_too_deep_for_the_constraint_alone(calibration):
    with pytest.raises(DecodeError, match=r"spans 4\.\d+-4\.\d+ fringes"):
        Decoder(calibration, _spec(bsc_hand_spec().shifts[:3]), absolute_phase="geometric",
                depth_range=AUTHORS_RANGE, depth_frame="world")


def test_the_shift_convention_matches_the_authors_formula(frames, scans):
    """The decoder's wrapped phase of frames n..n+2 against the authors' 4-step phase of n..n+3."""
    for n in (0, 13, 26, 39):
        i0, i1, i2, i3 = frames[n:n + 4].astype(np.float64)
        authors = np.pi + np.arctan2(-(i1 - i3), -(i0 - i2)) + (n % 4) * np.pi / 2
        scan = scans[n]
        error = np.angle(np.exp(1j * (scan.wrapped_phase[scan.mask] - authors[scan.mask])))
        assert np.median(np.abs(error)) < 0.15, n


def test_at_least_90_percent_of_the_hand_decodes(scans):
    """The hand's pixels: those with a fringe modulation of at least 15 DN, not saturated (the
    dark wall behind has less); each scan's ``n_usable``."""
    for n, scan in scans.items():
        assert scan.status.n_usable > 100_000, n  # the hand fills a third of the image
        assert scan.status.n_points >= 0.9 * scan.status.n_usable, (n, scan.status.n_points, scan.status.n_usable)


def test_the_points_lie_in_the_authors_range(calibration, scans):
    camera_to_world = np.linalg.inv(calibration.world_to_camera)
    for n in (0, 20, 41):
        xyz = scans[n].xyz[scans[n].mask].astype(np.float64)
        world_z = xyz @ camera_to_world[2, :3] + camera_to_world[2, 3]
        assert np.all((world_z >= AUTHORS_RANGE[0]) & (world_z <= AUTHORS_RANGE[1])), n


def test_the_hand_is_locally_smooth(scans):
    """Neighbouring pixels a fraction of a millimetre apart in depth: the sampling is about 0.2 mm
    per pixel at 420 mm, the noise about 0.1 mm; a wrong fringe order would step by 30 mm."""
    for n in (0, 14, 28, 41):
        z = scans[n].xyz[..., 2].astype(np.float64)
        steps = np.concatenate([np.abs(np.diff(z, axis=1)).ravel(), np.abs(np.diff(z, axis=0)).ravel()])
        steps = steps[np.isfinite(steps)]
        assert np.median(steps) < 0.3, (n, np.median(steps))
        assert np.mean(steps > 5.0) < 0.002, (n, np.mean(steps > 5.0))


def test_neighbouring_frames_never_differ_by_a_whole_fringe(scans):
    """Frames 1/120 s apart (the hand moves a fraction of a fringe between them): the absolute phase
    of a pixel decoded in both changes by much less than pi, except where an edge of the hand moves."""
    for n in FRAMES[:-1]:
        a, b = scans[n], scans[n + 1]
        both = a.mask & b.mask
        change = (b.absolute_phase[both] - a.absolute_phase[both]).astype(np.float64)
        assert abs(np.median(change)) < 1.0, n  # the motion: up to 0.35 rad per frame
        assert np.mean(np.abs(change) > np.pi) < 0.002, (n, np.mean(np.abs(change) > np.pi))


#: every window of the recording (98: frames n, n + 1, n + 2 for n = 0..97)
ALL_WINDOWS = range(0, 98)


@pytest.fixture(scope="module")
def tracked(calibration, windows):
    """All 98 windows through the temporal tracker, the first decoded in SLAB."""
    first = windows[0]
    seq = SequenceDecoder(Decoder(calibration, _spec(first.shifts), absolute_phase=MODE, depth_range=SLAB,
                                  min_modulation=HAND_MODULATION, unwrap=UNWRAP))
    out = {}
    for n in ALL_WINDOWS:
        out[n] = (seq.decode(windows[n].images, shifts=windows[n].shifts), seq.last_report)
    return out


@pytest.mark.slow
def test_the_hand_moves_by_more_than_a_fringe(tracked):
    """The premise: the median camera z of the hand spans more than the 30 mm of a fringe."""
    depth = [np.median(scan.xyz[..., 2][scan.mask]) for scan, _ in tracked.values()]
    assert max(depth) - min(depth) > 35.0, (min(depth), max(depth))


@pytest.mark.slow
def test_tracking_decodes_at_least_90_percent_of_the_hand_in_every_window(tracked):
    for n, (scan, report) in tracked.items():
        assert report.source == ("depth range" if n == 0 else "tracked"), n
        assert scan.status.n_usable > 100_000, n
        assert scan.status.n_points >= 0.9 * scan.status.n_usable, (n, scan.status.n_points, scan.status.n_usable)


@pytest.mark.slow
def test_tracking_agrees_with_the_fixed_slab_where_that_works(scans, tracked):
    """Frames 0-41, where SLAB holds the hand: the tracker's points have the fixed slab's absolute
    phase (the same order), where both decode. Both smooth their phase over the points each emits, so
    beside a point only one of them emits the phases differ by a little of the noise, never by an order."""
    for n in FRAMES:
        a, b = scans[n], tracked[n][0]
        both = a.mask & b.mask
        assert both.sum() >= 0.95 * a.mask.sum(), n
        difference = np.abs(b.absolute_phase[both] - a.absolute_phase[both]).astype(np.float64)
        assert np.all(difference < 0.5), (n, int(np.sum(difference >= 0.5)))  # an order apart is 2 pi
        # where both emit the same points all around (the smoothing's window and the step test beyond it),
        # the very same phase
        alike = cv2.erode((a.mask == b.mask).astype(np.uint8), np.ones((11, 11), np.uint8)).astype(bool)
        same = alike[both]
        assert same.mean() > 0.5, n
        assert np.all(difference[same] < 1e-3), (n, int(np.sum(difference[same] >= 1e-3)))


@pytest.mark.slow
def test_tracked_windows_never_differ_by_a_whole_fringe(tracked):
    """As for the fixed slab, over all 98 windows: the absolute phase of a pixel decoded in two
    neighbouring windows changes by less than pi (the motion: up to 0.4 rad per frame)."""
    for n in list(ALL_WINDOWS)[:-1]:
        a, b = tracked[n][0], tracked[n + 1][0]
        both = a.mask & b.mask
        change = (b.absolute_phase[both] - a.absolute_phase[both]).astype(np.float64)
        assert abs(np.median(change)) < 1.0, n
        assert np.mean(np.abs(change) > np.pi) < 0.002, (n, np.mean(np.abs(change) > np.pi))


@pytest.mark.slow
def test_the_tracked_hand_is_locally_smooth_and_in_the_authors_range(calibration, tracked):
    camera_to_world = np.linalg.inv(calibration.world_to_camera)
    for n, (scan, _) in tracked.items():
        z = scan.xyz[..., 2].astype(np.float64)
        steps = np.concatenate([np.abs(np.diff(z, axis=1)).ravel(), np.abs(np.diff(z, axis=0)).ravel()])
        steps = steps[np.isfinite(steps)]
        assert np.median(steps) < 0.3, (n, np.median(steps))
        assert np.mean(steps > 5.0) < 0.002, (n, np.mean(steps > 5.0))
        xyz = scan.xyz[scan.mask].astype(np.float64)
        world_z = xyz @ camera_to_world[2, :3] + camera_to_world[2, 3]
        assert np.all((world_z >= AUTHORS_RANGE[0]) & (world_z <= AUTHORS_RANGE[1])), n
