"""Wrapped phase, average intensity and modulation from phase-shifted images (rig.decode.fringe)."""

import numpy as np
import pytest

from rig.decode import DecodeError, analyze_fringes
from rig.decode._kernels import fast_atan2
from tests.rig.decode.analytic import Plane, render


def _synthetic(shifts, rng, shape=(40, 60)):
    phase = rng.uniform(-np.pi, np.pi, shape)
    a = rng.uniform(40, 120, shape)
    b = rng.uniform(10, 35, shape)
    images = np.stack([a + b * np.cos(phase + d) for d in shifts])
    return images, phase, a, b


def _wrap(x):
    return np.angle(np.exp(1j * x))


@pytest.mark.parametrize("shifts", [
    (-2 * np.pi / 3, 0.0, 2 * np.pi / 3),          # the rig's three steps
    (0.0, np.pi / 2, np.pi),                         # pi/2 steps (the bsc-hand captures)
    (0.3, 1.9, 4.4),                                 # any three distinct shifts
    (0.0, np.pi / 2, np.pi, 3 * np.pi / 2),          # four steps
    (0.1, 1.3, 2.2, 3.9, 5.0),                       # five irregular steps
])
def test_wrapped_phase_average_and_modulation_of_any_known_shifts(shifts):
    images, phase, a, b = _synthetic(shifts, np.random.default_rng(1))
    f = analyze_fringes(images, shifts)
    assert f.wrapped_phase.dtype == np.float32 and f.wrapped_phase.shape == phase.shape
    assert np.abs(_wrap(f.wrapped_phase - phase)).max() < 2e-5
    assert np.abs(f.average - a).max() < 1e-3
    assert np.abs(f.modulation - b).max() < 1e-3
    assert np.abs(f.texture - (a + b)).max() < 2e-3
    assert np.abs(f.data_modulation - b / a).max() < 1e-5
    assert f.valid.all() and not f.saturated.any()


def test_a_wrong_shift_sign_gives_another_phase():
    shifts = (0.0, np.pi / 2, np.pi)
    images, phase, _, _ = _synthetic(shifts, np.random.default_rng(2))
    wrong = analyze_fringes(images, [-s for s in shifts])
    assert np.median(np.abs(_wrap(wrong.wrapped_phase - phase))) > 1.0


def test_fast_atan2_matches_arctan2():
    y, x = np.meshgrid(np.linspace(-3, 3, 301), np.linspace(-3, 3, 299))
    y, x = y.astype(np.float32).ravel(), x.astype(np.float32).ravel()
    keep = np.hypot(x, y) > 1e-3
    got = np.array([fast_atan2(np.float32(b), np.float32(a)) for a, b in zip(x[keep], y[keep])])
    assert np.abs(_wrap(got - np.arctan2(y[keep], x[keep]))).max() < 3e-6


def test_phase_noise_is_at_the_three_step_floor(calibration, spec):
    """sigma_phi = sqrt(2/3) sigma / B for three equal steps, within 10 %."""
    sigma = 2.0
    r = render(calibration, spec, [Plane((0, 0, 800), (0.2, -0.1, -1))], noise_sigma=sigma, quantize=False, rng=7)
    f = analyze_fringes(r.images, spec.shifts)
    m = r.lit & ~r.in_marker
    err = _wrap(f.wrapped_phase[m] - r.phase[m])
    floor = np.sqrt(2 / 3) * sigma / r.modulation[m]
    ratio = np.sqrt(np.mean(err ** 2)) / np.sqrt(np.mean(floor ** 2))
    assert 0.9 < ratio < 1.1, ratio


def test_saturated_pixels_are_flagged_and_not_valid():
    shifts = (-2 * np.pi / 3, 0.0, 2 * np.pi / 3)
    images, _, _, _ = _synthetic(shifts, np.random.default_rng(3))
    images = np.clip(np.rint(images), 0, 255).astype(np.uint8)
    images[1, 5, 7] = 255
    f = analyze_fringes(images, shifts)
    assert f.saturated[5, 7] and not f.valid[5, 7]
    assert f.saturated.sum() == 1
    sixteen = images.astype(np.uint16) * 257
    sixteen[0, 2, 3] = 65535
    f16 = analyze_fringes(sixteen, shifts)
    assert f16.saturated[2, 3] and f16.saturated[5, 7] and f16.saturated.sum() == 2
    assert not analyze_fringes(images.astype(np.float32), shifts).saturated.any()  # floats: no level known
    assert analyze_fringes(images.astype(np.float32), shifts, saturation_level=255).saturated[5, 7]


def test_min_modulation_marks_pixels_without_fringes():
    shifts = (-2 * np.pi / 3, 0.0, 2 * np.pi / 3)
    images, _, _, b = _synthetic(shifts, np.random.default_rng(4))
    f = analyze_fringes(images, shifts, min_modulation=20)
    assert np.array_equal(f.valid, b >= 20)


def test_integer_and_float_inputs_agree_and_are_not_modified():
    shifts = (-2 * np.pi / 3, 0.0, 2 * np.pi / 3)
    images, _, _, _ = _synthetic(shifts, np.random.default_rng(5))
    u8 = np.clip(np.rint(images), 0, 255).astype(np.uint8)
    before = u8.copy()
    a = analyze_fringes(u8, shifts)
    b = analyze_fringes(list(u8.astype(np.float64)), shifts)
    c = analyze_fringes(u8.astype(np.uint16), shifts)
    assert np.array_equal(u8, before)
    assert np.abs(_wrap(a.wrapped_phase - b.wrapped_phase)).max() < 1e-5
    assert np.array_equal(a.wrapped_phase, c.wrapped_phase)


@pytest.mark.parametrize("images, expected", [
    (lambda im: im[:2], "expected 3 images"),
    (lambda im: list(im) + [im[0]], "expected 3 images"),
    (lambda im: [im[0], im[1], im[2][:, :-1]], "same shape"),
    (lambda im: [im[0], im[1], im[2].astype(np.uint16)], "one dtype"),
    (lambda im: im.astype(np.int32), "expected dtype uint8, uint16, float32 or float64"),
    (lambda im: im.astype(bool), "expected dtype"),
    (lambda im: np.where(np.arange(im.size).reshape(im.shape) == 5, np.nan, im.astype(float)), "finite"),
    (lambda im: im[0], "(N, H, W)"),
    (lambda im: [im[0].ravel()] * 3, "2-D"),
])
def test_bad_images_get_a_clear_error(images, expected):
    shifts = (-2 * np.pi / 3, 0.0, 2 * np.pi / 3)
    im, _, _, _ = _synthetic(shifts, np.random.default_rng(6))
    im = np.clip(np.rint(im), 0, 255).astype(np.uint8)
    with pytest.raises(DecodeError, match="images") as info:
        analyze_fringes(images(im), shifts)
    assert expected in str(info.value)


def test_shifts_that_do_not_determine_the_phase_are_refused():
    im = np.zeros((3, 4, 4), np.uint8)
    with pytest.raises(DecodeError, match="shifts"):
        analyze_fringes(im, (0.0, 0.0, 2 * np.pi))


@pytest.mark.parametrize("n_images", [3, 4])
def test_the_fringe_kernel_counts_and_spans_match_its_flags(n_images):
    """The decoder's kernel gives, with the flags, their counts and each row's span of valid pixels
    (first and last valid column + 1 in padded coordinates; rows without one: lo > hi)."""
    from rig.decode._workspace import Workspace
    from rig.decode.fringe import _padded_fringes, shift_pseudo_inverse

    rng = np.random.default_rng(5)
    shifts = np.arange(n_images) * 2 * np.pi / n_images
    images, _, _, _ = _synthetic(shifts, rng, shape=(50, 77))
    images = np.clip(images, 0, 255).astype(np.uint8)
    images[:, 3:9, 10:20] = 255                     # saturated
    images[:, 20, :] = 90                           # a row without fringes
    images[:, 30:33, 5:70] = 100                    # no fringes inside, fringes at both ends
    images[0, 40, 60] = 255                         # one saturated pixel in one image
    pinv = shift_pseudo_inverse(shifts)
    h, w = images.shape[1:]
    ws = Workspace(h, w)
    f = _padded_fringes(images, pinv, 8.0, 255.0, ws)
    ref = analyze_fringes(images, shifts, min_modulation=8.0)
    valid = f.valid_pad[1:-1, 1:-1].astype(bool)
    assert np.array_equal(valid, ref.valid)
    assert f.n_valid == valid.sum() and f.n_saturated == ref.saturated.sum() == 6 * 10 + 1
    assert not valid[20].any() and valid[31, :5].any() and valid[31, 70:].any()
    ws_lo, ws_hi = ws.row_lo, ws.row_hi
    for i in range(h):
        cols = np.flatnonzero(valid[i])
        if cols.size:
            assert (ws_lo[i + 1], ws_hi[i + 1]) == (cols[0] + 1, cols[-1] + 1), i
        else:
            assert ws_lo[i + 1] > ws_hi[i + 1], i
    assert ws_lo[0] > ws_hi[0] and ws_lo[h + 1] > ws_hi[h + 1]

