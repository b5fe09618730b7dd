"""Shared fixtures of the decoder tests: the simulated rig's calibration and one decoder."""

import pytest

from rig.decode import Decoder
from rig.patterns import PatternSpec
from rig.sim.calibration import simulated_calibration


@pytest.fixture(scope="session")
def calibration():
    return simulated_calibration()


@pytest.fixture(scope="session")
def spec():
    return PatternSpec()


@pytest.fixture(scope="session")
def decoder(calibration, spec):
    return Decoder(calibration, spec)
