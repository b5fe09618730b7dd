"""Triangulation against the projector's surfaces of equal phase, with lens distortion (rig.decode.triangulate)."""

import numpy as np
import pytest

from rig.decode import DecodeError, phase_to_depth_table, triangulate
from rig.decode.triangulate import camera_ray_grid, distort_normalized, ordering_sign, undistort_normalized
from rig.patterns import PatternSpec
from tests.rig.decode.analytic import Plane, Sphere, camera_rays, render


@pytest.fixture(scope="module")
def table(calibration, spec):
    return phase_to_depth_table(calibration, spec)


def test_the_lens_model_inverts(calibration):
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-0.3, 0.3, 1000), rng.uniform(-0.25, 0.25, 1000)
    for dist in (calibration.camera_distortion, calibration.projector_distortion):
        xd, yd = distort_normalized(x, y, dist)
        xu, yu = undistort_normalized(xd, yd, dist)
        assert np.abs(xu - x).max() < 1e-12 and np.abs(yu - y).max() < 1e-12


def test_the_ray_grid_reprojects_onto_the_pixel_centres(calibration):
    rays = camera_ray_grid(calibration)
    assert np.abs(rays - camera_rays(calibration)[..., :2]).max() < 1e-9  # against OpenCV's undistortion


def test_the_depth_curves_fit_the_exact_lens_model(table):
    assert table.usable.all()
    assert table.fit_error_mm < 2e-3


@pytest.mark.parametrize("surfaces", [
    [Plane((0, 0, 800), (0, 0, -1))],
    [Plane((0, 0, 700), (0.4, 0.2, -1))],
    [Sphere((20, -10, 850), 150)],
])
def test_points_of_known_absolute_phase_triangulate_to_the_surface(calibration, spec, table, surfaces):
    r = render(calibration, spec, surfaces, noise_sigma=0.0, rng=0)
    xyz = triangulate(table, r.phase)
    lit = r.lit
    assert xyz.dtype == np.float32 and xyz.shape == r.xyz.shape
    err = np.linalg.norm(xyz[lit] - r.xyz[lit], axis=1)
    assert err.max() < 5e-3  # mm: float32 table, exact model
    assert np.isnan(xyz[~lit]).all()


def test_the_projector_distortion_matters(calibration, spec):
    """With the distortion left out, the same phases land up to tenths of a millimetre off."""
    r = render(calibration, spec, [Plane((0, 0, 800), (0, 0, -1))], noise_sigma=0.0, rng=0)
    plain = phase_to_depth_table(calibration.replace(projector_distortion=np.zeros(5)), spec)
    err = np.linalg.norm(triangulate(plain, r.phase)[r.lit] - r.xyz[r.lit], axis=1)
    assert err.max() > 0.1


def test_depths_outside_the_range_are_invalid(calibration, spec):
    near = phase_to_depth_table(calibration, spec, depth_range=(400, 700))
    r = render(calibration, spec, [Plane((0, 0, 800), (0, 0, -1))], noise_sigma=0.0, rng=0)
    assert np.isnan(triangulate(near, r.phase)).all()


def test_fringes_parallel_to_the_baseline_are_refused(calibration):
    with pytest.raises(DecodeError, match="parallax"):
        phase_to_depth_table(calibration, PatternSpec(orientation="horizontal"))


def test_bad_depth_range_and_shape_are_named(calibration, spec, table):
    with pytest.raises(DecodeError, match="depth_range"):
        phase_to_depth_table(calibration, spec, depth_range=(900, 500))
    with pytest.raises(DecodeError, match="absolute_phase"):
        triangulate(table, np.zeros((10, 10)))


def test_the_projector_column_grows_along_the_camera_rows(calibration, spec):
    assert ordering_sign(calibration, spec, (400, 1600)) == 1
    assert ordering_sign(calibration, PatternSpec(orientation="horizontal"), (400, 1600)) == 0
