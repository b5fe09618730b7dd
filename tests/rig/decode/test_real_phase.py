"""The wrapped phase of real captured fringe images (shared/data, README there).

Unwrapping the same captures: tests/rig/decode/test_real_data.py.

Skipped, with the reason, when FACETRACK_DATA does not name the data folder.
"""

from pathlib import Path

import cv2
import numpy as np
import pytest

from rig.decode.fringe import analyze_fringes
from tests.data import data_path

pytestmark = pytest.mark.realdata


@pytest.fixture(scope="module")
def data() -> Path:
    return data_path("cpsd/", "bsc-hand/")


def _read(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise FileNotFoundError(path)
    return image


@pytest.fixture(scope="module")
def bust(data):
    folder = data / "cpsd" / "bust"
    steps = np.stack([_read(folder / f"f4_s{j:02d}.png") for j in range(1, 13)])
    reference = np.load(folder / "reference_unwrapped_phase.npy")
    mask = _read(folder / "mask.png") > 0
    return steps, reference, mask


def _twelve_step_phase(steps: np.ndarray) -> np.ndarray:
    """The authors' 12-step wrapped phase (data README), computed independently of the decoder."""
    delta = 2 * np.pi * np.arange(12) / 12
    s = np.tensordot(np.sin(delta), steps.astype(np.float64), axes=1)
    c = np.tensordot(np.cos(delta), steps.astype(np.float64), axes=1)
    return -np.arctan2(s, c)


def _wrap(x):
    return np.angle(np.exp(1j * x))


def test_cpsd_three_step_phase_matches_twelve_step_within_the_gamma_error(bust):
    steps, _, _ = bust
    shifts = 2 * np.pi * np.array([0, 4, 8]) / 12  # steps 01, 05, 09
    fringes = analyze_fringes(steps[[0, 4, 8]], shifts)
    error = _wrap(fringes.wrapped_phase - _twelve_step_phase(steps))
    modulated = fringes.modulation > 20
    rms = np.sqrt(np.mean(error[modulated] ** 2))
    # Known figure (data README): 0.119 rad, dominated by the projector's gamma.
    assert 0.10 < rms < 0.135, rms
    # The other three-step sets are the same fringes shifted by pi/6 each: same error level.
    fringes_b = analyze_fringes(steps[[1, 5, 9]], shifts + np.pi / 6)
    rms_b = np.sqrt(np.mean(_wrap(fringes_b.wrapped_phase - _twelve_step_phase(steps))[modulated] ** 2))
    assert 0.08 < rms_b < 0.15, rms_b


def test_bsc_hand_pi_over_two_steps_decode(data):
    """Three consecutive frames of the looping pi/2 sequence give the authors' 4-frame phase."""
    folder = data / "bsc-hand" / "camera1"
    frames = np.stack([_read(folder / f"{n:04d}.png") for n in range(12, 16)]).astype(np.float64)
    i = 12
    i0, i1, i2, i3 = frames
    authors = np.pi + np.arctan2(-(i1 - i3), -(i0 - i2)) + (i % 4) * np.pi / 2
    # Frame n carries the shift -n pi/2 in facetrack's convention I = A + B cos(phi + delta).
    shifts = [-(i + k) * np.pi / 2 for k in range(3)]
    fringes = analyze_fringes(frames[:3], shifts, min_modulation=10)
    lit = fringes.valid
    assert lit.mean() > 0.3
    error = np.abs(_wrap(fringes.wrapped_phase - authors))[lit]
    # The hand moves between frames and the two estimators weigh the frames differently,
    # so they differ by motion error; a wrong shift sign would differ by ~pi.
    assert np.median(error) < 0.2
    wrong = analyze_fringes(frames[:3], [-s for s in shifts], min_modulation=10)
    assert np.median(np.abs(_wrap(wrong.wrapped_phase - authors))[lit]) > 1.0
