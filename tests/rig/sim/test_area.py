"""Integrating pixels (rig.sim.area) against the point-sampling renderer and the box filter's response."""

import math

import cv2
import numpy as np
import pytest

from rig.calibration import Calibration
from rig.patterns import PatternSpec, fringe_patterns
from rig.sim.area import AreaRenderer, exposure_gain, supersampled_calibration
from rig.sim.calibration import simulated_calibration
from rig.sim.render import Renderer, RenderSettings
from rig.sim.scenes import plane_scene

TIMES = [0.0, 0.01, 0.02]
#: No projector blur: the fringe's own shape is what the pixels integrate.
SHARP = RenderSettings(projector_blur_px=0.0)


def _modulation(images: np.ndarray, spec: PatternSpec) -> np.ndarray:
    """(H, W) three-step modulation B of noiseless images."""
    coef = np.linalg.pinv(spec.shift_matrix()) @ images.reshape(len(images), -1).astype(np.float64)
    return np.hypot(coef[1], coef[2]).reshape(images.shape[1:])


def _interior(lit: np.ndarray, margin: int) -> np.ndarray:
    return cv2.erode(lit.astype(np.uint8), np.ones((2 * margin + 1, 2 * margin + 1), np.uint8)).astype(bool)


def test_the_supersampled_camera_sees_the_same_rays():
    cal = simulated_calibration()
    fine = supersampled_calibration(cal, 3)
    assert fine.camera_size == (1920, 1440)
    assert np.array_equal(fine.camera_distortion, cal.camera_distortion)
    # subpixel (3 j + 1, 3 i + 1), the centre of pixel (j, i)'s block, projects where (j, i) does
    pts = np.array([[0.0, 0.0, 800.0], [55.0, -31.0, 640.0], [-120.0, 90.0, 900.0]])
    assert np.allclose(fine.project_to_camera(pts), 3 * cal.project_to_camera(pts) + 1, atol=1e-9)


@pytest.fixture(scope="module")
def tilted():
    """A tilted plane under the default fringes, point-sampled and area-integrated, noiseless."""
    cal = simulated_calibration()
    scene = plane_scene(distance=780.0, tilt_deg=(-15.0, 25.0), size=(700.0, 600.0))
    spec = PatternSpec(marker=None)
    point = Renderer(cal, SHARP).render_set(scene, fringe_patterns(spec), TIMES, rng=0)
    area = AreaRenderer(cal, SHARP).render_set(scene, fringe_patterns(spec), TIMES, rng=0)
    return point, area, spec


def test_the_truth_is_that_of_the_pixel_centres(tilted):
    point, area, _ = tilted
    assert np.array_equal(point.truth.lit, area.truth.lit)
    both = point.truth.seen
    assert np.allclose(point.truth.xyz[both], area.truth.xyz[both], atol=1e-3)
    assert np.allclose(point.truth.projector_uv[both], area.truth.projector_uv[both], atol=1e-3)
    # the centre subpixel (index 4 of a 3 x 3 block) is the pixel centre
    assert np.allclose(area.subpixel_projector_uv[4][both], area.truth.projector_uv[both], atol=1e-6)


def test_a_tilted_plane_renders_as_point_samples_away_from_edges(tilted):
    point, area, spec = tilted
    inside = _interior(point.truth.lit, 3)
    assert inside.sum() > 100_000
    p, a = point.truth.images[:, inside], area.truth.images[:, inside]
    b = _modulation(point.truth.images, spec)[inside]
    # the fringe spans about 21 camera pixels here: the box takes off sinc(1/21), 0.4 %, of B, and the
    # mean level (a linear ramp, the plane's shading) is the same
    assert np.median(np.abs(a - p)) < 0.01 * np.median(b)
    assert np.percentile(np.abs(a - p), 99) < 0.03 * np.median(b) + 0.5
    assert abs(np.mean(a) - np.mean(p)) < 0.2


@pytest.fixture(scope="module")
def fine_fringe():
    """Vertical fringes of pitch 12 seen by a low-resolution camera (fx 640): about 4.5 camera
    pixels a period, point-sampled; and the middle of the plate, where the period is nearly constant."""
    base = simulated_calibration()
    k = np.array([[640.0, 0.0, 319.5], [0.0, 640.0, 239.5], [0.0, 0.0, 1.0]])
    cal = Calibration(camera_matrix=k, camera_distortion=np.zeros(5), camera_size=(640, 480),
                      projector_matrix=base.projector_matrix, projector_distortion=np.zeros(5),
                      projector_size=base.projector_size, R=base.R, T=base.T)
    spec = PatternSpec(pitch=12.0, marker=None)
    scene = plane_scene(distance=800.0, size=(900.0, 700.0))
    point = Renderer(cal, SHARP).render_set(scene, fringe_patterns(spec), TIMES, rng=0)
    inside = _interior(point.truth.lit, 4)
    inside[:, :200] = inside[:, 440:] = False
    return cal, spec, scene, point, inside


@pytest.mark.parametrize("s", [3, pytest.param(5, marks=pytest.mark.slow)])
def test_a_fine_fringe_loses_modulation_as_the_box_filter_predicts(fine_fringe, s):
    """Each pixel averages S x S point samples, so B is multiplied by r(gx) r(gy),
    r(g) = mean_k cos(g (k - (S - 1) / 2) / S), with (gx, gy) the phase's change per camera pixel;
    for S -> infinity r is the box's sinc(g / 2 pi). Measured as the ratio of the mean B of the
    integrated and the point-sampled images (the projector image's bilinear sampling averages out
    of both alike)."""
    cal, spec, scene, point, inside = fine_fringe
    phase = 2 * np.pi * point.truth.projector_uv[..., 0].astype(np.float64) / spec.pitch
    gx = np.nanmedian(np.gradient(phase, axis=1)[inside])
    gy = np.nanmedian(np.gradient(phase, axis=0)[inside])
    period = 2 * np.pi / math.hypot(gx, gy)
    assert 4.0 < period < 5.0
    b_point = np.mean(_modulation(point.truth.images, spec)[inside])
    area = AreaRenderer(cal, SHARP, factor=s).render_set(scene, fringe_patterns(spec), TIMES, rng=0)
    ratio = np.mean(_modulation(area.truth.images, spec)[inside]) / b_point

    def r(g):
        return np.mean(np.cos(g * (np.arange(s) - (s - 1) / 2) / s))

    predicted = r(gx) * r(gy)  # 0.930 for S = 3, 0.925 for S = 5; sinc(1 / period) = 0.922
    assert ratio == pytest.approx(predicted, abs=0.003)
    assert ratio == pytest.approx(np.sinc(1 / period), abs=0.012 if s == 3 else 0.005)
    assert predicted < 0.935  # a loss the point-sampling renderer doesn't have


def test_the_noise_is_that_of_the_integrated_pixel():
    """Noise comes after integration: its variance is the sensor's at the pixel's summed signal,
    not one S^2-th of it."""
    cal = simulated_calibration()
    settings = RenderSettings(read_noise_dn=2.0, electrons_per_dn=20.0, projector_blur_px=0.0)
    area = AreaRenderer(cal, settings)
    scene = plane_scene(distance=800.0, size=(900.0, 700.0))
    pw, ph = cal.projector_size
    grey = np.full((3, ph, pw), 128, np.uint8)
    out = area.render_set(scene, grey, TIMES, gain=2.0, rng=1)
    inside = _interior(out.truth.lit, 3)
    residual = out.images[:, inside].astype(np.float64) - out.truth.images[:, inside]
    predicted = np.sqrt(np.mean(out.truth.noise_std[:, inside].astype(np.float64) ** 2))
    assert np.std(residual) == pytest.approx(predicted, rel=0.03)
    assert predicted > 4.0  # gain 2 x 2 DN read noise alone


def test_auto_exposure_brings_the_percentile_to_the_target():
    white = np.linspace(10.0, 110.0, 10_000).reshape(100, 100)
    mask = np.zeros((100, 100), bool)
    mask[:50] = True  # up to 60 DN
    g = exposure_gain(white, mask, target_dn=220.0, percentile=99.0)
    assert g.gain * np.percentile(white[mask], 99) == pytest.approx(220.0)
    assert g.exposure_scale == 1.0 and not g.clipped
    dark = exposure_gain(white * 0.01, mask)
    assert dark.gain == 8.0 and dark.exposure_scale == 1.0 and dark.clipped
    bright = exposure_gain(white * 100, mask)  # the lowest gain, and the exposure shortened to reach 220 DN
    assert bright.gain == 0.5 and not bright.clipped
    assert bright.gain * bright.exposure_scale * np.percentile(100 * white[mask], 99) == pytest.approx(220.0)
    with pytest.raises(ValueError, match="mask"):
        exposure_gain(white, mask[:10])


def test_the_factor_must_be_odd():
    with pytest.raises(ValueError, match="factor"):
        AreaRenderer(simulated_calibration(), factor=2)
