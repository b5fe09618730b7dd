"""Phase smoothing (rig.decode.smooth): a local plane fit that averages the camera's noise out of the
absolute phase without shifting it at holes and edges, and without mixing two surfaces across a step."""

import numpy as np
import pytest

from rig.decode import Decoder
from rig.decode.smooth import smooth_phase
from rig.demo import scan_accuracy
from rig.patterns import fringe_patterns
from rig.sim.render import Renderer
from rig.sim.scenes import face_scene, plane_scene

TIMES = [0.0, 1 / 120, 2 / 120]


def _fringe_plane(h=120, w=160, slope_x=0.45, slope_y=0.03):
    """An absolute phase rising as fringes do across the image (about 2 pi per 14 px), rad."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    return 40.0 + slope_x * x + slope_y * y


def _holey_mask(shape, rng):
    """Emitted pixels with a silhouette, round holes and scattered dropouts."""
    h, w = shape
    y, x = np.mgrid[0:h, 0:w]
    mask = ((x - w / 2) / (0.45 * w)) ** 2 + ((y - h / 2) / (0.45 * h)) ** 2 < 1
    for cy, cx, r in ((40, 50, 6), (80, 110, 4), (60, 80, 2)):
        mask &= (x - cx) ** 2 + (y - cy) ** 2 > r ** 2
    return mask & (rng.random(shape) > 0.05)


def test_a_plane_of_phase_comes_back_unchanged_at_holes_and_edges_too():
    """A mean over a window cut by a hole shifts by the fringes' slope (0.45 rad a pixel); the plane fit
    must not: every emitted pixel, the ones at the silhouette and the holes included."""
    rng = np.random.default_rng(0)
    phase = _fringe_plane()
    mask = _holey_mask(phase.shape, rng)
    out = smooth_phase(np.where(mask, phase, np.nan).astype(np.float32), mask, 1.5)
    assert np.abs(out[mask] - phase[mask]).max() < 2e-3
    assert np.isnan(out[~mask]).all()  # nothing is made where nothing was emitted


def test_the_phase_noise_falls_about_threefold():
    rng = np.random.default_rng(1)
    phase = _fringe_plane()
    mask = _holey_mask(phase.shape, rng)
    noisy = phase + rng.normal(0.0, 0.05, phase.shape)
    out = smooth_phase(noisy, mask, 1.5)
    before = np.sqrt(np.mean((noisy - phase)[mask] ** 2))
    after = np.sqrt(np.mean((out - phase)[mask] ** 2))
    assert after < 0.45 * before
    # at the edges too, where fewer neighbours are left
    edge = mask & ~np.pad(mask[2:, :] & mask[:-2, :], ((1, 1), (0, 0)), constant_values=False)
    assert np.sqrt(np.mean((out - phase)[edge] ** 2)) < 0.8 * before


def test_two_surfaces_are_not_averaged_across_the_step_between_them():
    """An occluding edge: the right half's phase 3 rad above the left's (plus noise). The pixels beside
    the step keep their own surface's phase."""
    rng = np.random.default_rng(2)
    phase = _fringe_plane()
    phase[:, 80:] += 3.0
    mask = np.ones(phase.shape, bool)
    noisy = phase + rng.normal(0.0, 0.03, phase.shape)
    out = smooth_phase(noisy, mask, 1.5)
    beside = np.zeros(phase.shape, bool)
    beside[5:-5, 76:84] = True
    assert np.abs(out - phase)[beside].max() < 0.15  # a mixed pixel would be ~1 rad or more off


@pytest.mark.parametrize("sigma", [0.0, -1.0, float("nan")])
def test_a_sigma_that_is_not_positive_is_refused(sigma):
    with pytest.raises(ValueError, match="sigma_px"):
        smooth_phase(np.zeros((4, 4)), np.ones((4, 4), bool), sigma)


def test_arrays_of_two_shapes_are_refused():
    with pytest.raises(ValueError, match="one shape"):
        smooth_phase(np.zeros((4, 4)), np.ones((4, 5), bool), 1.0)


@pytest.mark.parametrize("scene", [plane_scene(distance=800.0), face_scene()], ids=["plane", "face"])
def test_the_decoder_s_depth_is_nearer_the_truth_with_smoothing(calibration, spec, scene):
    """Simulated rig, true calibration: the smoothed scan has the same points, the same fringe
    orders, and a lower depth RMS against the renderer's truth."""
    rendered = Renderer(calibration).render_set(scene, fringe_patterns(spec), TIMES, rng=3)
    raw = Decoder(calibration, spec, phase_smoothing_px=0).decode(rendered.images)
    smooth = Decoder(calibration, spec).decode(rendered.images)
    a, b = scan_accuracy(raw, rendered.truth, spec), scan_accuracy(smooth, rendered.truth, spec)
    assert np.array_equal(raw.mask, smooth.mask)
    assert a.wrong_fringe_orders == b.wrong_fringe_orders == 0
    assert b.depth_rms_mm < 0.8 * a.depth_rms_mm


def test_a_negative_smoothing_is_refused(calibration, spec):
    from rig.decode import DecodeError

    with pytest.raises(DecodeError, match="phase_smoothing_px"):
        Decoder(calibration, spec, phase_smoothing_px=-1)
