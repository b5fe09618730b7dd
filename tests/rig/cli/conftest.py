"""Fixtures shared with the tests of the packages the commands drive."""

from tests.rig.calibrate.conftest import simulated  # noqa: F401 (the simulated captures of the ChArUco target)
