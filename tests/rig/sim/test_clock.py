"""A clock is named by its kind in configurations and flags, and made from that name."""

import json

import pytest

from rig.sim.clock import ClockKind, RealTimeClock, SimulatedClock, make_clock


def test_a_kind_is_its_name():
    assert ClockKind("realtime") is ClockKind.realtime and ClockKind.simulated == "simulated"
    assert json.dumps({"clock": ClockKind.realtime}) == '{"clock": "realtime"}'


def test_make_clock_from_a_kind_a_name_or_a_clock():
    assert isinstance(make_clock(), SimulatedClock) and make_clock().now() == 0.0
    assert isinstance(make_clock("simulated"), SimulatedClock)
    assert isinstance(make_clock(ClockKind.realtime), RealTimeClock)
    clock = SimulatedClock(start=3.0)
    assert make_clock(clock) is clock
    with pytest.raises(ValueError, match=r"clock: expected a Clock or one of \['simulated', 'realtime'\], got 'wall'"):
        make_clock("wall")
