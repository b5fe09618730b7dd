"""The whole decode of a set (rig.decode.Decoder): accuracy on exact surfaces, and bad input."""

import numpy as np
import pytest

from rig.calibration import CalibrationError
from rig.decode import CalibrationMismatchError, DecodeError, Decoder
from rig.patterns import PatternSpec
from tests.rig.decode.analytic import Plane, Sphere, render

SCENES = {
    "plane": [Plane((0, 0, 800), (0.15, -0.1, -1))],
    "sphere": [Sphere((0, 0, 820), 120)],
}


@pytest.fixture(scope="module", params=list(SCENES))
def decoded(request, decoder, calibration, spec):
    r = render(calibration, spec, SCENES[request.param], noise_sigma=1.0, rng=21)
    return request.param, r, decoder.decode(r.images)


def test_depth_error_is_within_0_2_mm(decoded):
    name, r, scan = decoded
    m = scan.mask
    along_ray = np.linalg.norm(scan.xyz[m].astype(np.float64) - r.xyz[m], axis=1)
    assert np.sqrt(np.mean(along_ray ** 2)) < 0.2, name
    assert np.sqrt(np.mean((scan.xyz[m, 2] - r.xyz[m, 2]) ** 2)) < 0.2, name


def test_no_wrong_fringe_order_and_coverage_of_the_lit_pixels(decoded):
    name, r, scan = decoded
    m = scan.mask
    assert not (m & ~r.lit).any()
    assert np.abs(scan.absolute_phase[m] - r.phase[m]).max() < np.pi
    assert (m & r.lit).sum() >= 0.95 * r.lit.sum(), name


def test_the_scan_arrays_are_organized_and_typed(decoded, calibration):
    _, r, scan = decoded
    w, h = calibration.camera_size
    assert scan.xyz.shape == (h, w, 3) and scan.xyz.dtype == np.float32
    for arr in (scan.texture, scan.quality, scan.wrapped_phase, scan.absolute_phase):
        assert arr.shape == (h, w) and arr.dtype == np.float32
    assert scan.mask.dtype == bool
    assert np.isnan(scan.xyz[~scan.mask]).all() and np.isfinite(scan.xyz[scan.mask]).all()
    assert (scan.quality[~scan.mask] == 0).all()
    # quality is the fringe modulation B in DN; texture is A + B, the image under full white
    m = scan.mask & ~r.in_marker
    assert np.abs(np.median(scan.quality[m] / r.modulation[m]) - 1) < 0.02
    white = 10.0 + 200 * 0.8 * r.modulation[m] / (200 * 0.8 * 0.5) * (0.5 + 0.5)
    assert np.abs(np.median(scan.texture[m] / white) - 1) < 0.02
    assert scan.status.n_points == scan.mask.sum()


def test_integer_float_and_list_inputs_decode_alike_and_are_not_modified(decoder, calibration, spec):
    r = render(calibration, spec, SCENES["sphere"], noise_sigma=1.5, rng=22)
    images = r.images.copy()
    a = decoder.decode(images)
    assert np.array_equal(images, r.images)
    b = decoder.decode(list(images.astype(np.float32)))
    c = decoder.decode(images.astype(np.uint16))
    for other in (b, c):
        assert np.array_equal(a.mask, other.mask)
        assert np.nanmax(np.abs(a.xyz - other.xyz)) < 1e-3


def test_pi_over_two_steps_decode(calibration):
    """Any known shifts decode, not only 2 pi / 3 (the bsc-hand captures step by pi / 2)."""
    quarter = PatternSpec(shifts=(0.0, np.pi / 2, np.pi))
    r = render(calibration, quarter, SCENES["plane"], noise_sigma=1.0, rng=23)
    scan = Decoder(calibration, quarter).decode(r.images)
    m = scan.mask
    assert scan.status.ok and m.sum() >= 0.95 * r.lit.sum()
    assert np.sqrt(np.mean((scan.xyz[m, 2] - r.xyz[m, 2]) ** 2)) < 0.2


@pytest.fixture(scope="module")
def good_images(calibration, spec):
    return render(calibration, spec, SCENES["plane"], noise_sigma=1.5, rng=24).images


@pytest.mark.parametrize("bad, expected", [
    (lambda im: im[:2], "expected 3 images"),
    (lambda im: np.concatenate([im, im[:1]]), "expected 3 images"),
    (lambda im: [im[0], im[1], im[2][:-1]], "same shape"),
    (lambda im: [im[0], im[1], im[2].astype(np.float32)], "one dtype"),
    (lambda im: im.astype(np.int64), "expected dtype"),
])
def test_malformed_images_raise_a_clear_error(decoder, good_images, bad, expected):
    with pytest.raises(DecodeError, match="images") as info:
        decoder.decode(bad(good_images))
    assert expected in str(info.value)


def test_images_of_another_camera_size_are_refused(decoder, good_images):
    with pytest.raises(CalibrationMismatchError, match="640x480 camera, got images of 320x240") as info:
        decoder.decode(good_images[:, ::2, ::2])
    assert isinstance(info.value, CalibrationError) and isinstance(info.value, DecodeError)


def test_all_dark_images_give_a_flagged_scan_or_an_error(decoder, calibration, spec, good_images):
    dark = np.full_like(good_images, 3)
    scan = decoder.decode(dark)
    assert not scan.status.ok and not scan.mask.any()
    assert any("no usable fringes" in w for w in scan.status.warnings)
    with pytest.raises(DecodeError, match="no usable fringes"):
        Decoder(calibration, spec, strict=True).decode(dark)


def test_saturated_images_give_a_flagged_scan(decoder, good_images):
    scan = decoder.decode(np.full_like(good_images, 255))
    assert not scan.status.ok and not scan.mask.any()
    assert any("saturated" in w for w in scan.status.warnings)


def test_partly_saturated_images_leave_those_pixels_out_and_say_so(decoder, good_images):
    images = good_images.copy()
    images[1, 100:140, 200:260] = 255
    scan = decoder.decode(images)
    assert scan.status.ok and scan.status.n_saturated == 40 * 60
    assert not scan.mask[100:140, 200:260].any()
    assert any("saturation" in w for w in scan.status.warnings)


def test_a_specification_without_marker_is_refused(calibration):
    with pytest.raises(DecodeError, match="marker"):
        Decoder(calibration, PatternSpec(marker=None))
