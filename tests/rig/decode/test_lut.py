"""Phase-error compensation (rig.decode.lut) on the simulated rig with a projector gamma of 2.2.

The issue's figure: with the table built from flat-board captures, the phase error falls at
least 5x. The truth is the simulator's projector coordinate of every pixel.
"""

import numpy as np
import pytest

from rig.calibration import CalibrationError, load_calibration, save_calibration
from rig.decode import DecodeError, Decoder, analyze_fringes
from rig.decode.lut import (PhaseErrorTable, build_phase_error_table, calibrate_phase_error, correct_phase,
                            fit_table_scale, phase_error_table_of)
from rig.patterns import PatternSpec, fringe_patterns
from rig.sim.render import Renderer, RenderSettings
from rig.sim.scenes import plane_scene, sphere_scene
from tests.rig.decode.face_truth import cross_pixels

TIMES = [0.0, 1 / 120, 2 / 120]
GAMMA = 2.2


def _wrap(x):
    return np.angle(np.exp(1j * np.asarray(x, np.float64)))


def _true_phase(rendered, spec):
    return 2 * np.pi * rendered.truth.projector_uv[..., 0].astype(np.float64) / spec.pitch


@pytest.fixture(scope="module")
def renderer(calibration):
    return Renderer(calibration, RenderSettings(projector_gamma=GAMMA))


@pytest.fixture(scope="module")
def boards(renderer, spec):
    patterns = fringe_patterns(spec)
    poses = [(800.0, (0.0, 0.0)), (760.0, (15.0, 5.0))]
    return [renderer.render_set(plane_scene(distance=d, tilt_deg=t), patterns, TIMES, rng=i)
            for i, (d, t) in enumerate(poses)]


@pytest.fixture(scope="module")
def phase_calibration(boards, spec):
    """The lab's procedure: the board's own smooth fit as the reference (no truth)."""
    return calibrate_phase_error([b.images for b in boards], spec)


@pytest.fixture(scope="module")
def scenes(renderer, spec):
    patterns = fringe_patterns(spec)
    return {"sphere": renderer.render_set(sphere_scene(), patterns, TIMES, rng=11),
            "tilted plane": renderer.render_set(plane_scene(distance=820.0, tilt_deg=(-20.0, 10.0)), patterns,
                                                TIMES, rng=12)}


def test_the_board_fit_gives_the_table_of_the_true_phase(boards, spec, phase_calibration):
    truth = calibrate_phase_error([b.images for b in boards], spec,
                                  reference_phases=[_true_phase(b, spec) for b in boards])
    assert np.max(np.abs(phase_calibration.table.error - truth.table.error)) < 0.003
    # gamma 2.2 bends the fringes: a table of about 0.2 rad RMS, mostly the third harmonic
    centres = -np.pi + (np.arange(truth.table.n_bins) + 0.5) * 2 * np.pi / truth.table.n_bins
    third = 2 * np.mean(truth.table.error * np.exp(-3j * centres))
    assert 0.15 < np.sqrt(np.mean(truth.table.error ** 2)) < 0.3
    assert abs(third) > 0.15


def test_the_projector_gamma_is_recovered(phase_calibration):
    assert abs(phase_calibration.gamma.gamma - GAMMA) < 0.05, phase_calibration.gamma
    assert phase_calibration.gamma.rms_residual < 0.2 * phase_calibration.gamma.rms_residual_linear


@pytest.fixture(scope="module")
def decoders(calibration, spec, phase_calibration):
    corrected = phase_calibration.apply_to(calibration)
    return Decoder(calibration, spec), Decoder(corrected, spec)


@pytest.mark.parametrize("name", ["sphere", "tilted plane"])
def test_the_phase_error_falls_at_least_5x_with_the_table(scenes, spec, decoders, name):
    rendered = scenes[name]
    plain, corrected = decoders
    truth = _true_phase(rendered, spec)
    a, b = plain.decode(rendered.images), corrected.decode(rendered.images)
    valid = analyze_fringes(rendered.images, spec.shifts, min_modulation=plain.min_modulation).valid
    m = valid & rendered.truth.lit
    before = np.sqrt(np.mean(_wrap(a.wrapped_phase - truth)[m] ** 2))
    after = np.sqrt(np.mean(_wrap(b.wrapped_phase - truth)[m] ** 2))
    assert before > 0.15
    assert before / after >= 5.0, (before, after)
    # the systematic part of the fringes alone (noiseless images, off the marker's crosses, whose levels
    # differ): the table takes out more than 95 % of it
    m &= ~cross_pixels(rendered.truth, spec, m)[1]
    f = analyze_fringes(rendered.truth.images, spec.shifts, min_modulation=8)
    sys_before = np.sqrt(np.mean(_wrap(f.wrapped_phase - truth)[m] ** 2))
    sys_after = np.sqrt(np.mean(_wrap(correct_phase(f.wrapped_phase, corrected.phase_error_table) - truth)[m] ** 2))
    assert sys_before / sys_after > 20, (sys_before, sys_after)


def test_the_depth_ripple_goes_with_the_table(scenes, decoders):
    rendered = scenes["tilted plane"]
    plain, corrected = decoders
    a, b = plain.decode(rendered.images), corrected.decode(rendered.images)
    assert a.status.ok and b.status.ok, (a.status.warnings, b.status.warnings)
    m = a.mask & b.mask & rendered.truth.lit
    depth_before = np.linalg.norm(a.xyz[m] - rendered.truth.xyz[m], axis=1)
    depth_after = np.linalg.norm(b.xyz[m] - rendered.truth.xyz[m], axis=1)
    assert np.sqrt(np.mean(depth_after ** 2)) < 0.3 * np.sqrt(np.mean(depth_before ** 2))


def test_the_texture_is_corrected_for_the_gamma(scenes, renderer, spec, decoders):
    """The texture is the image under a full-white projection, without the fringes' print-through."""
    rendered = scenes["sphere"]
    plain, corrected = decoders
    geometry = renderer.geometry(sphere_scene().mesh_at(0.0))
    full_white = np.full((1,) + fringe_patterns(spec).shape[1:], 255, np.uint8)
    white = renderer.radiance(geometry, renderer.emitted(full_white))[0].astype(np.float64)
    a, b = plain.decode(rendered.images), corrected.decode(rendered.images)
    valid = analyze_fringes(rendered.images, spec.shifts, min_modulation=plain.min_modulation).valid
    m = valid & rendered.truth.lit & (white > 60)
    rel_before = np.sqrt(np.mean((a.texture[m] / white[m] - 1) ** 2))
    rel_after = np.sqrt(np.mean((b.texture[m] / white[m] - 1) ** 2))
    assert rel_before > 0.1
    assert rel_after < 0.03, (rel_before, rel_after)


def test_fitted_amplitude_follows_a_weaker_ripple(scenes, spec, phase_calibration):
    """A scene whose ripple is 0.7 of the board's (as with another focus): the fitted scale finds it."""
    rendered = scenes["tilted plane"]
    table = phase_calibration.table
    strong = PhaseErrorTable(table.error / 0.7, table.shifts)
    f = analyze_fringes(rendered.images, spec.shifts, min_modulation=8)
    m = f.valid & rendered.truth.lit
    scale = fit_table_scale(f.wrapped_phase, f.valid, strong, window=None)
    assert abs(scale - 0.7) < 0.05, scale
    truth = _true_phase(rendered, spec)
    as_built = np.sqrt(np.mean(_wrap(correct_phase(f.wrapped_phase, strong) - truth)[m] ** 2))
    local = fit_table_scale(f.wrapped_phase, f.valid, strong)
    fitted = np.sqrt(np.mean(_wrap(correct_phase(f.wrapped_phase, strong, local) - truth)[m] ** 2))
    assert fitted < 0.6 * as_built, (as_built, fitted)


def test_the_table_is_stored_with_the_calibration(tmp_path, calibration, phase_calibration):
    path = tmp_path / "cal.yaml"
    save_calibration(phase_calibration.apply_to(calibration), path)
    loaded = load_calibration(path)
    table = phase_error_table_of(loaded)
    np.testing.assert_array_equal(table.error, phase_calibration.table.error)
    np.testing.assert_array_equal(table.shifts, phase_calibration.table.shifts)
    assert loaded.projector_gamma == pytest.approx(phase_calibration.gamma.gamma)
    # a file without the table still loads, and decodes without correction
    save_calibration(calibration, path)
    assert load_calibration(path).phase_lut is None and phase_error_table_of(load_calibration(path)) is None


def _file_with(tmp_path, calibration, extra: str):
    path = tmp_path / "cal.yaml"
    save_calibration(calibration, path)
    path.write_text(path.read_text() + extra)
    return path


@pytest.mark.parametrize("extra, words", [
    ("phase_lut: [0.1, 0.2, 0.1]\nphase_lut_shifts: [-2.0944, 0.0, 2.0944]\n", "at least 8"),
    ("phase_lut: [0.1, 0.2, 0.1, 0.0, -0.1, -0.2, -0.1, 0.0]\n", "both or neither"),
    ("phase_lut: [0.1, 0.2, 0.1, 0.0, -0.1, -0.2, -0.1, 5.0]\nphase_lut_shifts: [-2.0944, 0.0, 2.0944]\n",
     "within +-1 rad"),
    ("phase_lut: [0.1, 0.2, 0.1, 0.0, -0.1, -0.2, -0.1, .nan]\nphase_lut_shifts: [-2.0944, 0.0, 2.0944]\n",
     "NaN"),
    ("phase_lut: abc\nphase_lut_shifts: [-2.0944, 0.0, 2.0944]\n", "phase_lut"),
    ("projector_gamma: -1.0\n", "projector_gamma"),
])
def test_a_malformed_table_gives_a_clear_error(tmp_path, calibration, extra, words):
    path = _file_with(tmp_path, calibration, extra)
    with pytest.raises(CalibrationError, match="phase_lut|projector_gamma") as info:
        load_calibration(path)
    assert words in str(info.value)
    assert str(path) in str(info.value)


def test_the_decoder_refuses_a_table_of_other_shifts(calibration, phase_calibration):
    other = PatternSpec(shifts=(0.0, 2 * np.pi / 3, 4 * np.pi / 3))
    with pytest.raises(DecodeError, match="shifts"):
        Decoder(phase_calibration.apply_to(calibration), other)
    with pytest.raises(DecodeError, match="phase_lut"):
        Decoder(calibration, phase_correction="table")
    with pytest.raises(DecodeError, match="phase_correction"):
        Decoder(calibration, phase_correction="sometimes")


def test_build_rejects_a_wrong_reference_and_empty_bins():
    rng = np.random.default_rng(0)
    phi = rng.uniform(-np.pi, np.pi, (50, 50))
    shifts = (-2 * np.pi / 3, 0.0, 2 * np.pi / 3)
    ok = np.ones_like(phi, bool)
    table = build_phase_error_table(phi, phi - 0.05 * np.sin(3 * phi), ok, shifts, n_bins=32)
    centres = -np.pi + (np.arange(32) + 0.5) * 2 * np.pi / 32
    np.testing.assert_allclose(table.error, 0.05 * np.sin(3 * centres), atol=0.006)
    with pytest.raises(DecodeError, match="within"):
        build_phase_error_table(phi, phi + 2.0, ok, shifts, n_bins=32)
    with pytest.raises(DecodeError, match="bins"):
        build_phase_error_table(phi, phi, np.abs(phi) < 1.0, shifts, n_bins=32)


def test_the_decoder_fits_the_amplitude_when_asked(calibration, spec, scenes, phase_calibration):
    """phase_correction="fitted": on the simulator, where board and scene share the focus, the
    fitted amplitude is about 1 and the phase as good as with the table as built."""
    rendered = scenes["tilted plane"]
    table_decoder = Decoder(phase_calibration.apply_to(calibration), spec)
    fitted_decoder = Decoder(phase_calibration.apply_to(calibration), spec, phase_correction="fitted")
    assert table_decoder.phase_correction == "table" and fitted_decoder.phase_correction == "fitted"
    truth = _true_phase(rendered, spec)
    a, b = table_decoder.decode(rendered.images), fitted_decoder.decode(rendered.images)
    m = a.mask & b.mask & rendered.truth.lit
    rms_table = np.sqrt(np.mean(_wrap(a.wrapped_phase - truth)[m] ** 2))
    rms_fitted = np.sqrt(np.mean(_wrap(b.wrapped_phase - truth)[m] ** 2))
    assert rms_fitted < 1.1 * rms_table, (rms_table, rms_fitted)
