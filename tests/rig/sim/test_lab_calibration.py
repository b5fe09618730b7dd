"""The lab's calibration of a random rig (rig.sim.lab_calibration): close to the truth, not the truth.

Tolerances, from what a dozen ChArUco poses give: the corners are found to a few hundredths of a
camera pixel and read in the projector through a phase that the uncorrected gamma ripples (a few
tenths of a projector pixel), so the focal lengths come within a few 0.1 %, the principal points
within several pixels (traded against the rotation and the distortion), the baseline within about
0.5 mm (the depth scale: a few 0.1 % of it) and the rotation within 0.2 degrees. The tolerances
below are about twice the worst of eight random rigs (seeds 0..7: fx 0.18 %, principal points
7.3 px, baseline 0.57 mm, rotation 0.16 degrees). The
gamma fit is biased low by the projector's blur and the pixels' area (both soften the harmonics it
fits), by up to about 0.25 on a gamma of 2.5; the phase table takes the phase error down at
least threefold.
"""

import numpy as np
import pytest

from rig.sim.lab_calibration import calibrate_rig, lab_target
from rig.sim.rigs import random_rig

@pytest.fixture(scope="module", params=["right", "above"])
def calibrated(request):
    rig = random_rig(np.random.default_rng(11), side=request.param)
    return rig, calibrate_rig(rig, 5)


@pytest.mark.slow
def test_the_estimate_is_close_to_the_truth(calibrated):
    rig, cal = calibrated
    e = cal.errors
    assert abs(e["camera_fx_rel"]) < 0.004 and abs(e["camera_fy_rel"]) < 0.004, e
    assert abs(e["projector_fx_rel"]) < 0.004 and abs(e["projector_fy_rel"]) < 0.004, e
    assert e["camera_c_px"] < 15 and e["projector_c_px"] < 15, e
    assert abs(e["baseline_mm"]) < 1.2 and e["rotation_deg"] < 0.35, e
    g = cal.geometry
    assert g.n_poses_used >= 8 and g.camera_rms_px < 0.2 and g.projector_rms_px < 0.6


@pytest.mark.slow
def test_the_estimate_is_not_the_truth(calibrated):
    rig, cal = calibrated
    est, truth = cal.calibration, rig.calibration
    assert not np.allclose(est.camera_matrix, truth.camera_matrix, rtol=0, atol=1e-3)
    assert not np.allclose(est.T, truth.T, rtol=0, atol=1e-4)
    # the decoder gets the table and the gamma with it
    assert est.phase_lut is not None and est.projector_gamma is not None


@pytest.mark.slow
def test_the_phase_table_and_gamma(calibrated):
    rig, cal = calibrated
    assert cal.phase.rms_after < cal.phase.rms_before / 3 or rig.settings.projector_gamma < 1.3
    assert abs(cal.phase.gamma.gamma - rig.settings.projector_gamma) < 0.35


def test_the_board_fits_the_fields():
    for seed in range(10):
        rig = random_rig(seed)
        t = lab_target(rig)
        c, d = rig.calibration, rig.working_distance_mm
        w, h = t.size_mm
        assert w < 640 * d / c.camera_matrix[0, 0] and h < 480 * d / c.camera_matrix[1, 1]
        assert w < 912 * d / c.projector_matrix[0, 0] and h < 1140 * d / c.projector_matrix[1, 1]
