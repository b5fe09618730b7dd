"""Random rigs (rig.sim.rigs): valid calibrations, varied within the documented ranges."""

import math

import numpy as np
import pytest

from rig.patterns import Orientation
from rig.sim.rigs import SIDES, random_rig

N_RIGS = 60


@pytest.fixture(scope="module")
def rigs():
    return [random_rig(np.random.default_rng(seed)) for seed in range(N_RIGS)]


def test_all_three_sides_occur(rigs):
    counts = {s: sum(r.side == s for r in rigs) for s in SIDES}
    assert all(n >= N_RIGS // 6 for n in counts.values()), counts


def test_the_projector_sits_on_its_side_at_the_baseline(rigs):
    for r in rigs:
        centre = r.calibration.projector_center
        assert np.linalg.norm(centre) == pytest.approx(r.baseline_mm, rel=1e-9)
        assert 100 <= r.baseline_mm <= 300
        along = {"right": centre[0], "left": -centre[0], "above": -centre[1]}[r.side]
        assert along > 0.97 * r.baseline_mm, (r.side, centre)


def test_the_fringes_run_across_the_baseline(rigs):
    for r in rigs:
        expected = Orientation.horizontal if r.side == "above" else Orientation.vertical
        assert r.spec.orientation is expected
        # the fringe lines (the projector's y axis for vertical fringes, x for horizontal) are nearly
        # perpendicular to the baseline: at most the offset across (8 mm at 100 mm) and the roll (1.5 deg)
        along_fringes = r.calibration.R[1] if expected is Orientation.vertical else r.calibration.R[0]
        baseline = r.calibration.projector_center / r.baseline_mm
        assert abs(along_fringes @ baseline) < math.sin(math.radians(6.5)), (r.side, along_fringes, baseline)


def test_the_projector_converges_on_the_working_distance(rigs):
    for r in rigs:
        assert 450 <= r.working_distance_mm <= 800
        c = r.calibration
        # the camera-axis point at the working distance lands near the projector's principal point
        uv = c.project_to_projector(np.array([[0.0, 0.0, r.working_distance_mm]]))[0]
        jitter_px = 25.0 * c.projector_matrix[0, 0] / r.working_distance_mm * 2.5  # 20 mm of aim jitter + offsets
        assert np.hypot(*(uv - c.projector_matrix[:2, 2])) < jitter_px
        expected = math.degrees(math.atan2(r.baseline_mm, r.working_distance_mm))
        assert r.triangulation_angle_deg == pytest.approx(expected, abs=4.0)


def test_lenses_projector_and_sensor_are_in_range(rigs):
    for r in rigs:
        c, s = r.calibration, r.settings
        assert c.camera_size == (640, 480) and c.projector_size == (912, 1140)
        assert 1100 <= c.camera_matrix[0, 0] <= 2200
        assert 1500 <= c.projector_matrix[0, 0] <= 2300
        assert c.projector_matrix[1, 1] == pytest.approx(2 * c.projector_matrix[0, 0])
        assert -0.25 <= c.camera_distortion[0] <= 0.05 and c.camera_distortion[4] == 0
        assert 1.0 <= s.projector_gamma <= 2.6
        assert 0.3 <= s.projector_blur_px <= 1.5
        assert 0.0 <= s.projector_black_level <= 0.05
        assert 0.5 <= s.read_noise_dn <= 3.0 and 10 <= s.electrons_per_dn <= 60


def test_the_rigs_are_varied(rigs):
    baselines = np.array([r.baseline_mm for r in rigs])
    gammas = np.array([r.settings.projector_gamma for r in rigs])
    fx = np.array([r.calibration.camera_matrix[0, 0] for r in rigs])
    assert np.ptp(baselines) > 150 and np.ptp(gammas) > 1.2 and np.ptp(fx) > 600
    assert min(gammas) < 1.3 and max(gammas) > 2.3


def test_a_seed_gives_one_rig_and_the_description_names_it():
    a, b = random_rig(7), random_rig(7)
    assert np.array_equal(a.calibration.R, b.calibration.R) and a.settings == b.settings
    text = a.describe()
    assert a.side in text and f"b={a.baseline_mm:.0f}mm" in text and "gamma=" in text
    assert random_rig(7, side="above").side == "above"
    with pytest.raises(ValueError, match="side"):
        random_rig(0, side="below")
