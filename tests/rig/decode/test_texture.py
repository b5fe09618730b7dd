"""The decoded texture inside the marker's crosses: as under full white, like the skin around them."""

import numpy as np
import pytest

from rig.decode.fringe import analyze_fringes
from rig.decode.lut import texture_gain_table
from rig.decode.texture import cross_texture_model, uncross_texture
from rig.patterns import PatternSpec
from tests.rig.decode.face_truth import TIMES, capture_face, cross_pixels


def _full_white(renderer, scene, spec):
    """(H, W) float32, DN: the noiseless image of the scene under a full-white projector."""
    white = np.full((1, spec.height, spec.width), 255, np.uint8)
    return renderer.render_set(scene, white, [TIMES[1]], rng=0).truth.images[0]


@pytest.mark.parametrize("pose", [{}, {"yaw_deg": 20.0, "distance_mm": 900.0}])
def test_the_crosses_leave_no_mark_on_the_texture(face, renderer, spec, decoder, pose):
    scene, captured = capture_face(face, renderer, spec, pose, seed=5)
    scan = decoder.decode(captured.images)
    on, near = cross_pixels(captured.truth, spec, scan.mask)
    assert on.sum() > 300  # the main and the forehead crosses fall on the face
    ratio = scan.texture / np.maximum(_full_white(renderer, scene, spec), 1.0)
    elsewhere = scan.mask & ~near
    ratio /= np.median(ratio[elsewhere])
    # the fringes at half the modulation made it 0.77 of the skin around
    assert abs(np.median(ratio[on]) - 1) < 0.01
    # on a cross the texture is A + 2 B, whose noise is sqrt(1/3 + 4 * 2/3) = sqrt(3) times that of
    # A + B (sigma / sqrt(3) in A, sigma sqrt(2/3) in B): the crosses and their borders no rougher
    # than that (9x before), i.e. no bias left at the borders beyond the noise
    rms = lambda r: float(np.sqrt(np.mean((r - 1) ** 2)))  # noqa: E731
    assert rms(ratio[near]) < np.sqrt(3) * rms(ratio[elsewhere])


def test_the_texture_off_the_crosses_is_the_fringe_kernels(face, renderer, spec, decoder):
    _, captured = capture_face(face, renderer, spec, {"pitch_deg": -6.0}, seed=6)
    scan = decoder.decode(captured.images)
    f = analyze_fringes(captured.images, spec.shifts)
    _, near = cross_pixels(captured.truth, spec, scan.mask)
    np.testing.assert_array_equal(scan.texture[~near], f.texture[~near])
    assert (scan.texture[near] != f.texture[near]).mean() > 0.5


def test_the_level_tables_are_the_patterns(calibration, spec):
    linear = cross_texture_model(calibration, spec, (400.0, 1600.0))
    # I = offset + modulation m cos(...): average the offset, modulation m times the fringes'
    np.testing.assert_allclose(linear.levels[:, 0], spec.offset, atol=1e-12)
    np.testing.assert_allclose(linear.levels[0, 1], spec.modulation, atol=1e-12)
    np.testing.assert_allclose(linear.levels[1, 1], spec.modulation * spec.marker.contrast, atol=1e-12)
    # with a gamma the gain to full white outside the crosses is the lut's
    gamma = cross_texture_model(calibration, spec, (400.0, 1600.0), gamma=2.2)
    a, b = gamma.levels[0]
    np.testing.assert_allclose((1 - a) / b, texture_gain_table(2.2, spec), rtol=1e-12)
    # each cross the camera can see is seen on a band of camera rows inside the image, the main one around
    # its middle; the lattice's crosses off the camera's view on no row
    assert linear.centers.shape == (len(spec.marker_centers()), 2)
    seen = linear.rows[:, 1] > linear.rows[:, 0]
    assert np.all((linear.rows[seen, 0] >= 0) & (linear.rows[seen, 1] <= 480))
    assert np.all(linear.rows[~seen, 1] == linear.rows[~seen, 0])
    assert seen.sum() >= 0.75 * len(seen)
    assert linear.rows[0, 0] < 240 < linear.rows[0, 1]


def test_no_marker_no_change(calibration):
    spec = PatternSpec(marker=None)
    model = cross_texture_model(calibration, spec, (400.0, 1600.0))
    rng = np.random.default_rng(0)
    texture = rng.uniform(10, 200, (480, 640)).astype(np.float32)
    xyz = np.zeros((480, 640, 3), np.float32)
    xyz[..., 2] = 800
    out = uncross_texture(texture, texture / 2, texture / 2, np.zeros_like(texture), xyz, np.full_like(texture, 100.0),
                          model)
    np.testing.assert_array_equal(out, texture)
    assert out is not texture


def test_bad_input_is_named(calibration, spec):
    model = cross_texture_model(calibration, spec, (400.0, 1600.0))
    texture = np.zeros((480, 640), np.float32)
    xyz = np.zeros((480, 640, 3), np.float32)
    with pytest.raises(ValueError, match="modulation"):
        uncross_texture(texture, texture, texture[:, :10], texture, xyz, texture, model)
    with pytest.raises(ValueError, match="xyz"):
        uncross_texture(texture, texture, texture, texture, xyz[..., :2], texture, model)
    with pytest.raises(ValueError, match="edge_width"):
        cross_texture_model(calibration, spec, (400.0, 1600.0), edge_width=0.0)
    with pytest.raises(ValueError, match="gamma"):
        cross_texture_model(calibration, spec, (400.0, 1600.0), gamma=-1.0)
