"""Shared fixtures of the decoder tests: the simulated rig's calibration, one decoder, the simulated
face and a renderer of the rig (a test module may override one, as test_lut.py its renderer)."""

import pytest

from rig.decode import Decoder
from rig.patterns import PatternSpec
from rig.sim.calibration import simulated_calibration
from rig.sim.face import face_mesh
from rig.sim.render import Renderer


@pytest.fixture(scope="session")
def calibration():
    return simulated_calibration()


@pytest.fixture(scope="session")
def spec():
    return PatternSpec()


@pytest.fixture(scope="session")
def decoder(calibration, spec):
    return Decoder(calibration, spec)


@pytest.fixture(scope="module")
def face():
    return face_mesh()


@pytest.fixture(scope="module")
def renderer(calibration):
    return Renderer(calibration)
