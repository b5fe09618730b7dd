"""``rig bench decode`` (rig.bench): what it prints is right; the speed itself is not asserted."""

import json

import numpy as np
import pytest

from rig.bench import _opencv_errors, decode_benchmark, scaled_calibration


def test_the_scaled_calibration_sees_the_same_field():
    from rig.sim.calibration import simulated_calibration

    base = simulated_calibration()
    big = scaled_calibration((1280, 1024))
    assert big.camera_size == (1280, 1024)
    # a point at 800 mm on the optical axis lands at the scaled principal point
    p0 = base.project_to_camera(np.array([[30.0, -20.0, 800.0]]))[0]
    p1 = big.project_to_camera(np.array([[30.0, -20.0, 800.0]]))[0]
    c0 = np.array([(640 - 1) / 2, (480 - 1) / 2])
    c1 = np.array([(1280 - 1) / 2, (1024 - 1) / 2])
    assert np.allclose(p1 - c1, 2 * (p0 - c0), atol=1e-6)


def test_opencv_conventions_are_aligned_before_its_errors():
    """A phase of the other sign, offset by a constant and by whole fringes, has no error left."""
    rng = np.random.default_rng(0)
    truth = rng.uniform(0, 60, (50, 60))
    unwrapped = -truth + 1.234 + 2 * np.pi * 7
    wrapped = np.angle(np.exp(1j * unwrapped))
    valid = np.ones(truth.shape, bool)
    e = _opencv_errors(wrapped, unwrapped, valid, truth, valid)
    assert e["sign"] == -1 and abs(e["offset_rad"] - 1.234) < 1e-9
    assert e["phase_rms_rad"] < 1e-9 and e["wrapped_phase_rms_rad"] < 1e-9
    wrong = unwrapped + np.where(np.arange(60)[None, :] > 40, 2 * np.pi, 0.0)
    e = _opencv_errors(wrapped, wrong, valid, truth, valid)
    assert abs(e["fringe_order_error_fraction"] - 19 / 60) < 1e-9


@pytest.mark.slow
def test_the_benchmark_prints_a_table_and_a_json_last_line(capsys):
    result = decode_benchmark(repeats=3, sizes=((640, 480),), opencv_repeats=1)
    lines = capsys.readouterr().out.strip().splitlines()
    assert "OpenCV PSP" in "\n".join(lines)
    summary = json.loads(lines[-1])
    assert summary == json.loads(json.dumps(result))
    for key in ("sets_per_second", "opencv_sets_per_second", "phase_rms_rad", "opencv_phase_rms_rad"):
        assert summary[key] > 0
    assert summary["speedup_vs_opencv"] > 1  # it measured 8-9x
    assert summary["phase_rms_rad"] < 0.05 and summary["fringe_order_errors"] == 0
    assert summary["cores"] == 1 and set(summary["stages_ms"]) >= {"fringe", "unwrap", "marker", "triangulate"}


def test_the_benchmark_needs_an_opencv_set():
    with pytest.raises(ValueError, match="opencv_repeats"):
        decode_benchmark(repeats=3, sizes=((640, 480),), opencv_repeats=0)
