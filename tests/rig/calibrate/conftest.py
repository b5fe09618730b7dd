"""Shared, cached captures of the simulated rig for the calibration tests."""

import pytest

from rig.calibrate.capture import measure_pose
from rig.calibrate.solve import calibrate
from rig.sim.target import simulate_captures

N_POSES = 12


@pytest.fixture(scope="session")
def simulated():
    """Twelve poses of the default ChArUco target on the simulated rig (seeded), with the truth."""
    return simulate_captures(N_POSES, rng=1)


@pytest.fixture(scope="session")
def measurements(simulated):
    return [measure_pose(c, simulated.target, simulated.patterns) for c in simulated.captures]


@pytest.fixture(scope="session")
def result(simulated, measurements):
    w, h = simulated.calibration.camera_size
    return calibrate(measurements, (w, h), simulated.calibration.projector_size, simulated.target)
