"""A capture session runs against the DLPC350 over the fake transport exactly as against the simulated projector.

The same session (the calls a capture loop makes, including the misuses it
must be told about) is run on both projectors, and what each call did is
compared; then both show the same pattern sequence.
"""

import numpy as np

from rig.devices import CameraSettings, DeviceError, PatternSequence, Projector, TriggerMode
from rig.hardware.dlpc350 import DLPC350Projector
from rig.hardware.dlpc350.emulator import EmulatedDLPC350
from rig.hardware.testing import FakeHidTransport
from rig.patterns import PatternSpec, fringe_patterns, pack_dlpc350
from rig.sim.devices import SimulatedRig
from rig.sim.scenes import plane_scene

PATTERNS = fringe_patterns(PatternSpec())


def session(projector: Projector) -> list[tuple[str, str]]:
    """Run a capture session's projector calls; return (step, outcome) for each."""
    outcomes = []

    def step(name, action):
        try:
            action()
            outcomes.append((name, "ok"))
        except DeviceError:
            outcomes.append((name, "DeviceError"))
        except ValueError:
            outcomes.append((name, "ValueError"))

    step("configure before connect", lambda: projector.configure(PATTERNS, PatternSequence()))
    step("connect", projector.connect)
    step("start before configure", projector.start)
    step("configure wrong shape", lambda: projector.configure(PATTERNS[:, :100], PatternSequence()))
    step("configure", lambda: projector.configure(PATTERNS, PatternSequence(exposure_us=8333, period_us=10000)))
    step("start", projector.start)
    step("start again", projector.start)
    step("configure while running", lambda: projector.configure(PATTERNS, PatternSequence()))
    step("trigger in internal mode", projector.trigger)
    step("stop", projector.stop)
    step("configure software", lambda: projector.configure(
        PATTERNS, PatternSequence(trigger_mode=TriggerMode.software, repeat=False)))
    step("trigger before start", projector.trigger)
    step("start software", projector.start)
    for k in range(3):
        step(f"trigger {k}", projector.trigger)
    step("stop again", projector.stop)
    step("close", projector.close)
    outcomes.append(("connected after close", str(projector.is_connected)))
    return outcomes


def test_same_session_outcomes_on_the_simulated_and_the_fake_dlpc350():
    sim = SimulatedRig(plane_scene(), rng=0)
    device = EmulatedDLPC350(flash={0: pack_dlpc350(PATTERNS)})
    hardware = DLPC350Projector(FakeHidTransport(device), trigger_in=lambda: device.trigger_in(),
                                sleep=lambda s: None)
    assert isinstance(hardware, Projector)
    simulated_outcomes = session(sim.projector)
    hardware_outcomes = session(hardware)
    assert hardware_outcomes == simulated_outcomes
    assert ("trigger 2", "ok") in hardware_outcomes and ("start before configure", "DeviceError") in hardware_outcomes
    assert [s.lut_index for s in device.shown] == [0, 1, 2]  # one pattern per TRIG_IN_1 pulse


def test_both_show_the_sequence_in_the_same_order():
    sim = SimulatedRig(plane_scene(), rng=0)
    seq = PatternSequence(exposure_us=8333, period_us=8333)
    with sim.camera, sim.projector:
        sim.projector.configure(PATTERNS, seq)
        sim.camera.configure(CameraSettings(exposure_us=4000, trigger_mode=TriggerMode.external))
        sim.camera.start()
        sim.projector.start()
        simulated = [sim.camera.read(1.0).pattern_index for _ in range(6)]
    device = EmulatedDLPC350(flash={0: pack_dlpc350(PATTERNS)})
    with DLPC350Projector(FakeHidTransport(device), sleep=lambda s: None) as hardware:
        hardware.configure(PATTERNS, seq)
        hardware.start()
        shown = device.advance(6)
    assert [s.lut_index for s in shown] == simulated == [0, 1, 2, 0, 1, 2]
    for s in shown:
        np.testing.assert_array_equal(np.rint(device.displayed_image(s) * 255), sim.projector.patterns[s.lut_index])
