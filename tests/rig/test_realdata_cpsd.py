"""Phase-error compensation on real captures: shared/data/cpsd (README there).

The table is built from the flat ``plane`` (three-step phase of steps 01/05/09 against a
reference) and applied to the ``bust``; the judge is the bust's 12-step phase, whose gamma error
is negligible (harmonics up to the 11th cancel). Figures measured when this was written, over the
pixels with a three-step modulation above 20 DN:

* no table: 0.118 rad RMS (the data README: 0.119);
* the table as built (Zhang & Yau), 128 bins interpolated: 0.046 rad (64 bins: 0.045). The plane
  is sharper in focus than the bust, whose ripple is about 0.75 of the plane's, so a fixed
  table over-corrects;
* the table with its amplitude fitted on the bust's own phase (rig.decode.lut.fit_table_scale,
  61-pixel windows): 0.021 rad, at the noise floor (a table built from the bust itself, which
  the method can't have, gives 0.024).

Skipped, with the reason, when FACETRACK_DATA does not name the data folder.
"""

from pathlib import Path

import cv2
import numpy as np
import pytest

from rig.decode import analyze_fringes
from rig.decode.lut import (build_phase_error_table, correct_phase, correct_texture, fit_projector_gamma,
                            fit_table_scale, plane_reference_phase, texture_gain_table)
from rig.patterns import PatternSpec
from tests.data import data_path

pytestmark = pytest.mark.realdata

SHIFTS = tuple(2 * np.pi * np.array([0, 4, 8]) / 12)  # steps 01, 05, 09
MODULATED = 20.0  # DN


def _wrap(x):
    return np.angle(np.exp(1j * np.asarray(x, np.float64)))


@pytest.fixture(scope="module")
def folder() -> Path:
    return data_path("cpsd/plane/", "cpsd/bust/") / "cpsd"


def _scene(folder: Path, name: str):
    steps = []
    for j in range(1, 13):
        image = cv2.imread(str(folder / name / f"f4_s{j:02d}.png"), cv2.IMREAD_GRAYSCALE)
        if image is None:
            raise FileNotFoundError(folder / name / f"f4_s{j:02d}.png")
        steps.append(image)
    steps = np.stack(steps)
    # the authors' 12-step phase (data README), independent of the decoder's code
    delta = 2 * np.pi * np.arange(12) / 12
    twelve = -np.arctan2(np.tensordot(np.sin(delta), steps.astype(np.float64), axes=1),
                         np.tensordot(np.cos(delta), steps.astype(np.float64), axes=1))
    three = analyze_fringes(steps[[0, 4, 8]], SHIFTS)
    return steps, twelve, three


@pytest.fixture(scope="module")
def plane(folder):
    return _scene(folder, "plane")


@pytest.fixture(scope="module")
def bust(folder):
    return _scene(folder, "bust")


@pytest.fixture(scope="module")
def table(plane):
    _, twelve, three = plane
    return build_phase_error_table(three.wrapped_phase, twelve, three.modulation > MODULATED, SHIFTS)


def _rms_against_twelve(phase, scene):
    _, twelve, three = scene
    m = three.modulation > MODULATED
    return float(np.sqrt(np.mean(_wrap(phase - twelve)[m] ** 2)))


def test_the_table_from_the_plane_brings_the_bust_to_the_noise_floor(table, bust):
    _, _, three = bust
    before = _rms_against_twelve(three.wrapped_phase, bust)
    assert 0.11 < before < 0.13, before
    as_built = _rms_against_twelve(correct_phase(three.wrapped_phase, table), bust)
    assert as_built < 0.05, as_built
    scale = fit_table_scale(three.wrapped_phase, three.modulation > MODULATED, table)
    fitted = _rms_against_twelve(correct_phase(three.wrapped_phase, table, scale), bust)
    assert fitted <= 0.03, fitted
    # the bust's ripple is weaker than the plane's: the fitted amplitude is below 1 nearly everywhere
    m = three.modulation > MODULATED
    assert 0.65 < np.median(scale[m]) < 0.85


def test_the_plane_fit_reference_gives_the_same_table(plane, table):
    """The paper's way, without a 12-step capture: the board's own phase, smoothly fitted."""
    _, _, three = plane
    modulated = three.modulation > MODULATED
    reference = plane_reference_phase(three.wrapped_phase, modulated)
    assert np.isfinite(reference[modulated]).mean() > 0.95
    fitted_table = build_phase_error_table(three.wrapped_phase, reference, modulated & np.isfinite(reference),
                                           SHIFTS)
    assert np.max(np.abs(fitted_table.error - table.error)) < 0.01
    # the table's content: a third harmonic of about 0.2 rad (the README's "projector's gamma")
    centres = -np.pi + (np.arange(table.n_bins) + 0.5) * 2 * np.pi / table.n_bins
    assert 0.15 < abs(2 * np.mean(table.error * np.exp(-3j * centres))) < 0.25


def test_the_other_shift_sets_need_their_own_table(plane, table, bust):
    """Steps 02/06/10 are the same fringes shifted by pi/6: the table of 01/05/09 does not hold."""
    shifts = tuple(np.array(SHIFTS) + np.pi / 6)
    assert not table.matches(shifts)
    plane_steps, plane_twelve, _ = plane
    plane_three = analyze_fringes(plane_steps[[1, 5, 9]], shifts)
    own = build_phase_error_table(plane_three.wrapped_phase, plane_twelve, plane_three.modulation > MODULATED, shifts)
    steps, _, _ = bust
    shifted = analyze_fringes(steps[[1, 5, 9]], shifts)
    assert _rms_against_twelve(correct_phase(shifted.wrapped_phase, table), bust) > 0.15
    assert _rms_against_twelve(correct_phase(shifted.wrapped_phase, own), bust) < 0.05


def test_the_gamma_corrected_texture_loses_the_fringe_print_through(plane, bust, table):
    """Without a full-white capture to compare with: the texture's ripple at three times the fringe
    phase (the gamma's print-through), relative to the smoothed texture, falls by more than half."""
    steps, twelve, three = plane
    gamma = fit_projector_gamma(steps[[0, 4, 8]], twelve, three.modulation > MODULATED,
                                PatternSpec(shifts=SHIFTS, marker=None))
    assert 1.5 < gamma.gamma < 2.3, gamma
    assert gamma.rms_residual < 0.2 * gamma.rms_residual_linear
    _, bust_twelve, bust_three = bust
    m = bust_three.modulation > MODULATED
    phase = correct_phase(bust_three.wrapped_phase, table,
                          fit_table_scale(bust_three.wrapped_phase, m, table))
    gains = texture_gain_table(gamma.gamma, PatternSpec(shifts=SHIFTS, marker=None))
    corrected = correct_texture(bust_three.average, bust_three.modulation, phase, gains)

    def print_through(texture):
        smooth = cv2.GaussianBlur(texture.astype(np.float32), (0, 0), 6)
        ratio = (texture / np.maximum(smooth, 1) - 1)[m]
        return abs(2 * np.mean(ratio * np.exp(-3j * bust_twelve[m])))

    before, after = print_through(bust_three.texture), print_through(corrected)
    assert before > 0.05
    assert after < 0.5 * before, (before, after)
