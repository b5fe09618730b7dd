"""The absolute-phase marker: found at every pose, and a missing one is flagged (rig.decode.marker)."""

import numpy as np
import pytest

from rig.decode import Decoder, MarkerNotFoundError
from rig.patterns import PatternSpec
from tests.rig.decode.analytic import Plane, Sphere, render

POSES = {
    "plane, frontal, 800 mm": [Plane((0, 0, 800), (0, 0, -1))],
    "plane, turned 35 deg": [Plane((0, 0, 800), (np.sin(np.radians(35)), 0, -np.cos(np.radians(35))))],
    "plane, tilted 25 deg, 650 mm": [Plane((0, 0, 650), (0, np.sin(np.radians(25)), -np.cos(np.radians(25))))],
    "plane, 1100 mm, oblique": [Plane((0, 0, 1100), (0.3, -0.3, -1))],
    "sphere r 120, 820 mm": [Sphere((0, 0, 820), 120)],
    "sphere r 60, 700 mm, off-centre": [Sphere((15, -10, 700), 60)],
    "sphere r 150, 1050 mm, off-centre": [Sphere((-40, 30, 1050), 150)],
    "sphere before a wall": [Sphere((0, 0, 780), 100), Plane((0, 0, 950), (0, 0, -1))],
}


@pytest.mark.parametrize("name", list(POSES))
def test_the_marker_is_found_and_anchors_the_absolute_phase(decoder, calibration, spec, name):
    r = render(calibration, spec, POSES[name], noise_sigma=1.5, rng=11)
    scan = decoder.decode(r.images)
    s = scan.status
    assert s.ok and s.marker_found, s.warnings
    assert s.marker_score > 0.7
    # where the marker centre really is: the pixel seeing the projector pixel closest to it
    d = np.hypot(r.projector_uv[..., 0] - spec.marker.center[0], r.projector_uv[..., 1] - spec.marker.center[1])
    d = np.where(r.lit, d, np.inf)
    iy, ix = np.unravel_index(np.argmin(d), d.shape)
    assert np.hypot(s.marker_pixel[0] - ix, s.marker_pixel[1] - iy) < 2.0
    err = scan.absolute_phase[scan.mask] - r.phase[scan.mask]
    assert np.abs(err).max() < np.pi  # the right fringe order everywhere (a wrong one is 2 pi off)
    assert np.sqrt(np.mean(err ** 2)) < 0.05


def test_a_missing_marker_is_flagged_and_gives_no_cloud(decoder, calibration):
    no_marker = PatternSpec(marker=None)
    r = render(calibration, no_marker, [Plane((0, 0, 800), (0, 0, -1))], noise_sigma=1.5, rng=12)
    scan = decoder.decode(r.images)
    assert not scan.status.ok and not scan.status.marker_found
    assert not scan.mask.any() and np.isnan(scan.xyz).all() and scan.points.shape == (0, 3)
    assert any("marker" in w for w in scan.status.warnings)
    assert "marker NOT found" in scan.summary()
    assert scan.status.pixels_dropped > 0.9 * r.lit.sum()


def test_a_missing_marker_raises_when_strict(calibration, spec):
    no_marker = PatternSpec(marker=None)
    r = render(calibration, no_marker, [Sphere((0, 0, 820), 120)], noise_sigma=1.5, rng=13)
    strict = Decoder(calibration, spec, strict=True)
    with pytest.raises(MarkerNotFoundError, match="marker"):
        strict.decode(r.images)


def test_a_marker_outside_the_depth_range_is_not_found(calibration, spec):
    near_only = Decoder(calibration, spec, depth_range=(400.0, 650.0))
    r = render(calibration, spec, [Plane((0, 0, 800), (0, 0, -1))], noise_sigma=1.5, rng=14)
    scan = near_only.decode(r.images)
    assert not scan.status.marker_found and not scan.mask.any()
